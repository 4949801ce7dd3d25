//! The EKF in closed loop, with noise, lags and per-seed model mismatch.
//!
//! The filter's f_d and τ_d are, by its model (eq. 39/47), everything that is not commanded
//! wrench or interaction: wind and virtual disturbance, and also the thrust-constant mismatch
//! and rotor-lag residue. Where a test needs "the true f_d" it uses that model-equivalent
//! truth (shared/experiment/src/runner.rs, `equivalent_truth`), and says so.

use omav_experiment::{run, run_observed, NoSink};
use omav_models::math::V3;
use omav_plant::params::GustSpec;
use omav_tests::scenario;

const IFI: usize = omav_estimation::ekf::IFI;
const IFD: usize = omav_estimation::ekf::IFD;

#[test]
fn hover_without_contact_or_disturbance_keeps_forces_within_3_sigma() {
    let mut res = scenario("hover.toml");
    res.scenario.wind = Default::default();
    for seed in 1..=3 {
        let (mut n, mut fi_out, mut fd_out) = (0, 0, 0);
        run_observed(&res, seed, &mut NoSink, |v| {
            let (Some(e), Some(tr)) = (v.ekf, v.equivalent_truth) else { return };
            n += 1;
            for k in 0..3 {
                let s_i = e.p[(IFI + k, IFI + k)].sqrt();
                let s_d = e.p[(IFD + k, IFD + k)].sqrt();
                fi_out += (e.x.f_i[k].abs() > 3.0 * s_i) as u32;
                fd_out += ((e.x.f_d[k] - tr.f_d[k]).abs() > 3.0 * s_d) as u32;
            }
        })
        .unwrap();
        // 3σ holds for 99.7 % of Gaussian samples; allow 1 % of axis-samples outside.
        let lim = (3 * n) / 100;
        assert!(n > 4000, "{n}");
        assert!(fi_out <= lim, "seed {seed}: f_i outside 3σ in {fi_out} of {} axis-samples", 3 * n);
        assert!(fd_out <= lim, "seed {seed}: f_d outside 3σ in {fd_out} of {} axis-samples", 3 * n);
    }
}

fn mean(v: &[(f64, V3)], a: f64, b: f64) -> V3 {
    let s: Vec<V3> = v.iter().filter(|(t, _)| *t >= a && *t < b).map(|(_, x)| *x).collect();
    assert!(!s.is_empty());
    s.iter().sum::<V3>() / s.len() as f64
}

#[test]
fn a_constant_disturbance_is_estimated_within_2_percent_after_1_s() {
    let mut res = scenario("hover.toml");
    res.scenario.wind = Default::default();
    // A physical 5 N force on the COG along x from 10 s (a wind step with no ramp).
    res.scenario.wind.gust = vec![GustSpec { start_s: 10.0, duration_s: 14.0, rise_s: 0.0, force_w_n: [5.0, 0.0, 0.0], torque_b_nm: [0.0; 3] }];
    for seed in 1..=3 {
        let (mut est, mut tru) = (Vec::new(), Vec::new());
        run_observed(&res, seed, &mut NoSink, |v| {
            if let (Some(e), Some(tr)) = (v.ekf, v.equivalent_truth) {
                est.push((v.time_s, e.x.f_d));
                tru.push((v.time_s, tr.f_d));
            }
        })
        .unwrap();
        // Means over 0.5 s windows: the estimate carries ≈ 0.1 N of noise per sample.
        let d_est = mean(&est, 11.0, 11.5) - mean(&est, 9.5, 10.0);
        let d_tru = mean(&tru, 11.0, 11.5) - mean(&tru, 9.5, 10.0);
        let err = (d_est - d_tru).norm() / d_tru.norm();
        assert!(err < 0.02, "seed {seed}: estimate moved {d_est:?}, truth {d_tru:?} ({:.1} %)", 100.0 * err);
        // And the physical step is there: the equivalent truth moved by about 5 N along x
        // (less the thrust-mismatch share of the controller's reaction).
        assert!((d_tru.x - 5.0).abs() < 0.8, "{d_tru:?}");
    }
}

#[test]
fn a_constant_contact_force_is_estimated_and_barely_moves_the_disturbance() {
    let res = scenario("estimator_steps.toml");
    for seed in 1..=3 {
        let (mut fi, mut fd, mut fd_tru, mut contact) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        run_observed(&res, seed, &mut NoSink, |v| {
            if let (Some(e), Some(tr)) = (v.ekf, v.equivalent_truth) {
                fi.push((v.time_s, e.x.f_i));
                fd.push((v.time_s, e.x.f_d));
                fd_tru.push((v.time_s, tr.f_d));
                contact.push((v.time_s, V3::new(v.truth.contact_force_b_n[0], v.truth.contact_force_b_n[1], v.truth.contact_force_b_n[2])));
            }
        })
        .unwrap();
        // Free flight before the wall (5.5–6 s) against steady contact at 3 N (9–10 s).
        let c = mean(&contact, 9.0, 10.0);
        let f = mean(&fi, 9.0, 10.0);
        assert!(c.norm() > 2.0, "seed {seed}: no contact {c:?}");
        assert!((f - c).norm() < 0.05 * c.norm(), "seed {seed}: f_i {f:?} vs contact {c:?}");
        let moved = (mean(&fd, 9.0, 10.0) - mean(&fd, 5.5, 6.0)) - (mean(&fd_tru, 9.0, 10.0) - mean(&fd_tru, 5.5, 6.0));
        assert!(moved.norm() < 0.05 * c.norm(), "seed {seed}: f_d moved {moved:?} beyond its truth for {c:?} of contact");
    }
}

/// The figures of eval.rs (settle = stays within 10 % of the step; noise = spread of the
/// error; leak over the whole first-contact window and the contact steps), on the harder
/// definitions, with margins over what 10 seeds gave (settle 0.025–0.032 s, rise
/// 0.052–0.058 s, noise 0.085–0.099 N, leak 0.052–0.064; docs/estimation.md).
#[test]
fn estimator_bench_meets_the_settle_and_noise_figures_over_seeds() {
    let res = scenario("estimator_steps.toml");
    for seed in 1..=3 {
        let r = run(&res, seed, &mut NoSink).unwrap();
        let e = r.estimation.unwrap();
        assert!(e.ekf.settle_s <= 0.06 && e.ekf.rise_s <= 0.08, "seed {seed}: {:?}", e.ekf);
        assert!(e.ekf.noise_std <= 0.12, "seed {seed}: {:?}", e.ekf);
        assert!(e.ekf.leak_ratio <= 0.08, "seed {seed}: {:?}", e.ekf);
        assert_eq!(r.collisions, 0);
        // The momentum observer at the published gain, on the EKF's own velocity (its best
        // input), is slower to rise and noisier than the EKF.
        let (o, m) = e.momentum[0];
        assert_eq!(o.velocity, omav_estimation::VelocitySource::Ekf);
        assert!(m.noise_std > 3.0 * e.ekf.noise_std && m.rise_s > e.ekf.rise_s, "seed {seed}: {m:?} vs {:?}", e.ekf);
        // The same gain on the differentiated mocap velocity (the paper's input) is noisier:
        // the better input is what the comparison gives it.
        let (om, mm) = *e.momentum.last().unwrap();
        assert_eq!((om.velocity, om.gain_per_s), (omav_estimation::VelocitySource::Mocap, o.gain_per_s));
        assert!(mm.noise_std > 1.1 * m.noise_std, "seed {seed}: mocap-fed {mm:?} vs EKF-fed {m:?}");
        // The EKF on the paper's measurement set, on the same data: as fast to rise as the
        // published observer, several times noisier than the default filter.
        let (file, p, _) = e.compare_ekf.as_ref().expect("compare_ekf");
        assert_eq!(file, "ekf_paper.toml");
        assert!(p.noise_std > 3.0 * e.ekf.noise_std && p.rise_s < 0.2, "seed {seed}: {p:?}");
    }
}

/// Asserts the mean NEES over seeds 1..=n inside the two-sided 95 % interval of χ²(N n)/n
/// (N = 27, the error state's dimension)
/// (the Wilson–Hilferty approximation).
fn assert_mean_nees_consistent(res: &omav_experiment::Resolved, n: u64) {
    let per_seed: Vec<f64> = (1..=n).map(|s| run_observed(res, s, &mut NoSink, |_| {}).unwrap().ekf_nees_mean).collect();
    let m = per_seed.iter().sum::<f64>() / n as f64;
    let k = omav_estimation::ekf::N as f64 * n as f64;
    let q = |z: f64| k * (1.0 - 2.0 / (9.0 * k) + z * (2.0 / (9.0 * k)).sqrt()).powi(3) / n as f64;
    let (lo, hi) = (q(-1.96), q(1.96));
    assert!(m > lo && m < hi, "mean NEES {m:.2} outside [{lo:.2}, {hi:.2}]: {per_seed:.1?}");
}

/// The NEES check over 20 seeds, in the setting where the filter's model matches the truth's
/// statistics: `nees_hover.toml` (turbulence, no gusts) with `ekf_consistency.toml` (random
/// walks set to that turbulence), without eq. 37's feedback.
#[test]
fn nees_is_consistent_over_20_seeds() {
    assert_mean_nees_consistent(&scenario("nees_hover.toml"), 20);
}

/// Issue 15 point 6: the default tuning (`ekf.toml`), in hover with the disturbance estimate
/// fed back (eq. 37), is consistent over 20 seeds (20 seeds gave 18.98, per seed 18.3–20.0).
#[test]
fn the_default_tuning_is_consistent_in_hover_with_the_disturbance_fed_back() {
    let res = scenario("hover.toml");
    assert!(res.scenario.disturbance_rejection && res.controller.force.reject_disturbance, "eq. 37 is on in hover");
    assert_mean_nees_consistent(&res, 20);
}

#[test]
fn on_the_consecutive_workpieces_path_the_ekf_beats_both_observer_tunings() {
    // §5.5 / Fig. 14: against the published gain the EKF settles faster and is far less
    // noisy; against the low-noise tuning it is as quiet and many times faster.
    let res = omav_tests::scenario("observer_comparison.toml");
    let r = omav_experiment::run(&res, 1, &mut omav_experiment::NoSink).unwrap();
    let e = r.estimation.as_ref().expect("evaluation figures");
    // Both observers read the EKF's velocity (their best input). Neither settles inside the
    // 10 % band within the window (the published one for its noise, the slow one for its
    // lag), so the speed is compared on the rise time.
    let (fast, slow) = (&e.momentum[0].1, &e.momentum[1].1);
    assert!(e.ekf.settle_s < 0.1 && fast.settle_s > 1.0 && slow.settle_s > 1.0, "{:?} {fast:?} {slow:?}", e.ekf);
    assert!(e.ekf.rise_s < 0.5 * fast.rise_s, "{} vs {}", e.ekf.rise_s, fast.rise_s);
    assert!(e.ekf.noise_std < 0.3 * fast.noise_std, "{} vs {}", e.ekf.noise_std, fast.noise_std);
    assert!(e.ekf.rise_s < 0.05 * slow.rise_s, "{} vs {}", e.ekf.rise_s, slow.rise_s);
    assert!(e.ekf.noise_std < 1.6 * slow.noise_std, "{} vs {}", e.ekf.noise_std, slow.noise_std);
}

/// Issue 18 §1: where the tool touches, from the FT wrench's line of action. In the paper's
/// contact experiments (the plant touches with the tip only) the estimate is the tip to
/// within a centimetre RMS, and no contact is flagged off the tip: the stick arm on a wall and
/// across two workpieces, the delta arm sliding its L with the virtual disturbance.
#[test]
fn the_contact_point_is_the_tip_and_never_flagged_off_it_in_the_papers_experiments() {
    for name in ["static_push.toml", "consecutive_workpieces.toml", "l_slide_disturbed.toml"] {
        let res = omav_tests::scenario(name);
        for seed in 1..=2 {
            let r = omav_experiment::run(&res, seed, &mut omav_experiment::NoSink).unwrap();
            assert!(r.contact_point_error_rms_m.is_finite(), "{name} seed {seed}: nothing located");
            assert!(r.contact_point_error_rms_m <= 0.01, "{name} seed {seed}: contact point error {} m", r.contact_point_error_rms_m);
            assert_eq!(r.off_tip_contacts, 0, "{name} seed {seed}: a tip contact flagged off the tip");
        }
    }
}
