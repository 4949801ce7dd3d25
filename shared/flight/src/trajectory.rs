//! `trajectory`: the task reference at a time → `reference/setpoint` (and the arm's tool
//! target, `arm/command`).

use crate::arm::hdr;
use crate::scenario::Resolved;
use omav_control::hybrid::SLIDE_SPEED_MPS;
use omav_control::Phase;
use omav_messages::*;
use omav_models::math::{arr3, quat_from_wxyz, quat_to_wxyz, Quat, V3};
use omav_trajectory::task::{SegmentTimes, Setpoint, TaskReference, Waypoint};

/// The landing route's speed along each of its legs (m/s).
pub const LANDING_SPEED_MPS: f64 = 0.25;
/// The landing route's shortest leg (s).
pub const LANDING_MIN_LEG_S: f64 = 2.0;
/// How far above the task's pose the route climbs before it crosses (m), at least to the
/// takeoff's height.
pub const LANDING_CLIMB_M: f64 = 0.10;

/// The operator's landing (`omav ctl land` after `abort`): from where the task stood, backed
/// off the surface, up, across to above the task's start at the takeoff's height, and down
/// onto the start, the tool as at the start, never onto a workpiece. A minimum-snap route
/// planned as a task of four waypoints.
#[derive(Debug, Clone)]
pub struct LandingRoute {
    pub reference: TaskReference,
    pub duration_s: f64,
}

impl LandingRoute {
    /// The route from the task's pose at `task_s`.
    pub fn plan(res: &Resolved, task_s: f64) -> Option<Self> {
        let wps = &res.scenario.waypoint;
        let (first, up) = (wps.first()?, wps.get(1).unwrap_or(wps.first()?));
        let at = res.reference.sample(task_s);
        let push = at.push_w;
        let p0 = at.position_w - if push.norm() > 0.1 { push.normalize() * crate::failsafe::RETREAT_M } else { omav_models::math::V3::zeros() };
        let z_cross = (p0.z + LANDING_CLIMB_M).max(up.position_w_m[2]);
        let rpy = |q: &Quat| {
            let (r, p, y) = q.euler_angles();
            [r.to_degrees(), p.to_degrees(), y.to_degrees()]
        };
        let tool0 = res.reference.sample(first.time_s).tool_b;
        let pts = [
            ([p0.x, p0.y, p0.z], rpy(&at.q_wr), arr3(&at.tool_b)),
            ([p0.x, p0.y, z_cross], rpy(&at.q_wr), arr3(&tool0)),
            ([first.position_w_m[0], first.position_w_m[1], z_cross], first.rpy_deg, arr3(&tool0)),
            (first.position_w_m, first.rpy_deg, arr3(&tool0)),
        ];
        let mut t = 0.0;
        let mut route = Vec::with_capacity(pts.len());
        for (k, (p, r, tool)) in pts.iter().enumerate() {
            if k > 0 {
                let prev = &pts[k - 1].0;
                let d = ((p[0] - prev[0]).powi(2) + (p[1] - prev[1]).powi(2) + (p[2] - prev[2]).powi(2)).sqrt();
                t += (d / LANDING_SPEED_MPS).max(LANDING_MIN_LEG_S);
            }
            route.push(Waypoint { time_s: t, position_w_m: *p, rpy_deg: *r, force_n: 0.0, workpiece: None, tool_b_m: Some(*tool), pass_through: false });
        }
        let reference = TaskReference::new(&route, at.tool_b, &[], SegmentTimes::File).ok()?;
        Some(Self { reference, duration_s: t })
    }
}

/// `trajectory`: samples the task at the control rate.
#[derive(Debug, Clone)]
pub struct TrajectoryCore {
    reference: TaskReference,
    waypoints: Vec<Waypoint>,
    /// Each task workpiece's frame as the controller gets it (eq. 30): where motion capture
    /// (or, in simulation, the world) puts it, else the task's nominal frame.
    workpiece_pose: Vec<([f64; 3], [f64; 4], Quat)>,
    /// The task's nominal frames, what a located frame is checked against.
    nominal: Vec<(V3, Quat)>,
    /// Per segment (the waypoint it leaves): the next segment pushes.
    push_ahead: Vec<bool>,
    seq: u64,
    /// `sensors/workpieces` frames taken, and refused (too far from the task's frame).
    pub located: u64,
    pub refused: u64,
}

impl TrajectoryCore {
    pub fn new(res: &Resolved) -> Self {
        let nominal = res.scenario.workpiece.iter().map(|w| (V3::from(w.position_w_m), quat_from_wxyz(&w.q_wp))).collect();
        // In simulation the world's body of the workpiece's name is where it is (what motion
        // capture would measure of a workpiece on its stand); the vehicle's set has no world
        // and takes the task's frame until motion capture says otherwise.
        let workpiece_pose = res
            .scenario
            .workpiece
            .iter()
            .map(|w| {
                let f = res.scenario.body_of(w);
                (f.position_w_m, f.q_wp, quat_from_wxyz(&f.q_wp))
            })
            .collect();
        let wps = &res.scenario.waypoint;
        // The segment that ends where the push begins: the approach to the surface (not the
        // takeoff or a transit before it, where a touch is no surface of the task's).
        let push_ahead = (0..wps.len()).map(|k| wps.get(k + 1).is_some_and(|w| w.force_n == 0.0) && wps.get(k + 2).is_some_and(|w| w.force_n > 0.0)).collect();
        Self { reference: res.reference.clone(), waypoints: wps.clone(), workpiece_pose, nominal, push_ahead, seq: 0, located: 0, refused: 0 }
    }

    /// Takes the workpieces' frames motion capture located: each within
    /// [`crate::scenario::MAX_WORKPIECE_OFFSET_M`] and [`crate::scenario::MAX_WORKPIECE_TILT_DEG`] of
    /// the task's frame (what the task was planned and checked for) replaces the frame the
    /// controller gets; one farther off is refused and counted (another body of that name, a
    /// workpiece that was moved: the task was not planned for it).
    pub fn locate(&mut self, m: &SensorsWorkpieces) {
        for (i, (p0, q0)) in self.nominal.iter().enumerate().take(MAX_LOCATED_WORKPIECES) {
            if m.located_mask & (1 << i) == 0 {
                continue;
            }
            let w = &m.poses[i];
            let q = quat_from_wxyz(&w.q_wp);
            if crate::scenario::within_tolerance(p0, q0, &V3::from(w.position_w_m), &q) {
                self.workpiece_pose[i] = (w.position_w_m, w.q_wp, q);
                self.located += 1;
            } else {
                self.refused += 1;
            }
        }
    }

    /// The frame the controller gets for workpiece `i` (position, q_WP w first).
    pub fn workpiece(&self, i: usize) -> Option<([f64; 3], [f64; 4])> {
        self.workpiece_pose.get(i).map(|(p, q, _)| (*p, *q))
    }

    /// The setpoint message for time `time_s` (stamped `now_ns`) and the sample behind it.
    pub fn step(&mut self, time_s: f64, now_ns: u64) -> (ReferenceSetpoint, Setpoint) {
        let sp = self.reference.sample(time_s);
        // The phase the task plans (the controller reports the one it is in).
        let planned = if sp.push_n > 0.0 {
            if sp.velocity_w.norm() > SLIDE_SPEED_MPS {
                Phase::Slide
            } else {
                Phase::Contact
            }
        } else if self.waypoints[sp.segment].force_n > 0.0 {
            Phase::Retract
        } else if self.push_ahead[sp.segment] {
            // On the way to a push: a touch now is before the plan (the controller's force
            // guard, omav_control's `early_standoff_m`).
            Phase::Approach
        } else {
            Phase::Free
        };
        (self.message(&sp, planned, now_ns), sp)
    }

    /// The setpoint message `route_s` into the operator's landing route.
    pub fn step_landing(&mut self, route: &LandingRoute, route_s: f64, now_ns: u64) -> ReferenceSetpoint {
        let sp = route.reference.sample(route_s);
        self.message(&sp, Phase::Free, now_ns)
    }

    fn message(&mut self, sp: &Setpoint, planned: Phase, now_ns: u64) -> ReferenceSetpoint {
        self.seq += 1;
        let (wp_pos, wp_q, q_wp) = sp.workpiece.map(|i| self.workpiece_pose[i]).unwrap_or(([0.0; 3], Q_IDENTITY, Quat::identity()));
        ReferenceSetpoint {
            header: hdr(self.seq, now_ns, now_ns),
            position_w_m: arr3(&sp.position_w),
            q_wb: quat_to_wxyz(&sp.q_wr),
            velocity_w_mps: arr3(&sp.velocity_w),
            omega_r_radps: arr3(&sp.omega_r),
            accel_w_mps2: arr3(&sp.accel_w),
            workpiece_position_w_m: wp_pos,
            workpiece_q_wp: wp_q,
            force_ref_p_n: arr3(&(q_wp.inverse() * sp.push_w)),
            tip_target_b_m: arr3(&sp.tool_b),
            phase: planned as u8,
        }
    }
}

/// The rule of the task's time under the operator: in TAKEOFF it runs up to the takeoff's
/// end, in RUNNING it runs, in every other phase it stands. `base_s` is the task's time when
/// the phase began and `elapsed_s` the time since; returns the task's time and whether it
/// runs. The supervisor's phase machine and the set's task clocks (the trajectory's, the
/// collector's) all keep time by it.
pub fn task_time(phase: u8, base_s: f64, elapsed_s: f64, takeoff_end_s: f64) -> (f64, bool) {
    match phase {
        operator::TAKEOFF => {
            let t = base_s + elapsed_s;
            (t.min(takeoff_end_s), t < takeoff_end_s)
        }
        operator::RUNNING => (base_s + elapsed_s, true),
        _ => (base_s, false),
    }
}

/// The task's clock when the operator flies the set: `system/mode.task_s` at its publish
/// time, run on (monotonic) by [`task_time`]. (Before the first `system/mode` a restarted
/// service has none: it waits for one.)
#[derive(Debug, Clone, Copy)]
pub struct TaskClock {
    phase: u8,
    task_s: f64,
    /// The time in the phase (`system/mode.phase_s`) at `at_ns`.
    phase_s: f64,
    at_ns: u64,
    takeoff_end_s: f64,
}

impl TaskClock {
    /// The first start of an operated set: on the ground at the task's start.
    pub fn on_the_ground(takeoff_end_s: f64) -> Self {
        Self { phase: operator::DISARMED, task_s: 0.0, phase_s: 0.0, at_ns: 0, takeoff_end_s }
    }

    pub fn on_mode(&mut self, m: &SystemMode) {
        (self.phase, self.task_s, self.phase_s, self.at_ns) = (m.operator, m.task_s, m.phase_s, m.header.publish_ns);
    }

    /// In LANDING: the time along the landing route at `now_ns`, and the task's time it
    /// leaves from.
    pub fn landing(&self, now_ns: u64) -> Option<(f64, f64)> {
        (self.phase == operator::LANDING).then(|| (self.phase_s + now_ns.saturating_sub(self.at_ns) as f64 * 1e-9, self.task_s))
    }

    /// The task's time at monotonic `now_ns`, and whether it runs.
    pub fn at(&self, now_ns: u64) -> (f64, bool) {
        task_time(self.phase, self.task_s, now_ns.saturating_sub(self.at_ns) as f64 * 1e-9, self.takeoff_end_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tasks_time_runs_in_takeoff_to_its_end_and_while_running_only() {
        use omav_messages::operator as op;
        assert_eq!(task_time(op::TAKEOFF, 1.0, 2.0, 4.0), (3.0, true));
        assert_eq!(task_time(op::TAKEOFF, 3.0, 2.0, 4.0), (4.0, false), "held at the takeoff's end");
        assert_eq!(task_time(op::RUNNING, 4.0, 2.5, 4.0), (6.5, true));
        for still in [op::DISARMED, op::ARMED, op::PAUSED, op::HELD, op::ABORTED, op::LANDING] {
            assert_eq!(task_time(still, 6.5, 3.0, 4.0), (6.5, false));
        }
        let mut c = TaskClock::on_the_ground(4.0);
        assert_eq!(c.at(10_000_000_000), (0.0, false));
        let mode = |phase, task_s, at_ns| SystemMode { header: Header { publish_ns: at_ns, ..Default::default() }, operator: phase, task_s, ..Default::default() };
        c.on_mode(&mode(op::RUNNING, 5.0, 1_000_000_000));
        assert_eq!(c.at(3_000_000_000), (7.0, true));
        c.on_mode(&mode(op::LANDING, 7.0, 3_000_000_000));
        assert_eq!(c.landing(4_000_000_000), Some((1.0, 7.0)));
    }

    /// l_slide aborted pressing on the table: the route backs off, climbs, crosses to above
    /// the start and lands on it, never below the table top while over it.
    #[test]
    fn the_landing_route_goes_around_the_workpiece_to_the_start() {
        let res = crate::scenario::resolve(std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../deploy/scenarios/l_slide.toml"))).unwrap_or_else(|e| panic!("{e}"));
        let r = LandingRoute::plan(&res, 20.0).expect("a route");
        let start = &res.scenario.waypoint[0];
        let end = r.reference.sample(r.duration_s);
        for i in 0..3 {
            assert!((end.position_w[i] - start.position_w_m[i]).abs() < 1e-6, "ends on the start: {:?}", end.position_w);
        }
        let wp = &res.scenario.workpiece[0];
        let p0 = r.reference.sample(0.0).position_w;
        assert!(p0.z > 1.19 + 0.04, "backed off the table first: {p0:?}");
        let mut t = 0.0;
        while t <= r.duration_s {
            let p = r.reference.sample(t).position_w;
            let over = (p.x - wp.position_w_m[0]).abs() < wp.half_size_m[0] && (p.y - wp.position_w_m[1]).abs() < wp.half_size_m[1];
            assert!(!over || p.z > 1.2, "over the table only above the contact height: {p:?} at {t}");
            t += 0.05;
        }
        assert!(r.duration_s < 20.0, "{}", r.duration_s);
    }

    /// The vehicle's set flies a task alone: the wall's frame is the task's until motion
    /// capture locates it; a located frame within the tolerance is what the controller then
    /// gets, one beyond it (another body of that name, a moved workpiece) is refused.
    #[test]
    fn motion_capture_locates_the_workpieces_within_the_tolerance_only() {
        let task = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../deploy/tasks/static_push.toml"));
        let res = crate::scenario::resolve(task).unwrap_or_else(|e| panic!("{e}"));
        let mut core = TrajectoryCore::new(&res);
        let (p0, q0) = core.workpiece(0).unwrap();
        assert_eq!(p0, [1.56, 0.0, 1.0], "the task's frame");
        let at = |dx: f64, tilt_deg: f64| {
            let q = quat_from_wxyz(&q0) * Quat::from_euler_angles(tilt_deg.to_radians(), 0.0, 0.0);
            let mut m = SensorsWorkpieces { located_mask: 1, count: 1, ..Default::default() };
            m.poses[0] = WorkpiecePose { position_w_m: [p0[0] + dx, p0[1], p0[2]], q_wp: quat_to_wxyz(&q) };
            m
        };
        // 2 cm and 2° off: taken; the setpoint carries it while pushing on it.
        core.locate(&at(0.02, 2.0));
        assert_eq!((core.located, core.refused), (1, 0));
        let (p, _) = core.workpiece(0).unwrap();
        assert!((p[0] - 1.58).abs() < 1e-12, "{p:?}");
        let (sp, _) = core.step(12.0, 1);
        assert!((sp.workpiece_position_w_m[0] - 1.58).abs() < 1e-12, "{:?}", sp.workpiece_position_w_m);
        // 8 cm off, or 10° turned: refused, the last good frame kept.
        core.locate(&at(0.08, 0.0));
        core.locate(&at(0.0, 10.0));
        assert_eq!((core.located, core.refused), (1, 2));
        assert!((core.workpiece(0).unwrap().0[0] - 1.58).abs() < 1e-12);
        // A frame where the workpiece was not tracked changes nothing.
        let mut m = at(0.0, 0.0);
        m.located_mask = 0;
        core.locate(&m);
        assert_eq!((core.located, core.refused), (1, 2));
    }

    /// The plan's phase: on the segment that ends where a push begins Approach (a touch then
    /// is early: the controller's force guard), pushing Contact, the takeoff before it Free;
    /// a task that never pushes (the estimator bench, which presses a wall under motion
    /// control) is Free throughout.
    #[test]
    fn the_plan_says_when_it_is_on_its_way_to_a_push() {
        let task = |n: &str| std::path::PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../deploy/tasks")).join(n);
        let mut core = TrajectoryCore::new(&crate::scenario::resolve(&task("static_push.toml")).unwrap_or_else(|e| panic!("{e}")));
        for (t, want) in [(2.0, Phase::Free), (6.0, Phase::Approach), (12.0, Phase::Contact)] {
            assert_eq!(core.step(t, 1).0.phase, want as u8, "static_push at {t} s");
        }
        let mut bench = TrajectoryCore::new(&crate::scenario::resolve(&task("estimator_steps.toml")).unwrap_or_else(|e| panic!("{e}")));
        for t in [2.0, 6.0, 9.0, 20.0] {
            assert_eq!(bench.step(t, 1).0.phase, Phase::Free as u8, "estimator_steps at {t} s");
        }
    }
}
