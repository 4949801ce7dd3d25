//! No heap allocation in the flight chain's steady state: the in-process loop (the plant's
//! tick, the three drivers, the EKF with its observers, the trajectory, the hybrid controller
//! and the bridge, in the process set's lockstep order) runs under a counting global
//! allocator, and from the end of a warm-up to the end of the run not one allocation is made.
//! Allocation in a 1 kHz loop is a latency spike waiting for a fragmented heap; everything is
//! sized at start-up instead.

use omav_runtime::alloc_count::{allocations, CountingAllocator};
use std::path::Path;

#[global_allocator]
static COUNTING: CountingAllocator = CountingAllocator;

/// Allocations counted from `from_s` of simulated time to the end, and the control steps
/// they span.
fn steady_state_allocations(scenario: &str, from_s: f64) -> (u64, u64) {
    let res = omav_experiment::resolve(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/scenarios").join(scenario)).unwrap_or_else(|e| panic!("{scenario}: {e}"));
    let (mut at, mut last, mut steps) = (None, 0u64, 0u64);
    omav_experiment::run_observed(&res, 1, &mut omav_experiment::NoSink, |v| {
        let n = allocations();
        if v.time_s >= from_s {
            at.get_or_insert(n);
            steps += 1;
        }
        last = n;
    })
    .unwrap_or_else(|e| panic!("{scenario}: {e}"));
    let at = at.expect("the run reached the end of the warm-up");
    // The counter counts: building the plant, the cores and the metrics allocates.
    assert!(at > 100, "{at} allocations at start-up: is the counting allocator in use?");
    (last - at, steps)
}

/// Take-off, the arm's extension, contact, the L-slide at 3 N and the retract: every phase of
/// the hybrid controller and every EKF update after the first 2 s.
#[test]
fn the_l_slide_allocates_nothing_after_warm_up() {
    let (n, steps) = steady_state_allocations("l_slide.toml", 2.0);
    assert!(steps >= 5000, "{steps} control steps");
    assert_eq!(n, 0, "{n} allocations in {steps} control steps (200 Hz, 1 kHz plant) of l_slide");
}

/// Wind and the virtual disturbance on the stick arm, pushing on a wall.
#[test]
fn the_disturbed_wall_push_allocates_nothing_after_warm_up() {
    let (n, steps) = steady_state_allocations("static_push.toml", 2.0);
    assert!(steps >= 1000, "{steps} control steps");
    assert_eq!(n, 0, "{n} allocations in {steps} control steps of static_push");
}
