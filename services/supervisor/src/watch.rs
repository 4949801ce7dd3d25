//! The supervisor's watch in real time (`omav up`): it spawns the set, sees a child's death at
//! once (a thread per child blocks in waitpid), reads every service's heartbeat and every
//! topic's samples at its tick ([`crate::poll`]: a stall is a heartbeat missing past the
//! service's `stall_ms`; a deadline miss is a topic's gap or silence past its
//! `deadline_ms`), restarts what fails per the manifest (with backoff, after cleaning the dead
//! node's ports), injects scripted faults, and publishes `system/mode` and `system/health`.
//!
//! The mode follows docs/safety.md: a critical service lost is FAILSAFE, a driver or the
//! recorder lost is DEGRADED, and the bridge's own safety state (on `actuators/command`) and
//! the flight controller's mode (on `sensors/imu`) raise it; NOMINAL returns only when every
//! service runs again and the bridge flies nominally. [`Health`] is the pure part.

use crate::operator::{OperatorCore, SetState, Transition};
use crate::poll::{Polled, Watch};
use crate::preflight::{Gate, SENSOR_TOPICS};
use omav_kit::manifest::{Criticality, Manifest, Restart, ServiceEntry, MAX_BACKOFF_MS};
use omav_kit::{Expect, Out, Service, ServiceError, TOPIC_QOS};
use omav_messages::topics as t;
use omav_messages::{
    fc, mode, operator, safety, service_state, ActuatorsCommand, EstimateState, Header, LinkStatus, OperatorReply, OperatorRequest, SensorsImu, SensorsWorkpieces, SystemHealth, SystemMode,
    MAX_SERVICES,
};
use omav_runtime::{monotonic_ns, poll_loop, LoopEnd, Ports, TypedSubscriber};
use std::process::Child;
use std::sync::mpsc;

/// The supervisor's tick: heartbeats and topics read, fault schedule, exits, restarts,
/// publishing. Its only wake-up: 250 a second (a death is seen by its waitpid thread at once
/// and acted on at the next tick). A deadline miss is not made or lost by the tick's length:
/// a gap is measured between the samples' own publish stamps, and a silence is said at the
/// first tick past its deadline (a 5 ms deadline's silence at most 4 ms late, still before
/// the bridge's own 15 ms timeout on the controller, `CONTROL_TIMEOUT_NS`).
pub const SUPERVISOR_INTERVAL: core::time::Duration = core::time::Duration::from_millis(4);
/// `system/mode` and `system/health` go out at least this often (ns), and `system/mode` at
/// every change.
pub const PUBLISH_PERIOD_NS: u64 = 100_000_000;
/// A service stalled this long (ns) is killed, then restarted per its policy.
pub const STALL_KILL_NS: u64 = 2_000_000_000;
/// A restarted service that has not sent its first heartbeat this long after its spawn is
/// stuck in its start-up (waiting on a port, a device, a peer's file): killed, so that it is
/// restarted again (after the dead nodes' cleaning). Longer than any start-up seen (an EKF
/// restart with its calibration, under load: ≈ 1 s).
pub const RESTART_START_NS: u64 = 10_000_000_000;
/// How long a service may take to exit after SIGTERM before SIGKILL.
pub const GRACE_NS: u64 = 10_000_000_000;
/// Topics silent for less than this before the plant's exit were stopped by its end (ns).
pub const END_SLACK_NS: u64 = 100_000_000;
/// A `delay` fault alternates stop and run for this long (ns).
pub const DELAY_FAULT_SPAN_NS: u64 = 1_000_000_000;

/// The limits of the operator's command service (`omav ctl`): one server (the supervisor),
/// [`operator::MAX_CLIENTS`] clients, one request each, one response per request.
pub const OPERATOR_RPC_QOS: omav_runtime::RpcQos = omav_runtime::RpcQos {
    max_clients: operator::MAX_CLIENTS,
    max_servers: 1,
    max_active_requests_per_client: operator::MAX_ACTIVE_REQUESTS,
    max_response_buffer_size: 1,
    max_nodes: operator::MAX_CLIENTS + 1,
};

/// How the set is flown: on its own (AUTO) or by the operator's commands.
pub struct OperatorConfig {
    /// The set waits for the operator's `arm`, `takeoff` and `start`.
    pub operated: bool,
    /// No command (`status` included) for this long in the air aborts the flight (0: off).
    pub lost_after_ns: u64,
    /// The task's time at the end of its takeoff (its first segment).
    pub takeoff_end_s: f64,
    /// The landing route's duration from a task's time (s).
    pub landing_time: crate::operator::LandingTime,
    /// Where the task starts (the arming gate's "task feasible").
    pub task_start: Option<crate::preflight::TaskStart>,
}

impl Default for OperatorConfig {
    fn default() -> Self {
        Self { operated: false, lost_after_ns: 0, takeoff_end_s: 0.0, landing_time: Box::new(|_| 10.0), task_start: None }
    }
}

/// The [`lost`] bit that names a service (0 for a name that is none).
pub fn lost_bit(service: &str) -> u32 {
    Service::from_name(service).map_or(0, |s| s.lost_bit())
}

/// The failsafe in effect once the named service is lost (docs/safety.md).
pub fn policy(service: &str) -> Option<Expect> {
    Service::from_name(service).ok().and_then(|s| s.policy())
}

/// A child's end, as its watcher saw it.
#[derive(Debug, Clone)]
pub struct Exit {
    pub name: String,
    pub code: Option<i32>,
    pub signal: Option<i32>,
    /// CLOCK_MONOTONIC when waitpid (or the pidfd) returned (ns).
    pub at_ns: u64,
    /// Not our child (an adopted set): its exit status is unknown.
    pub adopted: bool,
    /// It ended after the supervisor's stop (SIGTERM at the end of the run).
    pub at_stop: bool,
}

impl Exit {
    pub fn success(&self) -> bool {
        self.code == Some(0) || (self.adopted && self.at_stop)
    }
    pub fn describe(&self) -> String {
        match (self.code, self.signal) {
            (Some(c), _) => format!("{} (exit {c})", self.name),
            (None, Some(sig)) => format!("{} (signal {sig})", self.name),
            _ => format!("{} (unknown end)", self.name),
        }
    }
}

/// Starts a thread that blocks in waitpid on the child and reports its end.
pub fn watch_child(name: String, mut child: Child, tx: mpsc::Sender<Exit>) -> u32 {
    use std::os::unix::process::ExitStatusExt;
    let pid = child.id();
    std::thread::spawn(move || {
        let st = child.wait();
        let at_ns = monotonic_ns();
        let (code, signal) = st.map(|s| (s.code(), s.signal())).unwrap_or((None, None));
        let _ = tx.send(Exit { name, code, signal, at_ns, adopted: false, at_stop: false });
    });
    pid
}

/// Starts a thread that waits on a pidfd for a process that is not our child (an adopted
/// set) and reports its end.
pub fn watch_adopted(name: String, pid: u32, tx: mpsc::Sender<Exit>) {
    std::thread::spawn(move || {
        let _ = omav_runtime::wait_exit(pid);
        let _ = tx.send(Exit { name, code: None, signal: None, at_ns: monotonic_ns(), adopted: true, at_stop: false });
    });
}

pub use omav_kit::procs::{find_services, Found};

/// A scripted fault.
#[derive(Debug, Clone, PartialEq)]
pub enum FaultAction {
    Kill,
    Term,
    /// SIGSTOP, SIGCONT after this long (ms).
    Stop(f64),
    /// Stop this long (ms), run as long, over [`DELAY_FAULT_SPAN_NS`].
    Delay(f64),
}

#[derive(Debug, Clone)]
pub struct Fault {
    pub spec: String,
    pub action: FaultAction,
    pub service: String,
    pub at_s: f64,
    /// When the signal went (monotonic ns), and then on the log's clock (s), from the newest
    /// IMU sample's offset at that moment.
    pub sent_ns: Option<u64>,
    pub sent_sim_s: Option<f64>,
    /// Stop and delay: when the service next gets SIGCONT / SIGSTOP, and when it ends.
    next_ns: Option<u64>,
    paused: bool,
    ends_ns: u64,
}

/// Parses `ACTION:SERVICE@Ts[+Dms]`: kill, term, stop (D default 300 ms), delay (D default
/// 5 ms).
pub fn parse_fault(spec: &str) -> Result<Fault, String> {
    let bad = || format!("--fault `{spec}`: expected ACTION:SERVICE@SECONDSs[+MILLISECONDSms], e.g. kill:ekf@8s or stop:ekf@8s+300ms (ACTION: kill, term, stop, delay)");
    let (action, rest) = spec.split_once(':').ok_or_else(bad)?;
    let (service, at) = rest.split_once('@').ok_or_else(bad)?;
    let (at, dur) = match at.split_once('+') {
        Some((a, d)) => (a, Some(d.trim_end_matches("ms").parse::<f64>().map_err(|_| bad())?)),
        None => (at, None),
    };
    let at_s: f64 = at.trim_end_matches('s').parse().map_err(|_| bad())?;
    if !at_s.is_finite() || at_s < 0.0 || dur.is_some_and(|d| !d.is_finite() || d <= 0.0 || d > 60_000.0) {
        return Err(bad());
    }
    let action = match action {
        "kill" => FaultAction::Kill,
        "term" => FaultAction::Term,
        "stop" => FaultAction::Stop(dur.unwrap_or(300.0)),
        "delay" => FaultAction::Delay(dur.unwrap_or(5.0)),
        other => return Err(format!("--fault `{spec}`: unknown action `{other}` (kill, term, stop, delay)")),
    };
    if Service::from_name(service).is_err() {
        return Err(format!("--fault `{spec}`: no service named `{service}` (there are: {})", Service::names()));
    }
    Ok(Fault { spec: spec.to_string(), action, service: service.to_string(), at_s, sent_ns: None, sent_sim_s: None, next_ns: None, paused: false, ends_ns: 0 })
}

impl Fault {
    /// The signal this fault sends at monotonic `now_ns`, `elapsed_s` into the run, if one
    /// is due: its first (SIGKILL, SIGTERM or SIGSTOP) once `at_s` has passed, then for a
    /// stop the SIGCONT after its length, and for a delay SIGCONT and SIGSTOP in turn over
    /// [`DELAY_FAULT_SPAN_NS`], ending continued.
    pub fn due(&mut self, now_ns: u64, elapsed_s: f64) -> Option<i32> {
        if self.sent_ns.is_none() {
            if elapsed_s < self.at_s {
                return None;
            }
            self.sent_ns = Some(now_ns);
            return Some(match self.action {
                FaultAction::Kill => omav_runtime::SIGKILL,
                FaultAction::Term => omav_runtime::SIGTERM,
                FaultAction::Stop(ms) | FaultAction::Delay(ms) => {
                    self.paused = true;
                    self.next_ns = Some(now_ns + (ms * 1e6) as u64);
                    self.ends_ns = now_ns + if matches!(self.action, FaultAction::Delay(_)) { DELAY_FAULT_SPAN_NS } else { 0 };
                    omav_runtime::SIGSTOP
                }
            });
        }
        let next = self.next_ns.filter(|n| now_ns >= *n)?;
        let ms = match self.action {
            FaultAction::Stop(ms) | FaultAction::Delay(ms) => ms,
            _ => 0.0,
        };
        if self.paused {
            self.paused = false;
            self.next_ns = (next < self.ends_ns).then(|| now_ns + (ms * 1e6) as u64);
            Some(omav_runtime::SIGCONT)
        } else {
            self.paused = true;
            self.next_ns = Some(now_ns + (ms * 1e6) as u64);
            Some(omav_runtime::SIGSTOP)
        }
    }
}

/// When a dead service is restarted: per its policy, after its backoff (doubling with each
/// restart, at most [`MAX_BACKOFF_MS`]), at most `max_restarts` times in a run.
pub fn restart_at(s: &ServiceEntry, restarts: u32, died_ns: u64) -> Option<u64> {
    if s.restart != Restart::OnFailure || restarts >= s.max_restarts {
        return None;
    }
    let backoff = (s.restart_backoff_ms * 2f64.powi(restarts as i32)).min(MAX_BACKOFF_MS);
    Some(died_ns + (backoff * 1e6) as u64)
}

/// One supervised service's health.
#[derive(Debug, Clone)]
pub struct Watched {
    pub name: String,
    pub bit: u32,
    pub criticality: Criticality,
    pub state: u8,
    pub restarts: u32,
    pub stalls: u32,
    pub deadline_misses: u32,
    pub last_seen_ns: u64,
    /// Heard from at least once (a service still starting up at launch is not "lost").
    pub ever_running: bool,
    pub stalled_since_ns: Option<u64>,
    pub pid: Option<u32>,
    /// When it was last restarted (monotonic ns), if it was.
    pub restarted_ns: Option<u64>,
}

/// The set's health and the mode it implies; pure.
#[derive(Debug, Clone)]
pub struct Health {
    pub services: Vec<Watched>,
    /// The bridge's newest safety state and the flight controller's newest mode.
    pub bridge_safety: u8,
    /// The bridge's strongest safety state since the operator's last tick ([`Self::bridge_cmd`]
    /// raises it, [`Self::ticked`] brings it down to the newest): a hold that came and went
    /// between two ticks still holds the task.
    pub bridge_peak: u8,
    pub fc_mode: u8,
    /// The newest `system/link` of each wire link.
    pub links: [Option<omav_messages::LinkStatus>; omav_messages::MAX_LINKS],
}

impl Health {
    pub fn new(m: &Manifest) -> Self {
        let services = m
            .service
            .iter()
            .map(|s| Watched {
                name: s.name.clone(),
                bit: lost_bit(&s.name),
                criticality: s.criticality,
                state: service_state::STARTING,
                restarts: 0,
                stalls: 0,
                deadline_misses: 0,
                last_seen_ns: 0,
                ever_running: false,
                stalled_since_ns: None,
                pid: None,
                restarted_ns: None,
            })
            .collect();
        Self { services, bridge_safety: safety::NOMINAL, bridge_peak: safety::NOMINAL, fc_mode: fc::OFFBOARD, links: [None; omav_messages::MAX_LINKS] }
    }

    fn lost(&self, w: &Watched) -> bool {
        w.state != service_state::RUNNING && (w.ever_running || w.restarts > 0)
    }

    /// What is lost ([`lost`] bits): every service not running that ran before, and the
    /// sensor behind every wire link reported and not up (connecting, or down: a link is up
    /// only on fresh traffic, `omav_kit::LinkOut`).
    pub fn reason(&self) -> u32 {
        let links = self.links.iter().enumerate().filter(|(_, l)| l.is_some_and(|l| l.state != omav_messages::link::UP)).fold(0, |r, (i, _)| r | link_loses(i as u8));
        self.services.iter().filter(|w| self.lost(w)).fold(links, |r, w| r | w.bit)
    }

    /// NOMINAL, DEGRADED or FAILSAFE, by docs/safety.md.
    pub fn mode(&self) -> u8 {
        let critical = self.services.iter().any(|w| self.lost(w) && w.criticality == Criticality::Critical);
        if critical || self.bridge_safety >= safety::FC_HOLD || self.fc_mode != fc::OFFBOARD {
            mode::FAILSAFE
        } else if self.reason() != 0 || self.bridge_safety != safety::NOMINAL {
            mode::DEGRADED
        } else {
            mode::NOMINAL
        }
    }

    /// The set for the operator's commands: its mode, what is lost, and whether the
    /// failsafe holds the vehicle (FAILSAFE, the bridge at HOLD or beyond, or a loss the
    /// controller answers with a hold).
    pub fn set_state(&self) -> SetState {
        let (md, reason) = (self.mode(), self.reason());
        SetState { mode: md, reason, holding: md == mode::FAILSAFE || self.bridge_peak >= safety::HOLD || reason & omav_messages::lost::HOLDS != 0 }
    }

    /// An `actuators/command`'s safety state, in the order they came.
    pub fn bridge_cmd(&mut self, safety: u8) {
        self.bridge_safety = safety;
        self.bridge_peak = self.bridge_peak.max(safety);
    }

    /// The operator's phase machine has taken [`Self::set_state`]: the peak starts again from
    /// the newest state.
    pub fn ticked(&mut self) {
        self.bridge_peak = self.bridge_safety;
    }

    pub fn heartbeat(&mut self, i: usize, now_ns: u64) {
        let w = &mut self.services[i];
        w.last_seen_ns = now_ns;
        w.ever_running = true;
        w.stalled_since_ns = None;
        if w.state == service_state::STARTING || w.state == service_state::STALLED {
            w.state = service_state::RUNNING;
        }
    }

    /// A death. Whatever stall it had was the dead process's: kept, its successor would be
    /// killed for it as soon as it started (and each one after it, to the restart limit).
    pub fn died(&mut self, i: usize) {
        let w = &mut self.services[i];
        w.state = service_state::DEAD;
        w.pid = None;
        w.stalled_since_ns = None;
    }

    /// The process to kill (so that it is restarted) because it has been stalled for longer
    /// than [`STALL_KILL_NS`].
    pub fn stalled_too_long(&self, i: usize, now_ns: u64) -> Option<u32> {
        let w = &self.services[i];
        w.stalled_since_ns.filter(|since| now_ns.saturating_sub(*since) > STALL_KILL_NS).and(w.pid)
    }

    /// The restarted process to kill because it is still starting [`RESTART_START_NS`] after
    /// its spawn (the first start has its own rule: the set is stopped).
    pub fn stuck_starting(&self, i: usize, now_ns: u64) -> Option<u32> {
        let w = &self.services[i];
        (w.state == service_state::STARTING && w.restarted_ns.is_some_and(|t| now_ns.saturating_sub(t) > RESTART_START_NS)).then_some(w.pid).flatten()
    }

    /// A heartbeat deadline passed; true when this is a new stall.
    pub fn stall(&mut self, i: usize, now_ns: u64) -> bool {
        let w = &mut self.services[i];
        if w.state == service_state::RUNNING {
            w.state = service_state::STALLED;
            w.stalls += 1;
            w.stalled_since_ns = Some(now_ns);
            return true;
        }
        false
    }

    pub fn message(&self, seq: u64, now_ns: u64) -> SystemHealth {
        let mut h = SystemHealth { header: Header { seq, stamp_ns: now_ns, origin_ns: now_ns, publish_ns: now_ns }, n_services: self.services.len().min(MAX_SERVICES) as u32, ..Default::default() };
        for (i, w) in self.services.iter().take(MAX_SERVICES).enumerate() {
            h.state[i] = w.state;
            h.restarts[i] = w.restarts;
            h.last_seen_ns[i] = w.last_seen_ns;
            h.deadline_misses[i] = w.deadline_misses;
            h.stalls[i] = w.stalls;
        }
        for (i, l) in self.links.iter().enumerate() {
            if let Some(l) = l {
                h.link_state[i] = l.state;
                h.link_frames[i] = l.frames;
                h.link_errors[i] = l.errors;
                h.link_lost[i] = l.lost;
                h.link_wkc_errors[i] = l.wkc_errors;
            }
        }
        h
    }
}

/// What a wire link carries ([`lost`] bits): the flight controller's line carries the IMU in
/// and the actuator commands out, so its loss is also the commands' (the flight controller
/// holds on its own offboard-loss timeout; the set holds the task until the operator resumes).
fn link_loses(link: u8) -> u32 {
    use omav_messages::{link, lost};
    match link {
        link::ETHERCAT_FT => lost::FT,
        link::MAVLINK_FC => lost::IMU | lost::ACTUATORS,
        link::NATNET_MOCAP => lost::MOCAP,
        _ => 0,
    }
}

/// After a service failed to start, the longest the others get to finish starting before the
/// set is stopped anyway (ns).
pub const START_FAIL_GRACE_NS: u64 = 3_000_000_000;

/// What happened, when (monotonic ns), for the faults' figures.
#[derive(Debug, Clone, Default)]
pub struct Timeline {
    /// (service index, time) of each death and each new stall.
    pub exits: Vec<(usize, u64)>,
    pub stalls: Vec<(usize, u64)>,
    /// (service index, time) of each restart.
    pub restarts: Vec<(usize, u64)>,
    /// The bridge's safety state and the flight controller's mode at each change, stamped
    /// with the message's publish time.
    pub safety: Vec<(u64, u8)>,
    pub fc_mode: Vec<(u64, u8)>,
    /// (time, mode, reason) at each change of the published mode.
    pub modes: Vec<(u64, u8, u32)>,
    /// The plant's sim time less the monotonic clock (ns), from the newest IMU sample's stamp
    /// and publish time: in real time the two advance together, so this maps the
    /// supervisor's monotonic times (a fault's signal, a restart) onto the log's stamps.
    pub sim_minus_monotonic_ns: Option<i64>,
}

impl Timeline {
    /// The first time at or after `from` that `pred` held for a value of a step signal (with
    /// the value in effect at `from` counted at `from`).
    fn first_at(sig: &[(u64, u8)], from: u64, pred: impl Fn(u8) -> bool) -> Option<u64> {
        let before = sig.iter().rev().find(|(t, _)| *t <= from).map(|(_, v)| *v);
        if before.is_some_and(&pred) {
            return Some(from);
        }
        sig.iter().find(|(t, v)| *t > from && pred(*v)).map(|(t, _)| *t)
    }

    /// detected_ms, failsafe_ms and recovered_ms of a fault sent at `sent` to service `i`.
    pub fn outcome(&self, i: usize, service: &str, sent: u64) -> (Option<f64>, Option<f64>, Option<f64>) {
        let ms = |t: u64| t.saturating_sub(sent) as f64 * 1e-6;
        let detected = self.exits.iter().chain(&self.stalls).filter(|(j, t)| *j == i && *t >= sent).map(|(_, t)| *t).min();
        let failsafe = match policy(service) {
            Some(Expect::Safety(level)) => Self::first_at(&self.safety, sent, |s| s >= level),
            Some(Expect::FcTakesOver) => Self::first_at(&self.fc_mode, sent, |m| m != fc::OFFBOARD),
            None => None,
        };
        let after = detected.into_iter().chain(failsafe).max();
        let modes: Vec<(u64, u8)> = self.modes.iter().map(|(t, m, _)| (*t, *m)).collect();
        let recovered = after.and_then(|a| modes.iter().find(|(t, m)| *t > a && *m == mode::NOMINAL).map(|(t, _)| *t));
        (detected.map(ms), failsafe.map(ms), recovered.map(ms))
    }

    /// When service `i` was first restarted after `sent` (ms after it).
    pub fn restarted_ms(&self, i: usize, sent: u64) -> Option<f64> {
        self.restarts.iter().filter(|(j, t)| *j == i && *t >= sent).map(|(_, t)| t.saturating_sub(sent) as f64 * 1e-6).reduce(f64::min)
    }

    /// The log's time (s) at monotonic `t_ns`, once an IMU sample has been seen.
    pub fn sim_s(&self, t_ns: u64) -> Option<f64> {
        self.sim_minus_monotonic_ns.map(|d| (t_ns as i64 + d) as f64 * 1e-9)
    }
}

/// What the watch ends with.
pub struct Supervised {
    pub end: LoopEnd,
    pub exits: Vec<Exit>,
    pub timeline: Timeline,
    pub health: Health,
    /// Deadline misses per watched topic (episodes: silent past the deadline once counts once).
    pub topic_misses: Vec<(String, u64)>,
    /// Of those, the ones the machine's stalls explain ([`crate::witness`]), per topic.
    pub machine_misses: Vec<(String, u64)>,
    /// The machine's stalls as the witness saw them; None where `sim/clock` is not watched.
    pub machine_stalls: Option<crate::witness::MachineStalls>,
    pub faults: Vec<Fault>,
    /// The operator's phase changes, and the commands answered (command, accepted).
    pub operator: Vec<Transition>,
    pub commands: Vec<(u8, bool)>,
}

struct TopicWatch {
    name: String,
    publisher: Option<usize>,
    seen: bool,
    missing: bool,
    missing_since: u64,
    misses: u64,
}

/// The watch's state between wake-ups: the set's health, what is due, what happened.
struct SetWatch<'m> {
    m: &'m Manifest,
    health: Health,
    topics: Vec<TopicWatch>,
    restart_due: Vec<Option<u64>>,
    /// The cleaning each pending restart waits for (asked at its predecessor's death).
    restart_clean: Vec<u64>,
    cleaner: Cleaner,
    exits: Vec<Exit>,
    timeline: Timeline,
    faults: Vec<Fault>,
    /// The set's tick source, whose end is the run's: the plant (any end of it), or on the
    /// vehicle the clock service (its clean end after `--duration`; a death is restarted).
    clock_idx: Option<usize>,
    clock_done: bool,
    /// When a service died before it was ever heard from (a bad argument, a missing device):
    /// the set cannot fly, so it is stopped rather than left waiting for that service, once
    /// the others have finished starting ([`START_FAIL_GRACE_NS`]).
    start_failed_at: Option<u64>,
    start_ns: u64,
    tx: mpsc::Sender<Exit>,
    /// The last (mode, reason, operator phase) published, when, and the publishing sequence.
    published: (u8, u32, u8),
    last_pub: u64,
    seq: u64,
    op: OperatorCore,
    gate: Gate,
    /// Indices of the sensor topics among the watched ones ([`SENSOR_TOPICS`]), and their
    /// sample totals at the last tick.
    sensor_taps: [Option<usize>; 3],
    sensor_seen: [u64; 3],
    commands: Vec<(u8, bool)>,
}

impl SetWatch<'_> {
    fn n_services(&self) -> usize {
        self.m.service.len()
    }

    /// Heartbeats (a stall is a heartbeat missing past `stall_ms`) and topics' deadlines.
    fn on_events(&mut self, events: &[Watch], now: u64) {
        let n = self.n_services();
        for e in events {
            match *e {
                Watch::Seen(i) if i < n => self.health.heartbeat(i, now),
                Watch::Missed(i) if i < n => {
                    if self.health.stall(i, now) {
                        tracing::warn!(service = %self.health.services[i].name, "service stalled (no heartbeat within its stall_ms)");
                        self.timeline.stalls.push((i, now));
                    }
                }
                Watch::Seen(i) => {
                    let tw = &mut self.topics[i - n];
                    tw.seen = true;
                    tw.missing = false;
                }
                Watch::Missed(i) => {
                    let tw = &mut self.topics[i - n];
                    if tw.seen && !tw.missing && !self.clock_done {
                        tw.missing = true;
                        tw.missing_since = now;
                        tw.misses += 1;
                        if let Some(j) = tw.publisher {
                            self.health.services[j].deadline_misses += 1;
                        }
                    }
                }
            }
        }
    }

    /// The scripted faults' signals due now.
    fn inject_faults(&mut self, now: u64) {
        let elapsed_s = now.saturating_sub(self.start_ns) as f64 * 1e-9;
        for f in self.faults.iter_mut() {
            let Some(pid) = self.m.service.iter().position(|s| s.name == f.service).and_then(|i| self.health.services[i].pid) else { continue };
            if let Some(sig) = f.due(now, elapsed_s) {
                if f.sent_ns == Some(now) {
                    f.sent_sim_s = self.timeline.sim_s(now);
                    tracing::warn!(fault = %f.spec, pid, "fault injected");
                }
                omav_runtime::signal(pid, sig);
            }
        }
    }

    /// Whether every service has either been heard from (its loop runs: a SIGTERM now ends it
    /// cleanly) or ended: a process stopped while it still creates its iceoryx2 node would
    /// leave a half-made node that nobody can clean.
    fn starts_settled(&self) -> bool {
        self.health.services.iter().all(|s| s.ever_running || s.state == service_state::DEAD)
    }

    /// Deaths: the plant's (or the vehicle clock's clean end) ends the run; any other is a
    /// failure, restarted per policy.
    fn on_exits(&mut self, rx: &mpsc::Receiver<Exit>, now: u64) {
        while let Ok(mut e) = rx.try_recv() {
            let Some(i) = self.m.service.iter().position(|s| s.name == e.name) else { continue };
            // Died before its first heartbeat since it was (re)started: perhaps for want of
            // the slots its predecessors' dead ports hold, so its successor waits for them.
            let never_ran = self.health.services[i].state == service_state::STARTING;
            self.health.died(i);
            let w = &mut self.health.services[i];
            self.timeline.exits.push((i, e.at_ns));
            if Some(i) == self.clock_idx && (self.m.service[i].name == Service::Plant.name() || e.success()) {
                // The plant's end is the run's end (an adopted one's status is unknown); so is
                // the vehicle clock's at the run's duration.
                e.at_stop = true;
                self.clock_done = true;
                // The plant's topics fall silent as it finishes, before it exits: not misses.
                for tw in self.topics.iter_mut().filter(|tw| tw.missing && tw.missing_since + END_SLACK_NS > e.at_ns) {
                    tw.misses -= 1;
                    if let Some(j) = tw.publisher {
                        self.health.services[j].deadline_misses -= 1;
                    }
                }
            } else if !w.ever_running && !self.faults.iter().any(|f| f.service == e.name && f.sent_ns.is_some()) {
                tracing::error!(service = %e.name, end = %e.describe(), "service could not start: the set is stopped");
                self.start_failed_at.get_or_insert(now);
            } else {
                tracing::warn!(service = %e.name, end = %e.describe(), restarts = w.restarts, "service died");
                self.restart_due[i] = restart_at(&self.m.service[i], w.restarts, now);
                if self.restart_due[i].is_some() {
                    w.state = service_state::RESTARTING;
                    let asked = self.cleaner.ask();
                    self.restart_clean[i] = if never_ran || waits_for_cleaning(&self.m.service[i]) { asked } else { 0 };
                }
            }
            self.exits.push(e);
        }
    }

    /// Restarts that are due (their backoff passed and the dead node's ports cleaned: its
    /// successor could not open them while they remain, one publisher per topic), and a
    /// stall past [`STALL_KILL_NS`] killed so that it is restarted.
    fn restarts(&mut self, now: u64, spawn: &mut dyn FnMut(&ServiceEntry, u32) -> std::io::Result<Child>) {
        for i in 0..self.n_services() {
            if self.restart_due[i].is_some_and(|d| now >= d) && self.cleaner.has_done(self.restart_clean[i]) {
                self.restart_due[i] = None;
                let w = &mut self.health.services[i];
                w.restarts += 1;
                match spawn(&self.m.service[i], w.restarts) {
                    Ok(child) => {
                        w.pid = Some(watch_child(self.m.service[i].name.clone(), child, self.tx.clone()));
                        w.state = service_state::STARTING;
                        let t = monotonic_ns();
                        w.restarted_ns = Some(t);
                        self.timeline.restarts.push((i, t));
                        tracing::info!(service = %w.name, restart = w.restarts, pid = w.pid, "service restarted");
                    }
                    Err(e) => {
                        tracing::error!(service = %w.name, error = %e, "service could not be restarted");
                        w.state = service_state::DEAD
                    }
                }
            }
            if let Some(pid) = self.health.stalled_too_long(i, now).filter(|_| self.m.service[i].restart == Restart::OnFailure) {
                omav_runtime::signal(pid, omav_runtime::SIGKILL);
            }
            if let Some(pid) = self.health.stuck_starting(i, now) {
                tracing::warn!(service = %self.health.services[i].name, pid, "restarted service still starting: killed");
                omav_runtime::signal(pid, omav_runtime::SIGKILL);
            }
        }
    }

    /// What the set says of itself: the bridge's safety, the wire links, the flight
    /// controller's mode.
    fn read_inputs(
        &mut self,
        s_cmd: &mut TypedSubscriber<ActuatorsCommand>,
        s_link: &mut TypedSubscriber<LinkStatus>,
        s_imu: &mut TypedSubscriber<SensorsImu>,
    ) -> Result<(), omav_runtime::RuntimeError> {
        let (tl, h, op) = (&mut self.timeline, &mut self.health, &mut self.op);
        omav_kit::drain(s_cmd, |c| {
            if tl.safety.last().map(|(_, s)| *s) != Some(c.safety) {
                tl.safety.push((c.header.publish_ns, c.safety));
            }
            h.bridge_cmd(c.safety);
            op.on_rotors(c.rotor_speed_radps.iter().any(|w| *w > 0.0), c.header.publish_ns);
        })?;
        omav_kit::drain(s_link, |l| {
            if let Some(slot) = h.links.get_mut(l.link as usize) {
                *slot = Some(l);
            }
        })?;
        omav_kit::drain(s_imu, |s| {
            tl.sim_minus_monotonic_ns = Some(s.header.stamp_ns as i64 - s.header.publish_ns as i64);
            if tl.fc_mode.last().map(|(_, v)| *v) != Some(s.fc_mode) {
                tl.fc_mode.push((s.header.publish_ns, s.fc_mode));
            }
            h.fc_mode = s.fc_mode;
        })
    }

    /// `system/mode` at each change (of the mode, what is lost, the operator's phase) and
    /// with `system/health` every [`PUBLISH_PERIOD_NS`].
    fn publish(&mut self, now: u64, o_mode: &mut Out<SystemMode>, o_health: &mut Out<SystemHealth>) -> Result<(), omav_runtime::RuntimeError> {
        self.op.tick(now, self.health.set_state());
        self.health.ticked();
        let (md, reason, phase) = (self.health.mode(), self.health.reason(), self.op.phase());
        if (md, reason, phase) == self.published && now.saturating_sub(self.last_pub) < PUBLISH_PERIOD_NS {
            return Ok(());
        }
        if (md, reason) != (self.published.0, self.published.1) {
            self.timeline.modes.push((now, md, reason));
            let name = mode::name(md);
            tracing::warn!(mode = name, lost = reason, "system mode {name}");
        }
        self.published = (md, reason, phase);
        self.last_pub = now;
        self.seq += 1;
        let header = Header { seq: self.seq, stamp_ns: now, origin_ns: now, publish_ns: now };
        o_mode.send(SystemMode { header, mode: md, reason, operator: phase, task_s: self.op.task_s(now), phase_s: self.op.phase_s(now) })?;
        let h = self.health.message(self.seq, now);
        // The arming gate's window takes the health as published (at each change, ≥ 10 Hz).
        self.gate.window().health(&h);
        o_health.send(h)
    }

    /// Feeds the arming gate: the sensor topics' new samples and the estimate (the health in
    /// [`Self::publish`]).
    fn feed_gate(&mut self, now: u64, watched: &Polled, s_est: &mut TypedSubscriber<EstimateState>, s_wp: &mut TypedSubscriber<SensorsWorkpieces>) -> Result<(), omav_runtime::RuntimeError> {
        for (i, tap) in self.sensor_taps.iter().enumerate() {
            if let Some(j) = tap {
                let n = watched.samples(*j);
                self.gate.window().sensor(i, n - self.sensor_seen[i]);
                self.sensor_seen[i] = n;
            }
        }
        let gate = &mut self.gate;
        omav_kit::drain(s_est, |e| gate.window().estimate(&e))?;
        omav_kit::drain(s_wp, |m| gate.window().workpieces(&m))?;
        self.gate.tick(now);
        Ok(())
    }

    /// Answers the operator's commands (`omav ctl`); a command that changes the phase has
    /// `system/mode` published at once.
    fn serve_operator(&mut self, now: u64, server: &OperatorServer, o_mode: &mut Out<SystemMode>, o_health: &mut Out<SystemHealth>) -> Result<(), omav_runtime::RuntimeError> {
        let rx = |e: iceoryx2::port::ReceiveError| omav_runtime::RuntimeError::Transfer { topic: operator::SERVICE, source: e.into() };
        while let Some(req) = server.receive().map_err(rx)? {
            let cmd = req.payload().command;
            let set = self.health.set_state();
            let (md, reason) = (set.mode, set.reason);
            let failing = if cmd == operator::CMD_ARM { self.gate.failing(&self.health.message(self.seq, now)) } else { Vec::new() };
            let a = self.op.command(cmd, now, &failing, set);
            if cmd != operator::CMD_STATUS {
                tracing::warn!(command = operator::COMMAND_NAMES.get(cmd as usize).copied().unwrap_or("?"), accepted = a.accepted, "operator: {}", a.text);
                self.commands.push((cmd, a.accepted));
            }
            self.publish(now, o_mode, o_health)?;
            let mut reply = OperatorReply::new(cmd, a.accepted, self.op.phase(), &a.text);
            (reply.mode, reply.reason, reply.task_s) = (md, reason, self.op.task_s(now));
            // A client that gave up waiting has gone: its answer has nobody to go to.
            if let Err(e) = req.send_copy(reply) {
                tracing::warn!(error = %e, "an operator command's answer could not be sent");
            }
        }
        Ok(())
    }

    /// Stops the set: SIGTERM, then SIGKILL past the grace time; SIGCONT first only for what a
    /// fault left stopped. (A SIGCONT sent to a running service with its SIGTERM is delivered
    /// after it, both pending, lowest number first: iceoryx2 keeps the last signal, so the
    /// service saw a "continue", not the termination, and ran on until the SIGKILL.)
    fn stop(&mut self, rx: &mpsc::Receiver<Exit>) {
        for f in self.faults.iter().filter(|f| f.paused) {
            if let Some(pid) = self.m.service.iter().position(|s| s.name == f.service).and_then(|i| self.health.services[i].pid) {
                omav_runtime::signal(pid, omav_runtime::SIGCONT);
            }
        }
        for w in self.health.services.iter() {
            if let Some(pid) = w.pid {
                omav_runtime::signal(pid, omav_runtime::SIGTERM);
            }
        }
        let deadline = monotonic_ns() + GRACE_NS;
        let mut killed = false;
        while self.health.services.iter().any(|w| w.pid.is_some()) {
            match rx.recv_timeout(core::time::Duration::from_millis(50)) {
                Ok(mut e) => {
                    if let Some(i) = self.m.service.iter().position(|s| s.name == e.name) {
                        self.health.services[i].pid = None;
                    }
                    e.at_stop = true;
                    self.exits.push(e);
                }
                Err(mpsc::RecvTimeoutError::Timeout) if monotonic_ns() > deadline && !killed => {
                    killed = true;
                    for w in self.health.services.iter().filter_map(|w| w.pid) {
                        tracing::warn!(pid = w, "a service ignored SIGTERM for the grace time: SIGKILL");
                        omav_runtime::signal(w, omav_runtime::SIGKILL);
                    }
                }
                Err(mpsc::RecvTimeoutError::Timeout) if monotonic_ns() > deadline + GRACE_NS => break,
                Err(mpsc::RecvTimeoutError::Timeout) => {}
                // Every watcher thread has reported: nobody is left to wait for.
                Err(mpsc::RecvTimeoutError::Disconnected) => break,
            }
        }
    }
}

/// Spawns the set and supervises it until the plant ends (or SIGINT / SIGTERM), then stops
/// every service (SIGTERM, SIGKILL past [`GRACE_NS`]). `spawn` starts one service with a
/// restart count; `status` runs at every housekeeping step (the live status line).
///
/// `adopt`: a set already running (its supervisor died), by manifest order, `None` for a
/// service not running: those are watched through pidfds and the missing ones restarted,
/// instead of spawning the set.
#[allow(clippy::too_many_arguments)]
pub fn supervise(
    m: &Manifest,
    namespace: &str,
    spawn: &mut dyn FnMut(&ServiceEntry, u32) -> std::io::Result<Child>,
    faults: Vec<Fault>,
    adopt: Option<&[Option<u32>]>,
    operator_cfg: OperatorConfig,
    status: &mut dyn FnMut(&Health),
) -> Result<Supervised, ServiceError> {
    let _ = omav_runtime::clean_dead_nodes();
    let p = Ports::new("omav-supervisor", namespace)?;
    let (tx, rx) = mpsc::channel::<Exit>();
    // The watch: every service's heartbeat with its stall deadline, then every topic that
    // has a rate with its deadline (the supervisor's own topics aside), read at each tick.
    let mut watched = Polled::new();
    let now = monotonic_ns();
    for s in &m.service {
        watched.heartbeat(&p, &s.name, (s.stall_ms * 1e6) as u64, now)?;
    }
    let mut topics = Vec::new();
    // (A topic several services publish, system/link, has no single publisher to blame.)
    let single = |name: &str| m.service.iter().filter(|s| s.publishes.iter().any(|p| p == name)).count() <= 1;
    for tp in m.topic.iter().filter(|tp| tp.rate_hz > 0.0 && !omav_kit::manifest::SUPERVISOR_PUBLISHES.contains(&tp.name.as_str()) && single(&tp.name)) {
        if !watched.topic(&p, &tp.name, (tp.deadline_ms * 1e6) as u64)? {
            // The manifest's topics are checked against the code's before the set starts.
            return Err(ServiceError::UnknownTopic(tp.name.clone()));
        }
        let publisher = m.service.iter().position(|s| s.publishes.contains(&tp.name));
        topics.push(TopicWatch { name: tp.name.clone(), publisher, seen: false, missing: false, missing_since: 0, misses: 0 });
    }
    let mut s_cmd = p.subscriber(&t::ACTUATORS_COMMAND, &TOPIC_QOS)?;
    let mut s_imu = p.subscriber(&t::SENSORS_IMU, &TOPIC_QOS)?;
    let mut s_link = p.subscriber(&t::SYSTEM_LINK, &omav_kit::LINK_QOS)?;
    let mut o_mode = Out::new(&p, &t::SYSTEM_MODE, &TOPIC_QOS, false, "supervisor")?;
    let mut o_health = Out::new(&p, &t::SYSTEM_HEALTH, &TOPIC_QOS, false, "supervisor")?;
    let mut s_est = p.subscriber(&t::ESTIMATE_STATE, &TOPIC_QOS)?;
    let mut s_wp = p.subscriber(&t::SENSORS_WORKPIECES, &TOPIC_QOS)?;
    let server: OperatorServer = p.rpc_server(operator::SERVICE, &OPERATOR_RPC_QOS)?;
    let sensor_taps = SENSOR_TOPICS.map(|name| topics.iter().position(|tw: &TopicWatch| tw.name == name));
    let start_ns = monotonic_ns();
    let (oc, now) = (operator_cfg, monotonic_ns());
    let op = match (oc.operated, adopt.is_some()) {
        (true, true) => OperatorCore::adopted(oc.lost_after_ns, oc.takeoff_end_s, oc.landing_time, now),
        (operated, _) => OperatorCore::with_landing(operated, oc.lost_after_ns, oc.takeoff_end_s, oc.landing_time, now),
    };
    let gate = Gate::new(now, m.topic.iter().map(|t| (t.name.clone(), t.rate_hz)).collect(), m.service.iter().map(|s| s.name.clone()).collect(), oc.task_start);
    let mut w = SetWatch {
        m,
        health: Health::new(m),
        topics,
        restart_due: vec![None; m.service.len()],
        restart_clean: vec![0; m.service.len()],
        cleaner: Cleaner::start(),
        exits: Vec::new(),
        timeline: Timeline::default(),
        faults,
        clock_idx: m.service.iter().position(|s| s.name == Service::Plant.name()).or_else(|| m.service.iter().position(|s| s.name == Service::Clock.name())),
        clock_done: false,
        start_failed_at: None,
        start_ns,
        tx,
        published: (u8::MAX, u32::MAX, u8::MAX),
        last_pub: 0,
        seq: 0,
        op,
        gate,
        sensor_taps,
        sensor_seen: [0; 3],
        commands: Vec::with_capacity(64),
    };
    start_or_adopt(&mut w, spawn, adopt)?;
    let end = poll_loop(SUPERVISOR_INTERVAL, || {
        let now = monotonic_ns();
        w.on_events(watched.poll(now)?, now);
        w.inject_faults(now);
        w.on_exits(&rx, now);
        if w.clock_done || w.start_failed_at.is_some_and(|t| w.starts_settled() || now.saturating_sub(t) > START_FAIL_GRACE_NS) {
            return Ok(false);
        }
        w.restarts(now, spawn);
        w.read_inputs(&mut s_cmd, &mut s_link, &mut s_imu)?;
        w.feed_gate(now, &watched, &mut s_est, &mut s_wp)?;
        w.serve_operator(now, &server, &mut o_mode, &mut o_health)?;
        w.publish(now, &mut o_mode, &mut o_health)?;
        status(&w.health);
        Ok(true)
    })?;
    w.stop(&rx);
    w.cleaner.finish();
    let topic_misses = w.topics.iter().map(|tw| (tw.name.clone(), tw.misses)).collect();
    let has_witness = watched.has_witness();
    let wit = watched.finish_witness(monotonic_ns());
    // (The witness judges the same episodes the watch counts; the bound only guards that.)
    let machine_misses = w.topics.iter().enumerate().map(|(j, tw)| (tw.name.clone(), wit.machine_misses(j).min(tw.misses))).collect();
    let machine_stalls = has_witness.then_some(wit.stalls());
    Ok(Supervised { end, exits: w.exits, timeline: w.timeline, health: w.health, topic_misses, machine_misses, machine_stalls, faults: w.faults, operator: w.op.transitions, commands: w.commands })
}

/// The supervisor's end of the operator's command service.
type OperatorServer = iceoryx2::port::server::Server<iceoryx2::prelude::ipc::Service, OperatorRequest, (), OperatorReply, ()>;

/// Whether a successor must wait for its dead predecessor's ports to be cleaned: it must when
/// it publishes a topic that takes one publisher. One that only reads (the recorder: its one
/// publication, `sim/ack`, takes one per service) starts at once beside the dead ports, since
/// every one-publisher topic has subscriber slots to spare; what it misses meanwhile is lost.
pub fn waits_for_cleaning(s: &ServiceEntry) -> bool {
    s.publishes.iter().any(|topic| omav_kit::qos_of(topic).max_publishers <= 1)
}

/// Cleans what dead nodes left in shared memory, on its own thread: under load one cleaning
/// took 3 s (the dead recorder's twenty ports, each in a service that 1 kHz loops are using),
/// and the watch loop must not stop watching meanwhile. Each ask has a number; a restart
/// waits until the cleaning of its number (or a later one) is done.
struct Cleaner {
    tx: Option<mpsc::Sender<u64>>,
    worker: Option<std::thread::JoinHandle<()>>,
    asked: u64,
    done: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

impl Cleaner {
    fn start() -> Self {
        let (tx, rx) = mpsc::channel::<u64>();
        let done = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
        let d = done.clone();
        let worker = std::thread::Builder::new().name("iox2-cleaner".into()).spawn(move || {
            while let Ok(mut asked) = rx.recv() {
                // One cleaning answers every ask made before it started.
                while let Ok(later) = rx.try_recv() {
                    asked = later;
                }
                let t0 = monotonic_ns();
                // Done is stored whatever happens (a node iceoryx2 cannot clean, a panic in
                // it): a restart waits for the cleaning, never for ever.
                let r = std::panic::catch_unwind(omav_runtime::clean_dead_nodes);
                let ms = monotonic_ns().saturating_sub(t0) as f64 * 1e-6;
                match r {
                    Ok(Ok(n)) => tracing::info!(cleaned = n, ms, "dead iceoryx2 nodes cleaned"),
                    Ok(Err(e)) => tracing::warn!(error = %e, ms, "dead iceoryx2 nodes not all cleaned"),
                    Err(_) => tracing::error!(ms, "the dead-node cleaning panicked"),
                }
                d.store(asked, std::sync::atomic::Ordering::Release);
            }
        });
        // Without its thread (none could be made) the loop cleans itself, as before.
        let worker = worker.ok();
        Self { tx: worker.is_some().then_some(tx), worker, asked: 0, done }
    }

    /// Asks for a cleaning; its number.
    fn ask(&mut self) -> u64 {
        self.asked += 1;
        if self.tx.as_ref().is_none_or(|tx| tx.send(self.asked).is_err()) {
            self.tx = None;
            let _ = omav_runtime::clean_dead_nodes();
            self.done.store(self.asked, std::sync::atomic::Ordering::Release);
        }
        self.asked
    }

    /// Waits for the cleaning under way, if any: the caller cleans after the set has ended
    /// and checks what is left, and must not race it.
    fn finish(&mut self) {
        self.tx = None;
        if let Some(w) = self.worker.take() {
            let _ = w.join();
        }
    }

    fn has_done(&self, asked: u64) -> bool {
        self.done.load(std::sync::atomic::Ordering::Acquire) >= asked
    }
}

/// Spawns every service, or (adopting a set whose supervisor died) watches the running ones
/// through pidfds and schedules the missing ones' restart.
fn start_or_adopt(w: &mut SetWatch, spawn: &mut dyn FnMut(&ServiceEntry, u32) -> std::io::Result<Child>, adopt: Option<&[Option<u32>]>) -> Result<(), ServiceError> {
    for (i, s) in w.m.service.iter().enumerate() {
        let h = &mut w.health.services[i];
        match adopt {
            None => {
                let child = spawn(s, 0).map_err(|source| ServiceError::Spawn { service: s.name.clone(), source })?;
                h.pid = Some(watch_child(s.name.clone(), child, w.tx.clone()));
            }
            Some(pids) => match pids.get(i).copied().flatten() {
                Some(pid) => {
                    h.pid = Some(pid);
                    h.ever_running = true;
                    watch_adopted(s.name.clone(), pid, w.tx.clone());
                }
                None if s.restart == Restart::OnFailure => {
                    // Lost while no supervisor ran: restart it now.
                    h.state = service_state::RESTARTING;
                    h.ever_running = true;
                    w.restart_due[i] = Some(w.start_ns);
                }
                None => {
                    h.state = service_state::DEAD;
                    h.ever_running = true;
                }
            },
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use omav_messages::lost;

    fn manifest() -> Manifest {
        omav_kit::manifest::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/sim.toml")).unwrap().manifest
    }

    #[test]
    fn a_lost_critical_service_is_failsafe_a_driver_degraded_and_startup_nominal() {
        let m = manifest();
        let mut h = Health::new(&m);
        assert_eq!(h.mode(), mode::NOMINAL, "a set still starting is not a loss");
        for i in 0..h.services.len() {
            h.heartbeat(i, 1);
        }
        let ekf = m.service.iter().position(|s| s.name == "ekf").unwrap();
        let ft = m.service.iter().position(|s| s.name == "ft-driver").unwrap();
        assert!(h.stall(ft, 2));
        assert!(!h.stall(ft, 3), "one stall, counted once");
        assert_eq!((h.mode(), h.reason()), (mode::DEGRADED, lost::FT));
        h.services[ekf].state = service_state::DEAD;
        assert_eq!((h.mode(), h.reason()), (mode::FAILSAFE, lost::FT | lost::ESTIMATE));
        h.heartbeat(ft, 4);
        h.services[ekf].state = service_state::STARTING;
        assert_eq!(h.mode(), mode::FAILSAFE, "restarted but not yet heard from");
        h.heartbeat(ekf, 5);
        assert_eq!(h.mode(), mode::NOMINAL);
        h.bridge_cmd(safety::HOLD);
        assert_eq!(h.mode(), mode::DEGRADED, "the bridge still holds: not NOMINAL yet");
        h.fc_mode = fc::HOLD;
        assert_eq!(h.mode(), mode::FAILSAFE);
    }

    /// The controller held for a few milliseconds between two of the supervisor's ticks (a
    /// stale estimate, then a fresh one): the tick after still sees the hold, once.
    #[test]
    fn a_hold_between_two_ticks_still_holds_the_task() {
        let m = manifest();
        let mut h = Health::new(&m);
        for i in 0..h.services.len() {
            h.heartbeat(i, 1);
        }
        h.ticked();
        for s in [safety::NOMINAL, safety::HOLD, safety::HOLD, safety::NOMINAL] {
            h.bridge_cmd(s);
        }
        assert_eq!(h.mode(), mode::NOMINAL, "the newest state is the mode's");
        assert!(h.set_state().holding, "the hold between the ticks");
        h.ticked();
        assert!(!h.set_state().holding, "and only until the tick that took it");
    }

    #[test]
    fn a_link_not_up_is_not_nominal() {
        use omav_messages::{link, LinkStatus};
        let m = manifest();
        let mut h = Health::new(&m);
        for i in 0..h.services.len() {
            h.heartbeat(i, 1);
        }
        assert_eq!(h.mode(), mode::NOMINAL);
        h.links[link::NATNET_MOCAP as usize] = Some(LinkStatus { link: link::NATNET_MOCAP, state: link::CONNECTING, ..Default::default() });
        assert_eq!((h.mode(), h.reason()), (mode::DEGRADED, lost::MOCAP), "connecting is not NOMINAL");
        h.links[link::NATNET_MOCAP as usize] = Some(LinkStatus { link: link::NATNET_MOCAP, state: link::UP, ..Default::default() });
        assert_eq!(h.mode(), mode::NOMINAL);
        h.links[link::ETHERCAT_FT as usize] = Some(LinkStatus { link: link::ETHERCAT_FT, state: link::DOWN, ..Default::default() });
        assert_eq!((h.mode(), h.reason()), (mode::DEGRADED, lost::FT));
    }

    #[test]
    fn fault_figures_come_from_the_timeline() {
        let mut tl = Timeline::default();
        let sent = 1_000_000_000;
        tl.exits.push((4, sent + 1_000_000));
        tl.safety = vec![(0, safety::NOMINAL), (sent + 3_000_000, safety::HOLD), (sent + 400_000_000, safety::NOMINAL)];
        tl.modes = vec![(0, mode::NOMINAL, 0), (sent + 1_500_000, mode::FAILSAFE, lost::ESTIMATE), (sent + 420_000_000, mode::NOMINAL, 0)];
        let (d, f, r) = tl.outcome(4, "ekf", sent);
        assert_eq!((d, f, r), (Some(1.0), Some(3.0), Some(420.0)));
        // The controller's policy asks for more than HOLD: not met by this timeline.
        assert_eq!(tl.outcome(4, "controller", sent).1, None);
    }

    #[test]
    fn fault_specs_parse_and_bad_ones_say_why() {
        let f = parse_fault("stop:ekf@8s+300ms").unwrap();
        assert_eq!((f.action, f.service.as_str(), f.at_s), (FaultAction::Stop(300.0), "ekf", 8.0));
        assert_eq!(parse_fault("kill:controller@20s").unwrap().action, FaultAction::Kill);
        assert!(parse_fault("explode:ekf@1s").unwrap_err().contains("unknown action"));
        assert!(parse_fault("kill:nobody@1s").unwrap_err().contains("no service"));
        assert!(parse_fault("kill:ekf").is_err());
        assert!(parse_fault("stop:ekf@1s+-3ms").is_err());
    }

    #[test]
    fn a_stop_fault_stops_then_continues_once() {
        let mut f = parse_fault("stop:ekf@2s+300ms").unwrap();
        assert_eq!(f.due(1_000, 1.9), None, "not before its time");
        assert_eq!(f.due(2_000_000_000, 2.0), Some(omav_runtime::SIGSTOP));
        assert_eq!(f.sent_ns, Some(2_000_000_000));
        assert_eq!(f.due(2_299_000_000, 2.299), None);
        assert_eq!(f.due(2_300_000_000, 2.3), Some(omav_runtime::SIGCONT));
        assert_eq!(f.due(9_000_000_000, 9.0), None, "a stop continues once and is done");
    }

    #[test]
    fn a_delay_fault_alternates_over_its_span_and_ends_continued() {
        let mut f = parse_fault("delay:controller@1s+100ms").unwrap();
        let ms = 1_000_000u64;
        let t0 = 1_000 * ms;
        let mut sigs = vec![f.due(t0, 1.0).unwrap()];
        let mut t = t0;
        while t < t0 + 3 * DELAY_FAULT_SPAN_NS {
            t += ms;
            if let Some(s) = f.due(t, t as f64 * 1e-9) {
                sigs.push(s);
            }
        }
        assert_eq!(sigs.last(), Some(&omav_runtime::SIGCONT), "it never leaves the service stopped");
        assert!(sigs.windows(2).all(|w| w[0] != w[1]), "stop and continue alternate");
        assert_eq!(sigs.len(), 12, "six pauses of 100 ms, the last begun within the one-second span");
    }

    #[test]
    fn kill_and_term_send_once() {
        let mut f = parse_fault("kill:ekf@0s").unwrap();
        assert_eq!(f.due(5, 0.0), Some(omav_runtime::SIGKILL));
        assert_eq!(f.due(6, 1.0), None);
        assert_eq!(parse_fault("term:ekf@1s").unwrap().due(1, 1.0), Some(omav_runtime::SIGTERM));
        assert!(parse_fault("kill:nobody@1s").is_err());
    }

    #[test]
    fn a_restarted_service_is_not_killed_for_its_dead_predecessors_stall() {
        // Found under load: a SIGKILLed recorder at nice 10 went silent (a stall) 0.6 s before
        // its death was seen; each restart was then killed for that stall, five in a row.
        let m = manifest();
        let mut h = Health::new(&m);
        let i = 0;
        h.services[i].pid = Some(100);
        h.heartbeat(i, 1_000);
        assert!(h.stall(i, 2_000));
        assert_eq!(h.stalled_too_long(i, 2_000 + STALL_KILL_NS + 1), Some(100), "a process stalled too long is killed");
        h.died(i);
        h.services[i].pid = Some(101);
        h.services[i].state = service_state::STARTING;
        assert_eq!(h.stalled_too_long(i, 2_000 + STALL_KILL_NS + 1), None, "the successor starts with no stall");
        assert_eq!(h.stalled_too_long(i, 10 * STALL_KILL_NS), None);
        // A successor that never sends its first heartbeat is killed once, long after.
        h.services[i].restarted_ns = Some(5_000);
        assert_eq!(h.stuck_starting(i, 5_000 + RESTART_START_NS), None);
        assert_eq!(h.stuck_starting(i, 5_001 + RESTART_START_NS), Some(101));
        h.heartbeat(i, 6_000 + RESTART_START_NS);
        assert_eq!(h.stuck_starting(i, 10 * RESTART_START_NS), None, "running: not starting");
        let mut first = Health::new(&m);
        first.services[i].pid = Some(7);
        assert_eq!(first.stuck_starting(i, 10 * RESTART_START_NS), None, "the first start has its own rule");
    }

    #[test]
    fn only_a_service_that_publishes_a_one_publisher_topic_waits_for_the_cleaning() {
        let m = manifest();
        let by = |n: &str| m.service.iter().find(|s| s.name == n).unwrap();
        assert!(!waits_for_cleaning(by("recorder")), "the recorder publishes only sim/ack");
        for s in m.service.iter().filter(|s| s.name != "recorder") {
            assert!(waits_for_cleaning(s), "{} publishes its own topics", s.name);
        }
        // Its successor opens its subscribers beside the dead one's: each topic it reads
        // has a slot for it, after the set's, the watch's, the collector's and the latency
        // tool's (one each at most).
        for topic in &by("recorder").subscribes {
            let readers = m.service.iter().filter(|s| s.subscribes.contains(topic)).count() + 3;
            assert!(readers < omav_kit::qos_of(topic).max_subscribers, "{topic}: {readers} readers and a dead recorder's port fill its slots");
        }
    }

    #[test]
    fn restarts_back_off_and_stop_at_the_limit() {
        let m = manifest();
        let s = m.service.iter().find(|s| s.restart == Restart::OnFailure).unwrap();
        let b = (s.restart_backoff_ms * 1e6) as u64;
        assert_eq!(restart_at(s, 0, 1_000), Some(1_000 + b));
        assert!(restart_at(s, 1, 1_000) > restart_at(s, 0, 1_000), "the backoff grows");
        assert_eq!(restart_at(s, s.max_restarts, 1_000), None, "no restart past max_restarts");
        let never = ServiceEntry { restart: Restart::Never, ..s.clone() };
        assert_eq!(restart_at(&never, 0, 1_000), None);
    }
}
