//! The figures of a process-set run, gathered by the supervisor from the topics: the same
//! [`omav_experiment::Metrics`] `omav experiment` fills, fed with the same messages, so a
//! lockstep run's figures equal the in-process run's.

use omav_experiment::{control_period, n_ticks, plant_config, Metrics, Resolved};
use omav_kit::{drain, Acks, ServiceArgs, ServiceError, ServiceId, IDLE_INTERVAL, READY_TICK, TOPIC_QOS};
use omav_messages::topics as t;
use omav_messages::*;
use omav_runtime::{poll_loop, run_loop, LoopEnd, Ports};

/// Runs until the scenario's last tick (lockstep), a signal or `abort`; returns the accumulated
/// figures, to be finished with the services' counters.
pub fn collect(res: &Resolved, args: &ServiceArgs, abort: &std::sync::atomic::AtomicBool) -> Result<(Metrics, LoopEnd), ServiceError> {
    let me = "collector";
    let p = Ports::new("omav-collector", &args.namespace)?;
    let wake = p.wake_listener(me)?;
    let plant = omav_plant::Plant::new(&plant_config(res, args.seed)).map_err(|e| ServiceError::core(omav_kit::Service::Plant, e))?;
    let mut metrics = Metrics::new(res, args.seed, &plant);
    let mut s_clock = p.subscriber(&t::SIM_CLOCK, &TOPIC_QOS)?;
    let mut s_truth = p.subscriber(&t::SIM_TRUTH, &TOPIC_QOS)?;
    let mut s_cmd = p.subscriber(&t::ACTUATORS_COMMAND, &TOPIC_QOS)?;
    let mut s_est = p.subscriber(&t::ESTIMATE_STATE, &TOPIC_QOS)?;
    let mut acks = Acks::new(&p, ServiceId::Collector, me)?;
    let period = control_period(res);
    let n = n_ticks(res);
    let mut seen_clock = false;
    let mut clock: Option<SimClock> = None;
    let mut truth: Option<SimTruth> = None;
    let mut est: Option<EstimateState> = None;
    let mut ticked = false;
    let end = run_loop(&wake, IDLE_INTERVAL, || {
        if abort.load(std::sync::atomic::Ordering::Relaxed) {
            // The supervisor saw a service fail.
            return Ok(false);
        }
        if !seen_clock {
            acks.ack(READY_TICK)?;
        }
        loop {
            if clock.is_none() {
                clock = s_clock.receive()?;
                ticked = false;
            }
            let Some(c) = clock else { return Ok(true) };
            seen_clock = true;
            let now = c.header.stamp_ns;
            // The truth of this tick was sent before its clock.
            drain(&mut s_truth, |x| {
                if x.header.stamp_ns == now {
                    truth = Some(x)
                }
            })?;
            let Some(tr) = truth else { return Ok(true) };
            if !ticked {
                metrics.tick(&tr);
                ticked = true;
            }
            if c.tick % period == 0 {
                let mut cmd = None;
                drain(&mut s_cmd, |m| {
                    if m.header.stamp_ns == now {
                        cmd = Some(m)
                    }
                })?;
                // The tick's estimate was published before its command (the controller waits
                // on it), so it is drained after the command: drained before, it could still be
                // on its way while the command had already arrived, and the tick would be scored
                // without it.
                drain(&mut s_est, |e| {
                    if e.header.stamp_ns == now {
                        est = Some(e)
                    }
                })?;
                let Some(cmd) = cmd else { return Ok(true) };
                let time = omav_kit::tick_time(res, c.tick);
                metrics.control(time, &tr, &cmd, est.filter(|e| e.header.stamp_ns == now).as_ref());
            }
            acks.ack(c.tick)?;
            (clock, truth) = (None, None);
            if c.tick + 1 == n {
                return Ok(false);
            }
        }
    })?;
    Ok((metrics, end))
}

/// What the real-time collector measured beside the figures.
pub struct RtFigures {
    /// Per hop (µs): ekf = its estimate after the tick's clock; controller = its wrench after
    /// the estimate; bridge = its command after the wrench.
    pub hops: [(&'static str, omav_runtime::Histogram); 3],
}

/// What a terminal shows while a real-time run goes on.
#[derive(Debug, Clone, Default)]
pub struct LiveStatus {
    pub time_s: f64,
    /// The controller's phase (omav_control::Phase as u8).
    pub phase: u8,
    /// |push reference| − |measured push| (N), from the controller's output and the estimate.
    pub force_error_n: f64,
    /// p99 of clock → estimate → wrench → command, summed over the three hops (µs).
    pub loop_p99_us: u64,
    /// system/mode: 0 nominal, 1 degraded, 2 failsafe.
    pub mode: u8,
}

/// How often the real-time collector reads its topics: it is polled, not woken by each
/// sample (1100 wake-ups a second of the supervisor's process, and a notification more per
/// sample in the plant, the EKF and the bridge, until issue 16), 50 times a second. A poll
/// finds at most ≈ 20 samples of a 1 kHz topic, far inside its subscriber buffer
/// (`TOPIC_QOS.subscriber_buffer`, 256) and [`PENDING`].
pub const COLLECTOR_INTERVAL: core::time::Duration = core::time::Duration::from_millis(20);

/// Truths and estimates held until the command of their tick is read (a 1 kHz topic's 256 ms,
/// as its subscriber buffer): past it the oldest truth is scored without one (a controller
/// that stopped), the oldest estimate dropped.
pub const PENDING: usize = 256;

/// `system/mode` messages held between two polls (it comes at every change and every 100 ms:
/// a poll finds one or two); past it the oldest is dropped.
const MODES_PENDING: usize = 64;

/// The live status is refreshed every this many polls (200 ms).
const STATUS_EVERY: u32 = 10;

/// Real time: the figures from what arrives (no acknowledgements), the per-hop latencies and
/// the deadline misses of the topics it watches, until `abort` (the plant has finished).
/// Each poll reads the commands, then every other topic, then scores the commands in order,
/// each against the newest truth published before it and the estimate of its own tick (held
/// in [`PENDING`]-long queues across polls), the truths ticked in time order before it; what
/// is left is scored at the end.
///
/// `truth_namespace`: the truth is another run's (the rig's, `omav hil`, whose plant plays the
/// vehicle's devices for the vehicle's set): its `sim/truth` is read there, the rest here.
/// An operated set's control steps are scored at the task's time (`system/mode`, the
/// trajectory's [`TaskClock`](omav_experiment::flight::TaskClock)) while it runs, and not
/// at all while it stands (on the ground, paused, held, aborted, landing): the reference
/// stands still then, and the vehicle is where the operator put it.
pub fn collect_rt(
    res: &Resolved,
    args: &ServiceArgs,
    truth_namespace: Option<&str>,
    abort: &std::sync::atomic::AtomicBool,
    live: &std::sync::Mutex<LiveStatus>,
) -> Result<(Metrics, RtFigures, LoopEnd), ServiceError> {
    let p = Ports::new("omav-collector", &args.namespace)?;
    let plant = omav_plant::Plant::new(&plant_config(res, args.seed)).map_err(|e| ServiceError::core(omav_kit::Service::Plant, e))?;
    let mut metrics = Metrics::new(res, args.seed, &plant);
    let mut s_clock = p.subscriber(&t::SIM_CLOCK, &TOPIC_QOS)?;
    let truth_ports = match truth_namespace {
        Some(ns) => Some(Ports::new("omav-collector-truth", ns)?),
        None => None,
    };
    let mut s_truth = truth_ports.as_ref().unwrap_or(&p).subscriber(&t::SIM_TRUTH, &TOPIC_QOS)?;
    let mut task_clock = args.operator.then(|| omav_experiment::flight::TaskClock::on_the_ground(omav_experiment::scenario::takeoff_end_s(res)));
    let mut s_cmd = p.subscriber(&t::ACTUATORS_COMMAND, &TOPIC_QOS)?;
    let mut s_est = p.subscriber(&t::ESTIMATE_STATE, &TOPIC_QOS)?;
    let mut s_cw = p.subscriber(&t::CONTROL_WRENCH, &TOPIC_QOS)?;
    let mut s_mode = p.subscriber(&t::SYSTEM_MODE, &TOPIC_QOS)?;
    let mut acks = Acks::new(&p, ServiceId::Collector, "collector")?;
    let mut status = LiveStatus::default();
    let mut polls = 0u32;
    let dt_ns = (1e9 / res.plant.integration.rate_hz).round() as u64;
    // The hops only: the run's deadline misses are the watch's (crate::watch), not counted here.
    let mut meter = crate::latency::LoopMeter::new(&[], &[], dt_ns);
    let mut q = Queues::new();
    let mut seen = false;
    let end = poll_loop(COLLECTOR_INTERVAL, || {
        if !seen {
            acks.ack(READY_TICK)?;
        }

        // The commands first: whatever a command is scored against (its tick's truth and
        // estimate, the operator's phase) was published before it, so it is read below.
        drain(&mut s_cmd, |c| {
            if q.cmds.len() == q.cmds.capacity() {
                q.cmds.remove(0);
            }
            q.cmds.push(c);
        })?;
        drain(&mut s_clock, |c| {
            seen = true;
            meter.stage(0, c.header.stamp_ns, c.header.publish_ns);
        })?;
        drain(&mut s_truth, |x| {
            if q.truths.len() == PENDING {
                // No command came for it in a quarter of a second: scored as it stands.
                let old = q.truths.pop_front().expect("full");
                metrics.tick(&old);
                q.truth = Some(old);
            }
            q.truths.push_back(x);
        })?;
        drain(&mut s_est, |e| {
            meter.stage(1, e.header.stamp_ns, e.header.publish_ns);
            if q.ests.len() == PENDING {
                q.ests.pop_front();
            }
            q.ests.push_back(e);
            q.last_est = Some(e);
        })?;
        drain(&mut s_cw, |w| {
            meter.stage(2, w.header.stamp_ns, w.header.publish_ns);
            status.phase = w.phase;
            let r = (w.force_ref_b_n[0].powi(2) + w.force_ref_b_n[1].powi(2) + w.force_ref_b_n[2].powi(2)).sqrt();
            let f = q.last_est.map(|e| (e.force_i_b_n[0].powi(2) + e.force_i_b_n[1].powi(2) + e.force_i_b_n[2].powi(2)).sqrt()).unwrap_or(0.0);
            status.force_error_n = r - f;
            status.time_s = w.header.stamp_ns as f64 * 1e-9;
        })?;
        drain(&mut s_mode, |m| {
            if q.modes.len() == MODES_PENDING {
                q.modes.pop_front();
            }
            q.modes.push_back(m);
        })?;
        let mut modes = q.modes.iter().peekable();
        for c in &q.cmds {
            // Its hop after the wrench's (read above).
            meter.stage(3, c.header.stamp_ns, c.header.publish_ns);
            // The operator's phase as it was when the command was sent.
            while let Some(m) = modes.next_if(|m| m.header.publish_ns <= c.header.publish_ns) {
                on_mode(m, &mut status, &mut task_clock);
            }
            // The truths published before the command, in time order (by publish time: with
            // the rig's truth, `--truth-from`, its stamps are another clock's).
            while q.truths.front().is_some_and(|x| x.header.publish_ns <= c.header.publish_ns) {
                let x = q.truths.pop_front().expect("front");
                metrics.tick(&x);
                q.truth = Some(x);
            }
            while q.ests.front().is_some_and(|e| e.header.stamp_ns < c.header.stamp_ns) {
                q.ests.pop_front();
            }
            let est = q.ests.front().filter(|e| e.header.stamp_ns == c.header.stamp_ns);
            let time = match &task_clock {
                Some(k) => k.at(c.header.publish_ns),
                None => (omav_kit::tick_time(res, c.header.stamp_ns / dt_ns), true),
            };
            // An operated task the failsafe holds stands from the command the controller
            // released the contact on: the supervisor's HELD follows on its next tick, which a
            // stall of the machine may delay past the release (the back-off was then scored as
            // a contact the force loop lost). An AUTO task's plan runs on through a hold.
            let held = task_clock.is_some() && c.safety >= safety::HOLD;
            match (&q.truth, time) {
                _ if held => metrics.interrupted(),
                (Some(tr), (time, true)) => metrics.control(time, tr, c, est),
                (_, (_, false)) => metrics.interrupted(),
                _ => {}
            }
        }
        for m in modes {
            on_mode(m, &mut status, &mut task_clock);
        }
        q.cmds.clear();
        q.modes.clear();
        if abort.load(std::sync::atomic::Ordering::Relaxed) {
            return Ok(false);
        }
        polls += 1;
        if polls >= STATUS_EVERY {
            polls = 0;
            status.loop_p99_us = meter.loop_p99_us();
            if let Ok(mut l) = live.lock() {
                *l = status.clone();
            }
        }
        Ok(true)
    })?;
    // The truths no command came for (the run's last milliseconds) count as they arrived.
    for x in q.truths.drain(..) {
        metrics.tick(&x);
    }
    let rt = RtFigures { hops: meter.hops };
    Ok((metrics, rt, end))
}

/// `system/mode` as the real-time collector takes it: the live status's mode and the task's
/// clock.
fn on_mode(m: &SystemMode, status: &mut LiveStatus, task_clock: &mut Option<omav_experiment::flight::TaskClock>) {
    status.mode = m.mode;
    if let Some(k) = task_clock.as_mut() {
        k.on_mode(m);
    }
}

/// What the real-time collector holds between polls (allocated once).
struct Queues {
    truths: std::collections::VecDeque<SimTruth>,
    ests: std::collections::VecDeque<EstimateState>,
    cmds: Vec<ActuatorsCommand>,
    modes: std::collections::VecDeque<SystemMode>,
    /// The newest truth scored, and the newest estimate read.
    truth: Option<SimTruth>,
    last_est: Option<EstimateState>,
}

impl Queues {
    fn new() -> Self {
        Self {
            truths: std::collections::VecDeque::with_capacity(PENDING),
            ests: std::collections::VecDeque::with_capacity(PENDING),
            cmds: Vec::with_capacity(PENDING),
            modes: std::collections::VecDeque::with_capacity(MODES_PENDING),
            truth: None,
            last_est: None,
        }
    }
}
