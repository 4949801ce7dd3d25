//! `omav latency`: attaches to a running process set (real time) and measures what its
//! messages carry: the end-to-end latency on each armed actuator frame (now − the origin of
//! the newest sensor sample behind it, as the plant measures it), the per-hop latencies
//! (tick clock → estimate → wrench → command, matched by stamp), and the gaps over each
//! watched topic's deadline. It publishes nothing; it is woken like any consumer.

use crate::realtime::Histogram;
use crate::{drain, ServiceError, TOPIC_QOS};
use omav_messages::topics as t;
use omav_runtime::{monotonic_ns, run_loop, Ports};

/// The attaching tool's WaitSet interval (its events wake it at once).
const INTERVAL: core::time::Duration = core::time::Duration::from_millis(5);
/// Slots for matching the same control tick's messages by stamp.
const SLOTS: usize = 64;

pub struct LatencyReport {
    pub e2e: Histogram,
    pub hops: [(&'static str, Histogram); 3],
    pub deadline_misses: Vec<(String, u64)>,
    pub duration_s: f64,
}

/// The namespaces of the process sets running now (from iceoryx2's service list).
pub fn running_sets() -> Result<Vec<String>, ServiceError> {
    let mut out: Vec<String> = Vec::new();
    for s in omav_runtime::live_services("")? {
        // omav/<namespace>/<topic...>
        let mut parts = s.splitn(3, '/');
        let (_, ns) = (parts.next(), parts.next());
        if let Some(ns) = ns.filter(|n| n.starts_with("up")) {
            if !out.iter().any(|o| o == ns) {
                out.push(ns.to_string());
            }
        }
    }
    Ok(out)
}

/// Measures for `duration_s` of wall time. `deadlines`: (topic, ms) of the manifest.
pub fn measure(namespace: &str, duration_s: f64, deadlines: &[(String, f64)]) -> Result<LatencyReport, ServiceError> {
    let p = Ports::new("omav-latency", namespace)?;
    let wake = p.wake_listener("latency")?;
    let mut s_clock = p.subscriber(&t::SIM_CLOCK, &TOPIC_QOS)?;
    let mut s_est = p.subscriber(&t::ESTIMATE_STATE, &TOPIC_QOS)?;
    let mut s_cw = p.subscriber(&t::CONTROL_WRENCH, &TOPIC_QOS)?;
    let mut s_cmd = p.subscriber(&t::ACTUATORS_COMMAND, &TOPIC_QOS)?;
    let mut s_hw = p.subscriber(&t::HW_ACTUATORS, &TOPIC_QOS)?;
    let watched = ["sim/clock", "estimate/state", "control/wrench", "actuators/command", "hw/actuators"];
    let limits: Vec<u64> = watched.iter().map(|n| deadlines.iter().find(|(d, _)| d == n).map(|(_, ms)| (*ms * 1e6) as u64).unwrap_or(u64::MAX)).collect();
    let (mut last, mut misses) = ([0u64; 5], [0u64; 5]);
    let mut gap = |i: usize, publish_ns: u64| {
        if last[i] != 0 && publish_ns.saturating_sub(last[i]) > limits[i] {
            misses[i] += 1;
        }
        last[i] = publish_ns;
    };
    let slot = |stamp: u64| ((stamp / 1_000_000) as usize) % SLOTS;
    let (mut clock_pub, mut est_pub, mut cw_pub) = ([(u64::MAX, 0u64); SLOTS], [(u64::MAX, 0u64); SLOTS], [(u64::MAX, 0u64); SLOTS]);
    let (mut e2e, mut h_ekf, mut h_ctrl, mut h_bridge) = (Histogram::new(), Histogram::new(), Histogram::new(), Histogram::new());
    let start = monotonic_ns();
    let stop = start + (duration_s * 1e9) as u64;
    run_loop(&wake, INTERVAL, || {
        drain(&mut s_hw, |h| {
            gap(4, h.header.publish_ns);
            if h.armed == 1 {
                e2e.add_ns(monotonic_ns().saturating_sub(h.header.origin_ns));
            }
        })?;
        drain(&mut s_clock, |c| {
            gap(0, c.header.publish_ns);
            clock_pub[slot(c.header.stamp_ns)] = (c.header.stamp_ns, c.header.publish_ns);
        })?;
        drain(&mut s_est, |e| {
            gap(1, e.header.publish_ns);
            let (st, pb) = clock_pub[slot(e.header.stamp_ns)];
            if st == e.header.stamp_ns {
                h_ekf.add_ns(e.header.publish_ns.saturating_sub(pb));
            }
            est_pub[slot(e.header.stamp_ns)] = (e.header.stamp_ns, e.header.publish_ns);
        })?;
        drain(&mut s_cw, |w| {
            gap(2, w.header.publish_ns);
            let (st, pb) = est_pub[slot(w.header.stamp_ns)];
            if st == w.header.stamp_ns {
                h_ctrl.add_ns(w.header.publish_ns.saturating_sub(pb));
            }
            cw_pub[slot(w.header.stamp_ns)] = (w.header.stamp_ns, w.header.publish_ns);
        })?;
        drain(&mut s_cmd, |c| {
            gap(3, c.header.publish_ns);
            let (st, pb) = cw_pub[slot(c.header.stamp_ns)];
            if st == c.header.stamp_ns {
                h_bridge.add_ns(c.header.publish_ns.saturating_sub(pb));
            }
        })?;
        Ok(monotonic_ns() < stop)
    })?;
    Ok(LatencyReport {
        e2e,
        hops: [("ekf", h_ekf), ("controller", h_ctrl), ("actuator-bridge", h_bridge)],
        deadline_misses: watched.iter().zip(misses).map(|(n, m)| (n.to_string(), m)).collect(),
        duration_s: (monotonic_ns() - start) as f64 * 1e-9,
    })
}
