//! `omav latency`: attaches to a running process set (real time) and measures what its
//! messages carry: the end-to-end latency on each armed actuator frame (now − the origin of
//! the newest sensor sample behind it, as the plant measures it), the per-hop latencies
//! (tick clock → estimate → wrench → command, matched by stamp), and the gaps over each
//! watched topic's deadline. It publishes nothing; it is woken like any consumer.

use omav_kit::{drain, ServiceError, TOPIC_QOS};
use omav_messages::topics as t;
use omav_runtime::Histogram;
use omav_runtime::{monotonic_ns, run_loop, Ports};

/// The attaching tool's WaitSet interval (its events wake it at once).
const INTERVAL: core::time::Duration = core::time::Duration::from_millis(5);
/// Slots for matching the same control tick's messages by stamp.
const SLOTS: usize = 64;

pub struct LatencyReport {
    pub e2e: Histogram,
    pub hops: [(&'static str, Histogram); 3],
    pub deadline_misses: Vec<(String, u64)>,
    /// Of those, the machine's ([`crate::witness`]), and the stalls its witness saw.
    pub machine_misses: Vec<(String, u64)>,
    pub machine_stalls: crate::witness::MachineStalls,
    pub duration_s: f64,
}

/// The namespaces of the process sets running now (from their services' processes).
pub fn running_sets() -> Result<Vec<String>, ServiceError> {
    // From the services' processes, whatever the namespace (`omav up` names its sets up<PID>
    // by default, the vehicle's unit `omav`): their command lines carry it.
    let mut out: Vec<String> = Vec::new();
    for f in omav_kit::procs::find_services(None).map_err(|e| ServiceError::Peer(format!("cannot read /proc: {e}")))? {
        if !out.contains(&f.namespace) {
            out.push(f.namespace);
        }
    }
    Ok(out)
}

/// Deadline gaps per watched topic, and the loop's hops matched by stamp: clock (stage 0) →
/// estimate (1) → wrench (2) → command (3). The collector of `omav up` and `omav latency` both
/// measure through it, so their figures are the same quantity.
pub struct LoopMeter {
    watched: Vec<&'static str>,
    limits: Vec<u64>,
    last: Vec<u64>,
    misses: Vec<u64>,
    dt_ns: u64,
    stages: [[(u64, u64); SLOTS]; 4],
    pub hops: [(&'static str, Histogram); 3],
    /// Whose each miss is: the tick source's samples ([`LoopMeter::clock`]) as the witness.
    witness: crate::witness::MachineWitness,
}

impl LoopMeter {
    /// `deadlines`: (topic, ms) of the manifest; `dt_ns`: the plant's tick (the stamp grid).
    pub fn new(watched: &[&'static str], deadlines: &[(String, f64)], dt_ns: u64) -> Self {
        let limits = watched.iter().map(|n| deadlines.iter().find(|(d, _)| d == n).map(|(_, ms)| (*ms * 1e6) as u64).unwrap_or(u64::MAX)).collect();
        Self {
            watched: watched.to_vec(),
            limits,
            last: vec![0; watched.len()],
            misses: vec![0; watched.len()],
            dt_ns: dt_ns.max(1),
            stages: [[(u64::MAX, 0); SLOTS]; 4],
            hops: [("ekf", Histogram::new()), ("controller", Histogram::new()), ("actuator-bridge", Histogram::new())],
            witness: crate::witness::MachineWitness::new(watched.len()),
        }
    }

    /// A `sim/clock` sample (its stamp and publish time): the witness of the machine's stalls.
    pub fn clock(&mut self, stamp_ns: u64, publish_ns: u64) {
        self.witness.tick(stamp_ns, publish_ns);
        self.witness.settle();
    }

    /// A sample of `topic` was published at `publish_ns`: a gap over its deadline is a miss.
    pub fn gap(&mut self, topic: &str, publish_ns: u64) {
        if let Some(i) = self.watched.iter().position(|w| *w == topic) {
            if self.last[i] != 0 && publish_ns.saturating_sub(self.last[i]) > self.limits[i] {
                self.misses[i] += 1;
                self.witness.missed(i, self.limits[i], self.last[i], Some(publish_ns));
            }
            self.last[i] = publish_ns;
        }
    }

    /// A message of loop stage `k` for the tick stamped `stamp_ns`; from stage 1 on, the hop
    /// from the previous stage's message of the same tick is recorded.
    pub fn stage(&mut self, k: usize, stamp_ns: u64, publish_ns: u64) {
        let slot = ((stamp_ns / self.dt_ns) as usize) % SLOTS;
        if k > 0 {
            let (st, pb) = self.stages[k - 1][slot];
            if st == stamp_ns {
                self.hops[k - 1].1.add_ns(publish_ns.saturating_sub(pb));
            }
        }
        self.stages[k][slot] = (stamp_ns, publish_ns);
    }

    /// The loop's p99, summed over the three hops (µs).
    pub fn loop_p99_us(&self) -> u64 {
        self.hops.iter().map(|(_, h)| h.quantile_us(0.99)).sum()
    }

    pub fn deadline_misses(&self) -> Vec<(String, u64)> {
        self.watched.iter().zip(&self.misses).map(|(n, m)| (n.to_string(), *m)).collect()
    }

    /// The end of the measure at `now_ns`: each topic's misses that were the machine's, and the
    /// witness's stalls.
    pub fn machine_misses(&mut self, now_ns: u64) -> (Vec<(String, u64)>, crate::witness::MachineStalls) {
        self.witness.finish(now_ns);
        let w = &self.witness;
        (self.watched.iter().enumerate().map(|(i, n)| (n.to_string(), w.machine_misses(i))).collect(), w.stalls())
    }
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
    // The plant's 1 kHz tick: the stamps of the messages it leads to lie on this grid.
    let mut meter = LoopMeter::new(&["sim/clock", "estimate/state", "control/wrench", "actuators/command", "hw/actuators"], deadlines, 1_000_000);
    let mut e2e = Histogram::new();
    let start = monotonic_ns();
    let stop = start + (duration_s * 1e9) as u64;
    run_loop(&wake, INTERVAL, || {
        drain(&mut s_hw, |h| {
            meter.gap("hw/actuators", h.header.publish_ns);
            // As the plant counts: frames the flight controller flies with a new sample
            // behind them.
            if let Some(origin) = h.timed_origin_ns() {
                e2e.add_ns(monotonic_ns().saturating_sub(origin));
            }
        })?;
        drain(&mut s_clock, |c| {
            meter.gap("sim/clock", c.header.publish_ns);
            meter.clock(c.header.stamp_ns, c.header.publish_ns);
            meter.stage(0, c.header.stamp_ns, c.header.publish_ns);
        })?;
        drain(&mut s_est, |e| {
            meter.gap("estimate/state", e.header.publish_ns);
            meter.stage(1, e.header.stamp_ns, e.header.publish_ns);
        })?;
        drain(&mut s_cw, |w| {
            meter.gap("control/wrench", w.header.publish_ns);
            meter.stage(2, w.header.stamp_ns, w.header.publish_ns);
        })?;
        drain(&mut s_cmd, |c| {
            meter.gap("actuators/command", c.header.publish_ns);
            meter.stage(3, c.header.stamp_ns, c.header.publish_ns);
        })?;
        Ok(monotonic_ns() < stop)
    })?;
    let deadline_misses = meter.deadline_misses();
    let (machine_misses, machine_stalls) = meter.machine_misses(monotonic_ns());
    Ok(LatencyReport { e2e, hops: meter.hops, deadline_misses, machine_misses, machine_stalls, duration_s: (monotonic_ns() - start) as f64 * 1e-9 })
}
