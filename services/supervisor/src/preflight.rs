//! The preflight checks: what must hold before the vehicle may arm. Each sensor topic at its
//! manifest rate (±10 %), each wire link up, the EKF converged (position and attitude
//! uncertainty below a bound, no sensor lost), the FT path zeroed (the estimated interaction
//! force near zero while nothing touches the tool: the tare and the tool's compensation
//! done), no service stalled, dead or restarting, the vehicle at the task's start, and (motion
//! capture on the wire) the task's workpieces located near their frames. `omav preflight` prints them from a
//! window it watches; the supervisor's [`Gate`] keeps the last second's and refuses
//! `omav ctl arm` while one fails ([`crate::operator`]).

#[cfg(test)]
use omav_messages::WorkpiecePose;
use omav_messages::{link, service_state, EstimateState, SensorsWorkpieces, SystemHealth, MAX_LOCATED_WORKPIECES};
use omav_models::math::{quat_from_wxyz, V3};

/// A sensor topic's rate may be this far from its manifest rate (fraction).
pub const RATE_TOLERANCE: f64 = 0.10;
/// The EKF is converged when its position and attitude standard deviations are below these.
pub const MAX_POSITION_SIGMA_M: f64 = 0.01;
pub const MAX_ATTITUDE_SIGMA_RAD: f64 = 0.02;
/// The FT path is zeroed when the estimated interaction force, averaged over the window, is
/// below this (N) while nothing touches the tool.
pub const MAX_TARED_FORCE_N: f64 = 0.5;
/// What the window saw.
#[derive(Debug, Clone, Default)]
pub struct Observed {
    pub window_s: f64,
    /// Samples per sensor topic in the window.
    pub samples: Vec<(&'static str, u64)>,
    pub health: Option<SystemHealth>,
    /// Restarts counted by the supervisor at the window's start (per service).
    pub restarts_at_start: Option<Vec<u32>>,
    pub estimate: Option<EstimateState>,
    /// Mean estimated interaction force f̂_i over the window (body frame, N).
    pub ft_mean_n: Option<[f64; 3]>,
    /// The newest `sensors/workpieces` of the window.
    pub workpieces: Option<SensorsWorkpieces>,
}

/// One check: its name, what was seen, and the verdict (None: does not apply to this set).
#[derive(Debug, Clone, PartialEq)]
pub struct Check {
    pub name: String,
    pub value: String,
    pub pass: Option<bool>,
}

/// The vehicle must stand this close to the task's start to arm (m): the takeoff flies from
/// the start, and a vehicle elsewhere would jump to it.
pub const MAX_START_OFFSET_M: f64 = 0.30;
/// ... and be turned this close to the start's heading (rad, 15°).
pub const MAX_START_YAW_RAD: f64 = 0.26;

/// Where the task starts (its first waypoint): position and heading; and its workpieces.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskStart {
    pub position_w_m: [f64; 3],
    pub yaw_rad: f64,
    /// The task's workpieces: name and nominal frame (position, q_WP w first).
    pub workpieces: Vec<(String, [f64; 3], [f64; 4])>,
}

impl TaskStart {
    /// The first waypoint of `res`'s task, and its workpieces.
    pub fn of(res: &omav_experiment::Resolved) -> Option<Self> {
        let workpieces = res.scenario.workpiece.iter().map(|w| (w.name.clone(), w.position_w_m, w.q_wp)).collect();
        res.scenario.waypoint.first().map(|w| Self { position_w_m: w.position_w_m, yaw_rad: w.rpy_deg[2].to_radians(), workpieces })
    }
}

/// The "workpieces located" check: on a set whose motion capture is on the wire (the vehicle,
/// the rig), every workpiece the task names located in the window's newest
/// `sensors/workpieces`, within the trajectory's tolerance of the task's frame (else the
/// controller would push on the task's frame, not on the workpiece).
fn workpieces_check(o: &Observed, start: Option<&TaskStart>) -> Check {
    let name = "workpieces located".to_string();
    let Some(s) = start else { return Check { name, value: "not an operated set (its task flies on its own)".into(), pass: None } };
    if s.workpieces.is_empty() {
        return Check { name, value: "the task names none".into(), pass: None };
    }
    let mocap_on_wire = o.health.as_ref().is_some_and(|h| !(h.link_frames[2] == 0 && h.link_state[2] == link::DOWN));
    if !mocap_on_wire {
        return Check { name, value: "motion capture not on the wire (in simulation the world's frames)".into(), pass: None };
    }
    let Some(m) = &o.workpieces else { return Check { name, value: "no sensors/workpieces".into(), pass: Some(false) } };
    let mut seen = Vec::new();
    let mut ok = true;
    for (i, (n, p0, q0)) in s.workpieces.iter().enumerate() {
        if i >= MAX_LOCATED_WORKPIECES || m.located_mask & (1 << i) == 0 {
            seen.push(format!("{n} not located"));
            ok = false;
            continue;
        }
        let (p, q) = (V3::from(m.poses[i].position_w_m), quat_from_wxyz(&m.poses[i].q_wp));
        let (p0, q0) = (V3::from(*p0), quat_from_wxyz(q0));
        let within = omav_experiment::scenario::within_tolerance(&p0, &q0, &p, &q);
        ok &= within;
        seen.push(format!("{n} {:.3} m, {:.1}° from the task's frame", (p - p0).norm(), q0.angle_to(&q).to_degrees()));
    }
    let limits = format!(" (≤ {} m, ≤ {}°)", omav_experiment::scenario::MAX_WORKPIECE_OFFSET_M, omav_experiment::scenario::MAX_WORKPIECE_TILT_DEG);
    Check { name, value: seen.join(", ") + &limits, pass: Some(ok) }
}

/// The checks, from what was seen, the manifest's rates (topic, Hz) and the task's start
/// (None: not known, the check does not apply).
pub fn checks(o: &Observed, rates: &[(String, f64)], service_names: &[String], start: Option<&TaskStart>) -> Vec<Check> {
    let mut out = Vec::new();
    for (topic, n) in &o.samples {
        let want = rates.iter().find(|(name, _)| name == topic).map(|(_, r)| *r).unwrap_or(0.0);
        let got = *n as f64 / o.window_s.max(1e-9);
        let ok = want > 0.0 && (got - want).abs() <= RATE_TOLERANCE * want;
        out.push(Check { name: format!("rate {topic}"), value: format!("{got:.1} Hz (manifest {want:.0} Hz ±{:.0} %)", RATE_TOLERANCE * 100.0), pass: Some(ok) });
    }
    for (i, name) in link::NAMES.iter().enumerate() {
        let (value, pass) = match &o.health {
            None => ("no system/health".to_string(), Some(false)),
            // A set on the hw/* topics has no wire links: nothing to check.
            Some(h) if h.link_frames[i] == 0 && h.link_state[i] == link::DOWN => ("not on the wire".to_string(), None),
            Some(h) => {
                let state = omav_messages::link::state_name(h.link_state[i].min(omav_messages::link::UP));
                (format!("{state}, {} frames, {} errors, {} lost", h.link_frames[i], h.link_errors[i], h.link_lost[i]), Some(h.link_state[i] == link::UP))
            }
        };
        out.push(Check { name: format!("link {name}"), value, pass });
    }
    match &o.estimate {
        None => out.push(Check { name: "ekf converged".into(), value: "no estimate/state".into(), pass: Some(false) }),
        Some(e) => {
            let sigma = |i: usize| e.cov_diag[i].max(0.0).sqrt();
            let pos = (0..3).map(sigma).fold(0.0, f64::max);
            let att = (3..6).map(sigma).fold(0.0, f64::max);
            let ok = pos <= MAX_POSITION_SIGMA_M && att <= MAX_ATTITUDE_SIGMA_RAD && e.sensors_lost == 0;
            out.push(Check {
                name: "ekf converged".into(),
                value: format!("σ position {:.4} m (≤ {MAX_POSITION_SIGMA_M}), σ attitude {:.4} rad (≤ {MAX_ATTITUDE_SIGMA_RAD}), sensors lost {:#x}", pos, att, e.sensors_lost),
                pass: Some(ok),
            });
        }
    }
    match o.ft_mean_n {
        None => out.push(Check { name: "ft tared".into(), value: "no estimate/state".into(), pass: Some(false) }),
        Some(f) => {
            let n = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
            out.push(Check { name: "ft tared".into(), value: format!("|mean f̂_i| {n:.3} N (≤ {MAX_TARED_FORCE_N} N, nothing touching)"), pass: Some(n <= MAX_TARED_FORCE_N) });
        }
    }
    match &o.health {
        None => out.push(Check { name: "services".into(), value: "no system/health".into(), pass: Some(false) }),
        Some(h) => {
            let n = (h.n_services as usize).min(h.state.len());
            let mut bad = Vec::new();
            for i in 0..n {
                let name = service_names.get(i).map(String::as_str).unwrap_or("?");
                let restarted = o.restarts_at_start.as_ref().is_some_and(|r| r.get(i).is_some_and(|r0| h.restarts[i] > *r0));
                match h.state[i] {
                    service_state::RUNNING if !restarted => {}
                    service_state::RUNNING => bad.push(format!("{name} restarted")),
                    service_state::STALLED => bad.push(format!("{name} stalled")),
                    service_state::DEAD => bad.push(format!("{name} dead")),
                    service_state::RESTARTING => bad.push(format!("{name} restarting")),
                    _ => bad.push(format!("{name} starting")),
                }
            }
            let value = if bad.is_empty() { format!("{n} running") } else { bad.join(", ") };
            out.push(Check { name: "services".into(), value, pass: Some(bad.is_empty()) });
        }
    }
    out.push(workpieces_check(o, start));
    out.push(match (start, &o.estimate) {
        (None, _) => Check { name: "task feasible".into(), value: "not an operated set (its task flies on its own)".into(), pass: None },
        (Some(_), None) => Check { name: "task feasible".into(), value: "no estimate/state".into(), pass: Some(false) },
        (Some(s), Some(e)) => {
            let d = (0..3).map(|i| (e.position_w_m[i] - s.position_w_m[i]).powi(2)).sum::<f64>().sqrt();
            let [w, x, y, z] = e.q_wb;
            let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
            let dyaw = (yaw - s.yaw_rad + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI;
            Check {
                name: "task feasible".into(),
                value: format!("{d:.3} m (≤ {MAX_START_OFFSET_M}) and {:.1}° (≤ {:.0}°) from the task's start", dyaw.abs().to_degrees(), MAX_START_YAW_RAD.to_degrees()),
                pass: Some(d <= MAX_START_OFFSET_M && dyaw.abs() <= MAX_START_YAW_RAD),
            }
        }
    });
    out
}

/// The sensor topics whose rates are checked.
pub const SENSOR_TOPICS: [&str; 3] = ["sensors/ft", "sensors/imu", "sensors/mocap"];

/// Accumulates one window of what the checks read, from the samples as they come.
#[derive(Debug, Clone)]
pub struct Window {
    started_ns: u64,
    counts: [u64; 3],
    fi_sum: [f64; 3],
    n_est: u64,
    estimate: Option<EstimateState>,
    health: Option<SystemHealth>,
    restarts_at_start: Option<Vec<u32>>,
    workpieces: Option<SensorsWorkpieces>,
}

impl Window {
    pub fn new(now_ns: u64) -> Self {
        Self { started_ns: now_ns, counts: [0; 3], fi_sum: [0.0; 3], n_est: 0, estimate: None, health: None, restarts_at_start: None, workpieces: None }
    }

    pub fn workpieces(&mut self, m: &SensorsWorkpieces) {
        self.workpieces = Some(*m);
    }

    /// `n` samples of sensor topic `i` ([`SENSOR_TOPICS`]).
    pub fn sensor(&mut self, i: usize, n: u64) {
        self.counts[i] += n;
    }

    pub fn estimate(&mut self, e: &EstimateState) {
        self.n_est += 1;
        for (s, v) in self.fi_sum.iter_mut().zip(e.force_i_b_n) {
            *s += v;
        }
        self.estimate = Some(*e);
    }

    pub fn health(&mut self, h: &SystemHealth) {
        if self.restarts_at_start.is_none() {
            self.restarts_at_start = Some(h.restarts.to_vec());
        }
        self.health = Some(*h);
    }

    /// What the window saw, up to `now_ns`.
    pub fn observed(&self, now_ns: u64) -> Observed {
        Observed {
            window_s: now_ns.saturating_sub(self.started_ns) as f64 * 1e-9,
            samples: SENSOR_TOPICS.iter().zip(self.counts).map(|(t, n)| (*t, n)).collect(),
            health: self.health,
            restarts_at_start: self.restarts_at_start.clone(),
            estimate: self.estimate,
            ft_mean_n: (self.n_est > 0).then(|| self.fi_sum.map(|s| s / self.n_est as f64)),
            workpieces: self.workpieces,
        }
    }
}

/// The supervisor's arming gate: the checks on the last complete window of
/// [`GATE_WINDOW_NS`] (a rate needs a window; the newest one is always at most two old).
#[derive(Debug, Clone)]
pub struct Gate {
    current: Window,
    last: Option<Observed>,
    rates: Vec<(String, f64)>,
    names: Vec<String>,
    start: Option<TaskStart>,
}

/// The gate's window (ns).
pub const GATE_WINDOW_NS: u64 = 1_000_000_000;

impl Gate {
    /// With the manifest's topic rates (topic, Hz) and service names, and the task's start.
    pub fn new(now_ns: u64, rates: Vec<(String, f64)>, names: Vec<String>, start: Option<TaskStart>) -> Self {
        Self { current: Window::new(now_ns), last: None, rates, names, start }
    }

    /// The window being filled.
    pub fn window(&mut self) -> &mut Window {
        &mut self.current
    }

    /// Closes the window once it is [`GATE_WINDOW_NS`] old.
    pub fn tick(&mut self, now_ns: u64) {
        if now_ns.saturating_sub(self.current.started_ns) >= GATE_WINDOW_NS {
            self.last = Some(self.current.observed(now_ns));
            self.current = Window::new(now_ns);
        }
    }

    /// The checks that fail, each "name: value" (one "no complete window yet" before the
    /// first second); `health`: the set's health now (a service restarting now fails, not
    /// only one in the window).
    pub fn failing(&self, health: &SystemHealth) -> Vec<String> {
        let Some(o) = &self.last else { return vec!["preflight: no complete window yet (the set has run less than 1 s)".into()] };
        let mut o = o.clone();
        // The window's restarts, and the services' state now.
        o.health = Some(*health);
        checks(&o, &self.rates, &self.names, self.start.as_ref()).into_iter().filter(|c| c.pass == Some(false)).map(|c| format!("{}: {}", c.name, c.value)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seen() -> Observed {
        let mut h = SystemHealth { n_services: 2, ..Default::default() };
        h.state[..2].copy_from_slice(&[service_state::RUNNING; 2]);
        h.link_state[1] = link::UP;
        h.link_frames[1] = 1000;
        let mut e = EstimateState { q_wb: [1.0, 0.0, 0.0, 0.0], ..Default::default() };
        e.cov_diag[..6].copy_from_slice(&[1e-6; 6]);
        Observed { window_s: 2.0, samples: vec![("sensors/imu", 1000)], health: Some(h), restarts_at_start: Some(vec![0; 16]), estimate: Some(e), ft_mean_n: Some([0.1, 0.0, 0.0]), workpieces: None }
    }

    fn verdict<'a>(cs: &'a [Check], name: &str) -> &'a Check {
        cs.iter().find(|c| c.name == name).unwrap_or_else(|| panic!("no check {name}: {cs:?}"))
    }

    #[test]
    fn a_healthy_set_passes_and_each_failing_check_is_named() {
        let rates = vec![("sensors/imu".to_string(), 500.0)];
        let names = vec!["imu-driver".to_string(), "ekf".to_string()];
        let start = TaskStart { position_w_m: [0.0, 0.0, 0.0], yaw_rad: 0.0, workpieces: vec![] };
        let cs = checks(&seen(), &rates, &names, Some(&start));
        assert!(cs.iter().all(|c| c.pass != Some(false)), "{cs:?}");
        assert_eq!(verdict(&cs, "task feasible").pass, Some(true));
        assert_eq!(verdict(&checks(&seen(), &rates, &names, None), "task feasible").pass, None, "no task known: not checked");
        assert_eq!(verdict(&cs, "link ethercat-ft").pass, None, "a link this set does not have is not checked");
        // Each fault fails its own check and only it.
        let fails = |o: Observed| checks(&o, &rates, &names, Some(&start)).into_iter().filter(|c| c.pass == Some(false)).map(|c| c.name).collect::<Vec<_>>();
        let mut o = seen();
        o.samples = vec![("sensors/imu", 880)];
        assert_eq!(fails(o), ["rate sensors/imu"], "440 Hz is more than 10 % under 500");
        let mut o = seen();
        o.health.as_mut().unwrap().link_state[1] = link::CONNECTING;
        assert_eq!(fails(o), ["link mavlink-fc"]);
        let mut o = seen();
        o.estimate.as_mut().unwrap().cov_diag[1] = 1e-3;
        assert_eq!(fails(o), ["ekf converged"], "σ 3 cm");
        let mut o = seen();
        o.estimate.as_mut().unwrap().sensors_lost = 1;
        assert_eq!(fails(o), ["ekf converged"]);
        let mut o = seen();
        o.ft_mean_n = Some([0.0, 0.0, 2.0]);
        assert_eq!(fails(o), ["ft tared"]);
        let mut o = seen();
        o.health.as_mut().unwrap().restarts[1] = 1;
        let cs = checks(&o, &rates, &names, Some(&start));
        assert_eq!(verdict(&cs, "services").pass, Some(false));
        assert!(verdict(&cs, "services").value.contains("ekf restarted"), "{cs:?}");
        let mut o = seen();
        o.health.as_mut().unwrap().state[0] = service_state::STALLED;
        assert!(checks(&o, &rates, &names, Some(&start)).iter().any(|c| c.value.contains("imu-driver stalled")));
        // Away from the task's start: 40 cm, or turned 30°.
        let mut o = seen();
        o.estimate.as_mut().unwrap().position_w_m = [0.4, 0.0, 0.3];
        assert_eq!(fails(o), ["task feasible"]);
        let mut o = seen();
        let h = 15f64.to_radians();
        o.estimate.as_mut().unwrap().q_wb = [h.cos(), 0.0, 0.0, h.sin()];
        assert_eq!(fails(o), ["task feasible"], "30° off the start's heading");
        let mut o = seen();
        o.health = None;
        assert!(fails(o).contains(&"services".to_string()), "no health at all fails");
    }

    #[test]
    fn on_the_wire_every_workpiece_of_the_task_must_be_located_near_its_frame() {
        let rates = vec![("sensors/imu".to_string(), 500.0)];
        let names = vec!["imu-driver".to_string(), "ekf".to_string()];
        let q = [1.0, 0.0, 0.0, 0.0];
        let start = TaskStart { position_w_m: [0.0; 3], yaw_rad: 0.0, workpieces: vec![("wall".into(), [1.56, 0.0, 1.0], q), ("table".into(), [0.5, 0.5, 0.75], q)] };
        let check = |o: &Observed| verdict(&checks(o, &rates, &names, Some(&start)), "workpieces located").clone();
        // In simulation (motion capture on the hw/* topics): the world's frames, not checked.
        assert_eq!(check(&seen()).pass, None);
        let mut o = seen();
        let h = o.health.as_mut().unwrap();
        h.link_state[2] = link::UP;
        h.link_frames[2] = 500;
        assert_eq!(check(&o).pass, Some(false), "nothing located yet");
        let mut m = SensorsWorkpieces { count: 2, located_mask: 0b01, ..Default::default() };
        m.poses[0] = WorkpiecePose { position_w_m: [1.57, 0.0, 1.0], q_wp: q };
        m.poses[1] = WorkpiecePose { position_w_m: [0.5, 0.5, 0.75], q_wp: q };
        o.workpieces = Some(m);
        let c = check(&o);
        assert!(c.pass == Some(false) && c.value.contains("table not located"), "{c:?}");
        m.located_mask = 0b11;
        o.workpieces = Some(m);
        let c = check(&o);
        assert!(c.pass == Some(true) && c.value.contains("wall 0.010 m"), "{c:?}");
        // The table found 10 cm from where the task was planned for it: arming refused.
        m.poses[1].position_w_m[0] = 0.6;
        o.workpieces = Some(m);
        assert_eq!(check(&o).pass, Some(false));
        // A task without workpieces: nothing to locate.
        let bare = TaskStart { workpieces: vec![], ..start.clone() };
        assert_eq!(verdict(&checks(&o, &rates, &names, Some(&bare)), "workpieces located").pass, None);
    }
}
