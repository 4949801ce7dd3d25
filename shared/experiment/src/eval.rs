//! Estimator figures from time series recorded at the control rate: disturbance settle time,
//! the noise of the estimation error, and the leak of contact force into the disturbance
//! estimate. Every figure is taken on the error against a truth, so the wind's turbulence,
//! which is real disturbance, is neither noise nor leak. The truth is the model-equivalent one:
//! the physical disturbance plus what the nominal model gets wrong about the actuation (a
//! thrust-calibration residue, the mass mismatch), which is what any estimator on that model
//! and input must follow, the EKF and the momentum observer alike. The leak is also given
//! against the physical disturbance (`leak_ratio_physical`): what the controller then rejects,
//! the estimator's leak and the model's residue together.
//!
//! Definitions (docs/estimation.md), as a controls reader expects them:
//! - settle: for a step of the true disturbance by Δ at t_s, the time after which the
//!   estimate's change stays within 10 % of |Δ| of the truth's change (both from their means
//!   over `baseline_s` before t_s) until `response_s` after the step; `response_s` when the
//!   last sample is outside (it never settled). Mean over the steps.
//! - rise: the first time after t_s at which the estimate's change, projected on Δ/|Δ|,
//!   reaches 90 % of |Δ| (`response_s` when it never does); the speed of the response alone,
//!   for estimators whose noise keeps them from settling in the band. Mean over the steps.
//! - noise: the standard deviation of each axis of the error (estimate − truth) over the quiet
//!   window, mean over the axes.
//! - leak ratio: in the whole window of the first contact (from the first sample with a true
//!   contact force over [`CONTACT_ON_N`] for `response_s`) and after each listed contact step,
//!   the peak of the error's change from its baseline, divided by the change of the true
//!   contact force (means over `baseline_s` before the window and at its end). The largest
//!   over the windows. The error is first averaged over [`LEAK_SMOOTHING_S`]: a leak is what
//!   lasts; a single noisy sample's excursion is the noise figure's business.

use crate::scenario::Evaluation;
use omav_models::math::V3;

/// Window of the moving average applied before the leak's peak is taken (s).
pub const LEAK_SMOOTHING_S: f64 = 0.05;

/// A true contact force over this (N) starts the first-contact window of the leak.
pub const CONTACT_ON_N: f64 = 0.5;

/// The band a settled estimate stays in, as a share of the step.
pub const SETTLE_BAND: f64 = 0.1;

/// One step of the true disturbance: when and by how much.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    pub t_s: f64,
    pub delta: V3,
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Figures {
    pub settle_s: f64,
    pub rise_s: f64,
    pub noise_std: f64,
    pub leak_ratio: f64,
    pub leak_ratio_physical: f64,
}

fn mean_over(t: &[f64], x: &[V3], a: f64, b: f64) -> Option<V3> {
    let mut s = V3::zeros();
    let mut n = 0;
    for (ti, xi) in t.iter().zip(x) {
        if *ti >= a && *ti < b {
            s += xi;
            n += 1;
        }
    }
    (n > 0).then(|| s / n as f64)
}

/// Settle time (see the module's definitions); `truth` is the true disturbance.
pub fn settle(t: &[f64], est: &[V3], truth: &[V3], steps: &[Step], ev: &Evaluation) -> f64 {
    if steps.is_empty() {
        return f64::NAN;
    }
    let mut sum = 0.0;
    for s in steps {
        let base = mean_over(t, est, s.t_s - ev.baseline_s, s.t_s).unwrap_or_default();
        let base_tr = mean_over(t, truth, s.t_s - ev.baseline_s, s.t_s).unwrap_or_default();
        let band = SETTLE_BAND * s.delta.norm();
        // The last sample outside the band: the step settled after it. None inside the
        // window means it never left the band; an outside last sample, that it never settled.
        let (mut last_out, mut last_t) = (None, None);
        for ((ti, xi), yi) in t.iter().zip(est).zip(truth) {
            if *ti >= s.t_s && *ti <= s.t_s + ev.response_s {
                last_t = Some(*ti);
                if ((xi - base) - (yi - base_tr)).norm() > band {
                    last_out = Some(*ti);
                }
            }
        }
        sum += match (last_out, last_t) {
            (_, None) => ev.response_s,
            (Some(to), Some(tl)) if to >= tl => ev.response_s,
            (Some(to), _) => to - s.t_s,
            (None, _) => 0.0,
        };
    }
    sum / steps.len() as f64
}

/// Rise time (see the module's definitions).
pub fn rise(t: &[f64], est: &[V3], steps: &[Step], ev: &Evaluation) -> f64 {
    if steps.is_empty() {
        return f64::NAN;
    }
    let mut sum = 0.0;
    for s in steps {
        let base = mean_over(t, est, s.t_s - ev.baseline_s, s.t_s).unwrap_or_default();
        let mag = s.delta.norm();
        let dir = s.delta / mag;
        let hit = t.iter().zip(est).find(|(ti, xi)| **ti >= s.t_s && **ti <= s.t_s + ev.response_s && (*xi - base).dot(&dir) >= 0.9 * mag);
        sum += hit.map(|(ti, _)| ti - s.t_s).unwrap_or(ev.response_s);
    }
    sum / steps.len() as f64
}

/// Noise of the estimation error (see the module's definitions).
pub fn noise_std(t: &[f64], est: &[V3], truth: &[V3], ev: &Evaluation) -> f64 {
    let [a, b] = ev.quiet_window_s;
    let err: Vec<V3> = est.iter().zip(truth).map(|(x, y)| x - y).collect();
    let Some(m) = mean_over(t, &err, a, b) else { return f64::NAN };
    let mut s2 = V3::zeros();
    let mut n = 0;
    for (ti, xi) in t.iter().zip(&err) {
        if *ti >= a && *ti < b {
            s2 += (xi - m).component_mul(&(xi - m));
            n += 1;
        }
    }
    let var = s2 / n as f64;
    (var.x.sqrt() + var.y.sqrt() + var.z.sqrt()) / 3.0
}

/// The start of the first contact: the first sample with a true contact force over
/// [`CONTACT_ON_N`].
pub fn first_contact_s(t: &[f64], contact: &[V3]) -> Option<f64> {
    t.iter().zip(contact).find(|(_, c)| c.norm() > CONTACT_ON_N).map(|(ti, _)| *ti)
}

/// Leak ratio (see the module's definitions).
pub fn leak_ratio(t: &[f64], est: &[V3], truth: &[V3], contact: &[V3], ev: &Evaluation) -> f64 {
    let err: Vec<V3> = est.iter().zip(truth).map(|(x, y)| x - y).collect();
    let mut worst: f64 = 0.0;
    for tc in first_contact_s(t, contact).into_iter().chain(ev.contact_steps_s.iter().copied()) {
        let base = mean_over(t, &err, tc - ev.baseline_s, tc).unwrap_or_default();
        let c0 = mean_over(t, contact, tc - ev.baseline_s, tc).unwrap_or_default();
        let c1 = mean_over(t, contact, tc + ev.response_s - ev.baseline_s, tc + ev.response_s).unwrap_or_default();
        let dc = (c1 - c0).norm();
        if dc < 1e-6 {
            continue;
        }
        let mut peak: f64 = 0.0;
        let mut j = 0; // first sample of the moving window [ti − LEAK_SMOOTHING_S, ti]
        for (i, ti) in t.iter().enumerate() {
            while t[j] < ti - LEAK_SMOOTHING_S {
                j += 1;
            }
            if *ti >= tc && *ti <= tc + ev.response_s {
                let m = err[j..=i].iter().sum::<V3>() / (i + 1 - j) as f64;
                peak = peak.max((m - base).norm());
            }
        }
        worst = worst.max(peak / dc);
    }
    worst
}

/// Every figure against `model_truth`, and the leak against `phys_truth` as well.
pub fn figures(t: &[f64], est: &[V3], model_truth: &[V3], phys_truth: &[V3], contact: &[V3], steps: &[Step], ev: &Evaluation) -> Figures {
    Figures {
        settle_s: settle(t, est, model_truth, steps, ev),
        rise_s: rise(t, est, steps, ev),
        noise_std: noise_std(t, est, model_truth, ev),
        leak_ratio: leak_ratio(t, est, model_truth, contact, ev),
        leak_ratio_physical: leak_ratio(t, est, phys_truth, contact, ev),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ev() -> Evaluation {
        Evaluation { contact_steps_s: vec![2.0], quiet_window_s: [0.0, 1.0], baseline_s: 0.3, response_s: 1.0 }
    }

    fn step_at(t: &[f64], t0: f64, v: V3) -> Vec<V3> {
        t.iter().map(|&ti| if ti < t0 { V3::zeros() } else { v }).collect()
    }

    #[test]
    fn first_order_step_settles_at_2_3_tau() {
        let tau = 0.05;
        let t: Vec<f64> = (0..2000).map(|i| i as f64 * 0.001).collect();
        let est: Vec<V3> = t.iter().map(|&ti| V3::new(if ti < 1.0 { 0.0 } else { 5.0 * (1.0 - (-(ti - 1.0) / tau).exp()) }, 0.0, 0.0)).collect();
        let truth = step_at(&t, 1.0, V3::new(5.0, 0.0, 0.0));
        let s = settle(&t, &est, &truth, &[Step { t_s: 1.0, delta: V3::new(5.0, 0.0, 0.0) }], &ev());
        assert!((s - tau * 10f64.ln()).abs() < 0.002, "{s}");
        // Monotone: it rises to 90 % when it enters the band.
        let r = rise(&t, &est, &[Step { t_s: 1.0, delta: V3::new(5.0, 0.0, 0.0) }], &ev());
        assert!((r - tau * 10f64.ln()).abs() < 0.002, "{r}");
    }

    #[test]
    fn settling_is_the_last_exit_from_the_band_not_the_first_crossing() {
        let t: Vec<f64> = (0..2000).map(|i| i as f64 * 0.001).collect();
        let truth = step_at(&t, 1.0, V3::new(0.0, 5.0, 0.0));
        let st = [Step { t_s: 1.0, delta: V3::new(0.0, 5.0, 0.0) }];
        // At the step at once, then out of the band (off-axis too) from 1.3 to 1.4 s.
        let est: Vec<V3> = t
            .iter()
            .map(|&ti| {
                if ti < 1.0 {
                    V3::zeros()
                } else if (1.3..1.4).contains(&ti) {
                    V3::new(0.6, 5.0, 0.0)
                } else {
                    V3::new(0.0, 5.0, 0.0)
                }
            })
            .collect();
        let s = settle(&t, &est, &truth, &st, &ev());
        assert!((s - 0.399).abs() < 1e-6, "{s}");
        assert!(rise(&t, &est, &st, &ev()) < 1e-9);
        // Out of the band at the end of the window: it never settled.
        let late: Vec<V3> = t
            .iter()
            .map(|&ti| {
                if ti < 1.0 {
                    V3::zeros()
                } else if ti < 1.9 {
                    V3::new(0.0, 5.0, 0.0)
                } else {
                    V3::new(0.0, 5.0, 0.6)
                }
            })
            .collect();
        assert_eq!(settle(&t, &late, &truth, &st, &ev()), ev().response_s);
        // A truth that moves (turbulence) moves the target with it.
        let wobble: Vec<V3> = t.iter().zip(&truth).map(|(&ti, y)| y + V3::new(0.0, (20.0 * ti).sin(), 0.0)).collect();
        assert!(settle(&t, &wobble, &wobble, &st, &ev()) < 1e-9);
    }

    #[test]
    fn noise_is_the_spread_of_the_error_not_of_the_truth() {
        let t: Vec<f64> = (0..1000).map(|i| i as f64 * 0.001).collect();
        let truth: Vec<V3> = t.iter().map(|&ti| V3::new((30.0 * ti).sin(), 0.0, 2.0)).collect();
        // The error alternates ±0.1 on x only: std 0.1 on x, 0 elsewhere, mean over axes.
        let est: Vec<V3> = truth.iter().enumerate().map(|(i, y)| y + V3::new(if i % 2 == 0 { 0.1 } else { -0.1 }, 0.0, 0.5)).collect();
        assert!((noise_std(&t, &est, &truth, &ev()) - 0.1 / 3.0).abs() < 1e-9);
        assert!(noise_std(&t, &truth, &truth, &ev()) < 1e-12);
    }

    #[test]
    fn leak_is_peak_over_step() {
        let t: Vec<f64> = (0..4000).map(|i| i as f64 * 0.001).collect();
        let zero = vec![V3::zeros(); t.len()];
        let contact: Vec<V3> = t.iter().map(|&ti| V3::new(if ti < 2.0 { 3.0 } else { 6.0 }, 0.0, 0.0)).collect();
        let est: Vec<V3> = t.iter().map(|&ti| V3::new(0.0, if (2.1..2.2).contains(&ti) { 0.3 } else { 0.0 }, 0.0)).collect();
        assert!((leak_ratio(&t, &est, &zero, &contact, &ev()) - 0.1).abs() < 1e-9);
        // A single-sample spike is smoothed away: 0.3 N for 1 ms in a 50 ms mean is 6 mN.
        let spike: Vec<V3> = t.iter().map(|&ti| V3::new(if (ti - 2.5).abs() < 1e-4 { 0.3 } else { 0.0 }, 0.0, 0.0)).collect();
        assert!(leak_ratio(&t, &spike, &zero, &contact, &ev()) < 0.003);
        // What the truth does is not leak.
        assert!(leak_ratio(&t, &est, &est, &contact, &ev()) < 1e-12);
    }

    #[test]
    fn the_first_contact_is_found_and_scored_without_a_listed_instant() {
        let t: Vec<f64> = (0..4000).map(|i| i as f64 * 0.001).collect();
        let zero = vec![V3::zeros(); t.len()];
        let contact = step_at(&t, 1.234, V3::new(0.0, 0.0, 4.0));
        assert!((first_contact_s(&t, &contact).unwrap() - 1.234).abs() < 1e-9);
        // 0.4 N of the touch shows up as disturbance 0.8 s after it: inside the window.
        let est: Vec<V3> = t.iter().map(|&ti| V3::new(if (2.0..2.1).contains(&ti) { 0.4 } else { 0.0 }, 0.0, 0.0)).collect();
        let none = Evaluation { contact_steps_s: vec![], ..ev() };
        assert!((leak_ratio(&t, &est, &zero, &contact, &none) - 0.1).abs() < 1e-9);
        assert_eq!(first_contact_s(&t, &zero), None);
    }
}
