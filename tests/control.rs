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
