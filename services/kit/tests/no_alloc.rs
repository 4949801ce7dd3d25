//! Heap allocation in a real-time service's IO shell once it runs: the WaitSet loop
//! (`run_loop`, with its wake event and heartbeat), publishing a message to iceoryx2 shared
//! memory, waking a consumer and draining a subscriber, 10 000 times after a warm-up, under a
//! counting global allocator. With `no_alloc` of omav-experiment (the flight cores' steps, which
//! allocate nothing) this covers both halves of a service: the pure step and the ports around it.
//!
//! iceoryx2 0.10 itself allocates on this path, and the test holds it to exactly that budget:
//! every loaned sample (`send_copy` → `loan_uninit`) allocates its shared state (an `Rc` of
//! 48 bytes, iceoryx2-cal's single-threaded `ArcSyncPolicy`), and every WaitSet wait that wakes
//! collects the triggered file descriptors in a new `Vec` and pairs them with their deadlines in
//! a second (`wait_and_process_once_with_timeout`, `handle_all_attachments`). The shell adds
//! nothing of its own: a regression in ours fails here, and an iceoryx2 that stops
//! allocating shows as a figure below the budget (then tighten it to zero).

use omav_kit::{drain, TOPIC_QOS};
use omav_messages::{topics as t, ControlWrench, EstimateState};
use omav_runtime::alloc_count::{allocations, CountingAllocator};
use omav_runtime::{run_loop, LoopEnd, Ports};

#[global_allocator]
static COUNTING: CountingAllocator = CountingAllocator;

/// Iterations before counting (iceoryx2 and the WaitSet settle) and counted.
const WARM_UP: u64 = 1_000;
const COUNTED: u64 = 10_000;

#[test]
fn a_service_loop_publishes_wakes_and_drains_without_allocating() {
    let ns = format!("noalloc{}", std::process::id());
    let p = Ports::new("omav-noalloc", &ns).expect("ports");
    let wake = p.wake_listener("noalloc").expect("wake listener");
    let me = p.waker("noalloc").expect("waker");
    let mut o_est = p.publisher(&t::ESTIMATE_STATE, &TOPIC_QOS).expect("publisher");
    let mut s_est = p.subscriber(&t::ESTIMATE_STATE, &TOPIC_QOS).expect("subscriber");
    let mut o_cw = p.publisher(&t::CONTROL_WRENCH, &TOPIC_QOS).expect("publisher");
    let mut s_cw = p.subscriber(&t::CONTROL_WRENCH, &TOPIC_QOS).expect("subscriber");
    let (mut k, mut from, mut received, mut wrenches, mut in_publish) = (0u64, 0u64, 0u64, 0u64, 0u64);
    me.wake().expect("first wake");
    let end = run_loop(&wake, core::time::Duration::from_millis(1), || {
        if k == WARM_UP {
            from = allocations();
        }
        let mut e = EstimateState::default();
        e.header.stamp_ns = k + 1;
        e.q_wb = [1.0, 0.0, 0.0, 0.0];
        let before = allocations();
        o_est.publish(e)?;
        if k >= WARM_UP {
            in_publish += allocations() - before;
        }
        drain(&mut s_est, |e| {
            received += 1;
            let mut cw = ControlWrench::default();
            cw.header.stamp_ns = e.header.stamp_ns;
            cw.q_wb_state = e.q_wb;
            cw.thrust_scale = 1.0;
            let before = allocations();
            o_cw.publish(cw).expect("publish the wrench");
            if k >= WARM_UP {
                in_publish += allocations() - before;
            }
        })?;
        drain(&mut s_cw, |_| wrenches += 1)?;
        me.wake()?; // the next iteration at once, as a producer upstream would
        k += 1;
        Ok(k < WARM_UP + COUNTED)
    })
    .expect("the loop ran");
    let n = allocations() - from;
    assert!(matches!(end, LoopEnd::Done), "{end:?}");
    assert_eq!((received, wrenches), (WARM_UP + COUNTED, WARM_UP + COUNTED), "every message went through");
    assert_eq!((s_est.rejected, s_cw.rejected), (0, 0), "valid messages");
    eprintln!("{n} allocations in {COUNTED} iterations: {in_publish} in iceoryx2's publish, {} in the rest of the loop", n - in_publish);
    assert_eq!(in_publish, 2 * COUNTED, "iceoryx2 0.10: one allocation per loaned sample, none of ours");
    // A wait runs the step once per triggered attachment, so waits ≤ iterations.
    assert!(n - in_publish <= 2 * COUNTED, "iceoryx2 0.10's WaitSet: two Vecs per wait, none of ours: {n}");
}
