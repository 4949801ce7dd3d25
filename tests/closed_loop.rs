//! Closed-loop runs of shipped scenarios over several seeds: the plant carries noise, lags and
//! per-seed parameter mismatch, so one good seed proves little.

use omav_experiment::{run, NoSink};
use omav_tests::scenario;

#[test]
fn hover_holds_within_2_cm_rms_over_seeds_with_no_collision() {
    let res = scenario("hover.toml");
    for seed in 1..=4 {
        let r = run(&res, seed, &mut NoSink).unwrap();
        assert!(r.position_error_rms_m < 0.02, "seed {seed}: {r:?}");
        assert_eq!(r.collisions, 0, "seed {seed}");
        assert!(r.attitude_error_max_deg < 5.0, "seed {seed}: {r:?}");
        assert_eq!(r.saturated_steps, 0, "seed {seed}");
        // It really took off: at the end it is at 1 m.
        assert!(r.min_altitude_m > 0.15, "seed {seed}");
    }
}

#[test]
fn without_what_absorbs_the_mismatch_it_shows() {
    // A control that does not absorb the thrust mismatch must do visibly worse: the test
    // proves the mismatch is real, not that a number looks good. Three things absorb it: the
    // integrators, the thrust calibration (its scale applied to the command) and eq. 37's
    // rejection of the disturbance estimate. Without all three the worst seed is far off;
    // with the calibration alone it holds.
    let mut res = scenario("hover.toml");
    res.controller.motion.k_ri = 0.0;
    res.controller.motion.k_atti = 0.0;
    res.controller.force.reject_disturbance = false;
    let calibrated = (1..=4).map(|s| run(&res, s, &mut NoSink).unwrap().position_error_rms_m).fold(0.0, f64::max);
    res.estimation.input.thrust_calibration_s = 0.0;
    let bare = (1..=4).map(|s| run(&res, s, &mut NoSink).unwrap().position_error_rms_m).fold(0.0, f64::max);
    assert!(bare > 0.03, "{bare}");
    assert!(calibrated < 0.5 * bare, "calibrated {calibrated} vs bare {bare}");
}
