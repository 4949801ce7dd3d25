//! The hybrid controller in closed loop: the static push that pins the sign convention.

use omav_experiment::{run_observed, NoSink};
use omav_models::math::{quat_from_wxyz, v3};
use omav_tests::scenario;

#[test]
fn static_push_holds_5_n_on_the_wall_with_the_documented_sign() {
    let res = scenario("static_push.toml");
    for seed in 1..=3 {
        let (mut sum, mut n, mut max_err) = (0.0, 0, 0.0f64);
        let r = run_observed(&res, seed, &mut NoSink, |v| {
            if v.time_s >= 11.0 {
                // Contact force on the vehicle, world frame: the wall (z_P = −x_W) pushes back
                // along −x_W when the tool pushes along +x_W.
                let f_w = quat_from_wxyz(&v.truth.q_wb) * v3(&v.truth.contact_force_b_n);
                sum += -f_w.x;
                n += 1;
                max_err = max_err.max((-f_w.x - 5.0).abs());
                assert_eq!(v.truth.in_contact, 1, "seed {seed}: contact lost at {} s", v.time_s);
            }
        })
        .unwrap();
        let mean = sum / n as f64;
        assert!((mean - 5.0).abs() < 0.25, "seed {seed}: mean push {mean:.3} N (max error {max_err:.2} N)");
        assert_eq!(r.collisions, 0);
    }
}

#[test]
fn force_range_holds_1_to_10_n_without_contact_loss_within_10_percent() {
    let res = scenario("force_range.toml");
    for seed in 1..=2 {
        let r = omav_experiment::run(&res, seed, &mut NoSink).unwrap();
        assert_eq!(r.collisions, 0, "seed {seed}");
        let levels: Vec<_> = r.force_levels.iter().filter(|l| l.level_n >= 1.0 && l.level_n <= 10.0).collect();
        assert_eq!(levels.len(), 4, "seed {seed}: {:?}", r.force_levels);
        for l in levels {
            assert_eq!(l.contact_losses, 0, "seed {seed}: {l:?}");
            assert!(l.mean_relative_error <= 0.10, "seed {seed}: {l:?}");
        }
    }
}

#[test]
fn table_push_makes_a_sideways_force_through_pitch() {
    // ζ = z_B ≠ χ = x_B: the tool is horizontal and pushes down on a table by pitching.
    let res = scenario("table_push.toml");
    for seed in 1..=3 {
        let r = omav_experiment::run(&res, seed, &mut NoSink).unwrap();
        let l = &r.force_levels[0];
        assert!(l.samples_used() > 500, "seed {seed}: too little contact {l:?}");
        assert!((l.mean_push_n - 3.0).abs() < 0.3, "seed {seed}: {l:?}");
        assert_eq!(l.contact_losses, 0, "seed {seed}");
        assert_eq!(r.collisions, 0, "seed {seed}");
    }
}
