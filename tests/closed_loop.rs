//! Closed-loop runs of shipped scenarios over several seeds: the plant carries noise, lags and
//! per-seed parameter mismatch, so one good seed proves little.

use omav_experiment::{run, run_observed, NoSink};
use omav_tests::scenario;

#[test]
fn hover_holds_within_3_mm_rms_over_seeds_with_no_collision() {
    let res = scenario("hover.toml");
    for seed in 1..=4 {
        // The lowest true height over the 20 s hold at 1 m (from 5 s on): a vehicle that never
        // left its legs (0.2 m) or sagged fails it, which the run's minimum over the whole
        // flight (the legs' 0.2 m at the start) could not.
        let mut low_in_hold = f64::INFINITY;
        let r = run_observed(&res, seed, &mut NoSink, |v| {
            if v.time_s >= 5.0 {
                low_in_hold = low_in_hold.min(v.truth.position_w_m[2]);
            }
        })
        .unwrap();
        // 10 seeds gave 0.8–1.1 mm rms and 0.3–1.2° at most (docs/experiments.md).
        assert!(r.position_error_rms_m < 0.003, "seed {seed}: {r:?}");
        assert_eq!(r.collisions, 0, "seed {seed}");
        assert!(r.attitude_error_max_deg < 2.0, "seed {seed}: {r:?}");
        assert_eq!(r.saturated_steps, 0, "seed {seed}");
        assert!(low_in_hold > 0.99, "seed {seed}: down to {low_in_hold} m in the hold at 1 m");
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
