//! `controller`: `estimate/state` (or `sim/truth`), `reference/setpoint` and `arm/joint_state`
//! → `control/wrench`, with the controller's part of the failsafe.

use crate::arm::{hdr, start_joints, ArmModel};
use crate::failsafe::{HOLD_ON_LAST_ESTIMATE_NS, RESUME_NS, RETREAT_M};
use crate::scenario::{Resolved, StateSource};
use omav_control::motion::NominalModel;
use omav_control::{ForceReference, HybridController, HybridOutput, KnownSurface, MotionController, MotionReference, Phase, RigidState, WrenchEstimate};
use omav_messages::*;
use omav_models::math::{arr3, quat_from_wxyz, quat_to_wxyz, v3, V3};
use omav_models::Wrench;

/// In an operated flight the vehicle is down on its legs while its estimated height is within
/// this of the height it stood at before the flight (the task's start, where the landing route
/// ends; m): the legs carry it, and as on the ground before arming its disturbance estimate
/// (the legs' reaction) is not rejected and its errors are not integrated. Fed back, the legs'
/// reaction wound the command up: on a stalled machine a landing's 0.8 s on the legs tipped
/// the vehicle over, and a flight aborted before lift-off (the operator lost) sat 10 s on its
/// legs and then flew off. (A scenario flown on its own, AUTO, stands 0.5 s on its legs and is
/// left as it was: its figures are the published ones.)
pub const LEGS_DOWN_M: f64 = 0.01;

/// What the controller's shell knows about its inputs this step, on its own clock.
/// `omav experiment` and lockstep runs pass [`Freshness::default`]: everything fresh.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Freshness {
    /// Monotonic time now (ns), for the hold's time bound.
    pub now_mono_ns: u64,
    /// No estimate within its timeout (after one was seen).
    pub estimate_stale: bool,
    /// No setpoint within its timeout (after one was seen).
    pub setpoint_stale: bool,
    /// What the supervisor says is lost (`system/mode.reason`, [`lost`] bits).
    pub supervisor_lost: u32,
    /// The operator's phase (`system/mode.operator`): ABORTED holds backed off.
    pub operator: u8,
}

/// A hold in progress: where, since when, and why.
#[derive(Debug, Clone, Copy)]
struct Hold {
    since_mono_ns: u64,
    position_w: [f64; 3],
    q_wb: [f64; 4],
    retreat_w: [f64; 3],
    /// The commands were not flown at some point (the flight controller held).
    not_flown: bool,
    /// The surface the tool was on when the hold began (in contact), for the way back.
    surface: Option<KnownSurface>,
}

/// The setpoint a fraction `x` (0..1) of the way from a hold back to `sp`, on a smooth
/// step: position and attitude interpolated, rates, acceleration and the push scaled.
fn blend(sp: &mut ReferenceSetpoint, h: &Hold, x: f64) {
    let s = x * x * (3.0 - 2.0 * x);
    let (p0, p1) = (v3(&h.position_w), v3(&sp.position_w_m));
    sp.position_w_m = arr3(&(p0 + (p1 - p0) * s));
    let q = quat_from_wxyz(&h.q_wb).slerp(&quat_from_wxyz(&sp.q_wb), s);
    sp.q_wb = quat_to_wxyz(&q);
    for v in [&mut sp.velocity_w_mps, &mut sp.accel_w_mps2, &mut sp.omega_r_radps, &mut sp.force_ref_p_n] {
        for c in v.iter_mut() {
            *c *= s;
        }
    }
}

/// The retreat for a setpoint: against the push, [`RETREAT_M`] long (zero without a push).
fn retreat_for(sp: &ReferenceSetpoint) -> [f64; 3] {
    let push_w = quat_from_wxyz(&sp.workpiece_q_wp) * v3(&sp.force_ref_p_n);
    if push_w.norm() < 0.1 {
        return [0.0; 3];
    }
    arr3(&(-push_w.normalize() * RETREAT_M))
}

/// `controller`: the hybrid force-motion controller on messages.
#[derive(Debug, Clone)]
pub struct ControllerCore {
    pub ctrl: HybridController,
    arm: ArmModel,
    model: NominalModel,
    state_source: StateSource,
    motion_integral: bool,
    dt_s: f64,
    seq: u64,
    hold: Option<Hold>,
    /// A blend back to the plan after a hold: since when, and from where.
    resume: Option<(u64, Hold)>,
    /// The last estimate origin passed on: a step on the same estimate again (holding on the
    /// last one, a setpoint or timer step) answers no new sample, and its wrench carries none.
    answered_origin_ns: u64,
    /// The operator has the vehicle on the ground (DISARMED, ARMED), or it is down on its legs
    /// in an operated flight ([`LEGS_DOWN_M`]): no integration, no disturbance rejection.
    on_ground: bool,
    /// The height the vehicle stands at on its legs (the task's start; m).
    standing_z_m: f64,
}

impl ControllerCore {
    pub fn new(res: &Resolved) -> Self {
        let arm = ArmModel::new(res, &start_joints(res));
        let mp = arm.mass();
        let mut force_gains = res.controller.force.clone();
        force_gains.reject_disturbance &= res.scenario.disturbance_rejection;
        Self {
            ctrl: HybridController::new(MotionController::new(res.controller.motion.clone()), force_gains),
            model: NominalModel { mass_kg: mp.mass_kg, inertia: mp.inertia_cog, cog_b: mp.cog_b },
            arm,
            state_source: res.scenario.state_source,
            motion_integral: res.scenario.motion_integral,
            dt_s: 1.0 / res.scenario.control_rate_hz,
            seq: 0,
            hold: None,
            resume: None,
            answered_origin_ns: 0,
            on_ground: false,
            standing_z_m: res.scenario.initial.position_w_m[2],
        }
    }

    pub fn on_joint_state(&mut self, js: &ArmJointState) {
        if self.arm.update(js) {
            let mp = self.arm.mass();
            self.model = NominalModel { mass_kg: mp.mass_kg, inertia: mp.inertia_cog, cog_b: mp.cog_b };
        }
    }

    /// One control step at `now_ns`. `estimate` is the EKF's latest (None before it starts);
    /// `truth` is read only when the scenario flies on the true state (comparison runs).
    pub fn step(&mut self, now_ns: u64, estimate: Option<&EstimateState>, truth: Option<&SimTruth>, sp: &ReferenceSetpoint) -> (ControlWrench, Option<HybridOutput>) {
        self.step_guarded(now_ns, estimate, truth, sp, &Freshness::default())
    }

    /// [`step`](Self::step) with the failsafe of docs/safety.md: with the estimate, the
    /// setpoint, the FT or the mocap lost, hold pose (backed off from the surface by
    /// [`RETREAT_M`], the force reference released); with the estimate lost, on the last one
    /// for at most [`HOLD_ON_LAST_ESTIMATE_NS`], then ask the flight controller to hold. Any
    /// other loss flies on as DEGRADED.
    pub fn step_guarded(&mut self, now_ns: u64, estimate: Option<&EstimateState>, truth: Option<&SimTruth>, sp_in: &ReferenceSetpoint, f: &Freshness) -> (ControlWrench, Option<HybridOutput>) {
        let est_lost = f.estimate_stale || f.supervisor_lost & lost::ESTIMATE != 0;
        let sp_lost = f.setpoint_stale || f.supervisor_lost & lost::SETPOINT != 0;
        let sensors = estimate.map(|e| e.sensors_lost).unwrap_or(0) | (f.supervisor_lost & (lost::FT | lost::IMU | lost::MOCAP));
        let lost_now = sensors | f.supervisor_lost | if est_lost { lost::ESTIMATE } else { 0 } | if sp_lost { lost::SETPOINT } else { 0 };
        // Commands not flown: the flight controller holds, or the bridge is gone.
        let not_flown = estimate.is_some_and(|e| e.fc_mode != fc::OFFBOARD) || f.supervisor_lost & lost::ACTUATORS != 0;
        let aborted = f.operator == operator::ABORTED;
        let legs_down = f.operator != operator::AUTO && estimate.is_some_and(|e| e.position_w_m[2] <= self.standing_z_m + LEGS_DOWN_M);
        self.on_ground = matches!(f.operator, operator::DISARMED | operator::ARMED) || legs_down;
        if self.on_ground {
            // On the ground before takeoff or down from a landing (the legs hold the vehicle
            // where the errors cannot close): integrating them would wind up a wrench that the
            // takeoff releases at once, as a flight controller resets its integrators while
            // landed.
            self.ctrl.reset_integrators();
        }
        let needs_hold = est_lost || sp_lost || not_flown || aborted || sensors & (lost::FT | lost::MOCAP) != 0;
        let mut safety = if needs_hold {
            safety::HOLD
        } else if lost_now != 0 {
            safety::DEGRADED
        } else {
            safety::NOMINAL
        };
        // A task the failsafe held stays backed off until the operator resumes it, after the
        // loss is over too (its safety state then NOMINAL, so that `resume` is taken): going
        // back to the surface is the task's, not the recovery's.
        let backed_off = needs_hold || f.operator == operator::HELD;
        let mut sp = *sp_in;
        let retreat;
        if let (true, Some(e)) = (backed_off, estimate) {
            let (ctrl, tip_b) = (&self.ctrl, self.arm.cfg.tip_b);
            let h = self.hold.get_or_insert_with(|| {
                let r = retreat_for(sp_in);
                let tip_w = v3(&e.position_w_m) + quat_from_wxyz(&e.q_wb) * tip_b;
                let surface = (ctrl.in_contact() && v3(&r).norm() > 0.0).then(|| KnownSurface { tip_w, push_w: -v3(&r).normalize() });
                Hold { since_mono_ns: f.now_mono_ns, position_w: arr3(&(v3(&e.position_w_m) + v3(&r))), q_wb: e.q_wb, retreat_w: r, not_flown: false, surface }
            });
            h.not_flown |= not_flown;
            let h = *h;
            self.resume = None;
            if est_lost && f.now_mono_ns.saturating_sub(h.since_mono_ns) > HOLD_ON_LAST_ESTIMATE_NS {
                safety = safety::FC_HOLD;
            }
            sp.position_w_m = h.position_w;
            sp.q_wb = h.q_wb;
            sp.velocity_w_mps = [0.0; 3];
            sp.accel_w_mps2 = [0.0; 3];
            sp.omega_r_radps = [0.0; 3];
            sp.force_ref_p_n = [0.0; 3];
            // The hold's pose is not the task's way to a push.
            sp.phase = Phase::Free as u8;
            retreat = h.retreat_w;
        } else {
            if let Some(h) = self.hold.take() {
                if h.not_flown {
                    self.ctrl.reset_integrators();
                }
                // Back to the task (not to a landing or the ground): the way back to the
                // surface it was on may be quicker.
                match (h.surface, f.operator) {
                    (Some(s), operator::AUTO | operator::RUNNING) => self.ctrl.remember_surface(s),
                    _ => self.ctrl.forget_surface(),
                }
                self.resume = Some((f.now_mono_ns, h));
            }
            if let Some((since, h)) = self.resume {
                let t = f.now_mono_ns.saturating_sub(since);
                if t >= RESUME_NS {
                    self.resume = None;
                } else {
                    blend(&mut sp, &h, t as f64 / RESUME_NS as f64);
                }
            }
            retreat = retreat_for(sp_in);
        }
        let (mut msg, out) = self.step_inner(now_ns, estimate, truth, &sp);
        msg.safety = safety;
        msg.lost = lost_now;
        msg.retreat_w_m = retreat;
        (msg, out)
    }

    fn step_inner(&mut self, now_ns: u64, estimate: Option<&EstimateState>, truth: Option<&SimTruth>, sp: &ReferenceSetpoint) -> (ControlWrench, Option<HybridOutput>) {
        self.seq += 1;
        let x = match (self.state_source, estimate, truth) {
            (StateSource::Ekf, Some(e), _) => Some(RigidState { position_w: v3(&e.position_w_m), q_wb: quat_from_wxyz(&e.q_wb), velocity_w: v3(&e.velocity_w_mps), omega_b: v3(&e.omega_b_radps) }),
            (StateSource::Truth, _, Some(t)) => Some(RigidState { position_w: v3(&t.position_w_m), q_wb: quat_from_wxyz(&t.q_wb), velocity_w: v3(&t.velocity_w_mps), omega_b: v3(&t.omega_b_radps) }),
            _ => None,
        };
        let r = MotionReference { position_w: v3(&sp.position_w_m), q_wr: quat_from_wxyz(&sp.q_wb), velocity_w: v3(&sp.velocity_w_mps), omega_r: v3(&sp.omega_r_radps), accel_w: v3(&sp.accel_w_mps2) };
        let fr = ForceReference { q_wp: quat_from_wxyz(&sp.workpiece_q_wp), force_p: v3(&sp.force_ref_p_n), approach: sp.phase == Phase::Approach as u8 };
        // On the ground the estimated disturbance is the legs' reaction to a command the
        // vehicle cannot follow (and, disarmed, one the rotors do not produce): rejecting it
        // would feed the estimate back into the command, an integrator without bound.
        let west = estimate.filter(|_| !self.on_ground).map(|e| WrenchEstimate { f_i_b: v3(&e.force_i_b_n), f_d_w: v3(&e.force_d_w_n), tau_d_b: v3(&e.torque_d_b_nm) }).unwrap_or(WrenchEstimate {
            f_i_b: V3::zeros(),
            f_d_w: V3::zeros(),
            tau_d_b: V3::zeros(),
        });
        let out = x.as_ref().map(|x| self.ctrl.step(self.dt_s, x, &r, &fr, &west, &self.model, &self.arm.cfg.tip_b, self.motion_integral));
        let w = out.map(|o| o.w_act).unwrap_or_else(Wrench::zeros);
        let thrust_scale = estimate.map(|e| e.thrust_scale).unwrap_or(1.0);
        // The origin of a new sample behind this step, else 0 (see `Header::origin_ns`).
        let origin = estimate.map_or(0, |e| e.header.origin_ns);
        let origin = if origin == self.answered_origin_ns { 0 } else { origin };
        if origin != 0 {
            self.answered_origin_ns = origin;
        }
        let msg = ControlWrench {
            header: hdr(self.seq, now_ns, origin),
            force_b_n: [w[0], w[1], w[2]],
            torque_b_nm: [w[3], w[4], w[5]],
            motion_force_b_n: out.map(|o| [o.w_m[0], o.w_m[1], o.w_m[2]]).unwrap_or_default(),
            motion_torque_b_nm: out.map(|o| [o.w_m[3], o.w_m[4], o.w_m[5]]).unwrap_or_default(),
            force_ctrl_force_b_n: out.map(|o| [o.w_f[0], o.w_f[1], o.w_f[2]]).unwrap_or_default(),
            force_ctrl_torque_b_nm: out.map(|o| [o.w_f[3], o.w_f[4], o.w_f[5]]).unwrap_or_default(),
            zeta_axis: out.and_then(|o| o.zeta).map(|z| z as u8).unwrap_or(255),
            sigma_p: out.is_some_and(|o| o.sigma_p) as u8,
            sigma_r: out.is_some_and(|o| o.sigma_r) as u8,
            force_ref_b_n: out.map(|o| arr3(&o.push_ref_b)).unwrap_or_default(),
            phase: out.map(|o| o.phase).unwrap_or_default() as u8,
            armed: x.is_some() as u8,
            q_wb_state: x.map(|x| quat_to_wxyz(&x.q_wb)).unwrap_or(Q_IDENTITY),
            thrust_scale,
            safety: safety::NOMINAL,
            lost: 0,
            retreat_w_m: [0.0; 3],
        };
        (msg, out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::resolve;
    use crate::trajectory::TrajectoryCore;
    use omav_models::math::Quat;
    use std::path::Path;

    /// Control period (ns) at l_slide's 200 Hz.
    const DT_NS: u64 = 5_000_000;

    fn l_slide() -> Resolved {
        resolve(Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../deploy/scenarios/l_slide.toml"))).unwrap_or_else(|e| panic!("{e}"))
    }

    /// The planned setpoint at 14 s (pressing 5 N down on the table), the planned push (world),
    /// and an estimate a little off the plan (position and yaw) that feels the push.
    fn pressing(res: &Resolved) -> (ReferenceSetpoint, V3, EstimateState) {
        let (sp, s) = TrajectoryCore::new(res).step(14.0, 14_000_000_000);
        assert!(s.push_w.norm() > 4.0, "l_slide presses at 14 s: {:?}", s.push_w);
        let q = quat_from_wxyz(&sp.q_wb) * Quat::from_euler_angles(0.0, 0.0, 0.02);
        let e = EstimateState {
            position_w_m: arr3(&(v3(&sp.position_w_m) + V3::new(0.01, -0.02, 0.005))),
            q_wb: quat_to_wxyz(&q),
            force_i_b_n: arr3(&-(q.inverse() * s.push_w)),
            thrust_scale: 1.0,
            fc_mode: fc::OFFBOARD,
            ..Default::default()
        };
        (sp, s.push_w, e)
    }

    fn at(now_mono_ns: u64) -> Freshness {
        Freshness { now_mono_ns, ..Default::default() }
    }

    /// The same controller without its failsafe state: steps the setpoint it is given as is.
    fn twin(c: &ControllerCore) -> ControllerCore {
        let mut t = c.clone();
        t.hold = None;
        t.resume = None;
        t
    }

    /// The wrench without the failsafe's fields, to compare with a twin's.
    fn bare(mut cw: ControlWrench) -> ControlWrench {
        cw.safety = 0;
        cw.lost = 0;
        cw.retreat_w_m = [0.0; 3];
        cw
    }

    /// `sp` with the pose replaced and every rate, the acceleration and the push zeroed.
    fn still_at(sp: &ReferenceSetpoint, position_w_m: [f64; 3], q_wb: [f64; 4]) -> ReferenceSetpoint {
        ReferenceSetpoint { position_w_m, q_wb, velocity_w_mps: [0.0; 3], omega_r_radps: [0.0; 3], accel_w_mps2: [0.0; 3], force_ref_p_n: [0.0; 3], ..*sp }
    }

    /// Flies `n` nominal steps from `t0` (the force reference ramps up, the integrators wind);
    /// returns the monotonic time after them.
    fn fly(c: &mut ControllerCore, e: &EstimateState, sp: &ReferenceSetpoint, t0: u64, n: u64) -> u64 {
        for k in 0..n {
            let (cw, _) = c.step_guarded(t0 + k * DT_NS, Some(e), None, sp, &at(t0 + k * DT_NS));
            assert_eq!((cw.safety, cw.lost), (safety::NOMINAL, 0));
        }
        t0 + n * DT_NS
    }

    /// End-to-end latency is timed only from a new sample: a wrench stepped on an estimate
    /// already answered (held on while it is lost, a timer step), or on none, carries no origin.
    #[test]
    fn only_a_new_estimate_passes_its_origin_on() {
        let res = l_slide();
        let (sp, _, mut e) = pressing(&res);
        let mut c = ControllerCore::new(&res);
        let (cw, _) = c.step_guarded(0, None, None, &sp, &at(0));
        assert_eq!(cw.header.origin_ns, 0, "no estimate, no sample behind the wrench");
        e.header.origin_ns = 7_000;
        let (cw, _) = c.step_guarded(DT_NS, Some(&e), None, &sp, &at(DT_NS));
        assert_eq!(cw.header.origin_ns, 7_000);
        let stale = Freshness { estimate_stale: true, ..at(2 * DT_NS) };
        let (cw, _) = c.step_guarded(2 * DT_NS, Some(&e), None, &sp, &stale);
        assert_eq!(cw.header.origin_ns, 0, "the same estimate again: already answered");
        e.header.origin_ns = 0;
        let (cw, _) = c.step_guarded(3 * DT_NS, Some(&e), None, &sp, &at(3 * DT_NS));
        assert_eq!(cw.header.origin_ns, 0, "an estimate with no new sample behind it");
        e.header.origin_ns = 12_000;
        let (cw, _) = c.step_guarded(4 * DT_NS, Some(&e), None, &sp, &at(4 * DT_NS));
        assert_eq!(cw.header.origin_ns, 12_000);
    }

    #[test]
    fn stale_estimate_holds_on_it_backed_off_along_the_push_with_the_force_released() {
        let res = l_slide();
        let (sp, push_w, e) = pressing(&res);
        let mut c = ControllerCore::new(&res);
        let t = fly(&mut c, &e, &sp, 0, 200);
        let (cw, _) = c.step_guarded(t, Some(&e), None, &sp, &at(t));
        let pushing = v3(&cw.force_ref_b_n).norm();
        assert!(pushing > 1.0, "the force reference ramped up: {pushing}");
        let retreat = -push_w.normalize() * RETREAT_M;
        assert!((retreat - V3::new(0.0, 0.0, RETREAT_M)).norm() < 1e-9, "off the table top is up: {retreat:?}");
        // Nominal: the retreat a hold would take is announced already.
        assert_eq!(cw.retreat_w_m, arr3(&retreat));

        let stale = Freshness { estimate_stale: true, ..at(t + DT_NS) };
        let mut tw = twin(&c);
        let (cw, out) = c.step_guarded(t + DT_NS, Some(&e), None, &sp, &stale);
        assert_eq!((cw.safety, cw.lost), (safety::HOLD, lost::ESTIMATE));
        assert_eq!(cw.retreat_w_m, arr3(&retreat));
        let h = c.hold.expect("holding");
        let hold_p = arr3(&(v3(&e.position_w_m) + retreat));
        assert_eq!((h.position_w, h.q_wb, h.since_mono_ns, h.not_flown), (hold_p, e.q_wb, t + DT_NS, false));
        // It flies exactly the hold setpoint: the estimate's pose backed off, still, no push.
        let (want, want_out) = tw.step(t + DT_NS, Some(&e), None, &still_at(&sp, hold_p, e.q_wb));
        assert_eq!(bare(cw), bare(want));
        assert_eq!(out.map(|o| o.w_act), want_out.map(|o| o.w_act));
        assert!(v3(&cw.force_ref_b_n).norm() < pushing, "the force reference ramps down");

        // The hold pose is latched: a later (stale) estimate elsewhere does not move it.
        let mut e2 = e;
        e2.position_w_m[0] += 0.3;
        let mut prev = v3(&cw.force_ref_b_n).norm();
        for k in 2..400 {
            let now = t + k * DT_NS;
            let mut tw = twin(&c);
            let (cw, _) = c.step_guarded(now, Some(&e2), None, &sp, &Freshness { supervisor_lost: lost::SETPOINT, ..at(now) });
            assert_eq!(cw.safety, safety::HOLD);
            assert_eq!(cw.lost, lost::SETPOINT, "the supervisor's loss alone, the estimate fresh again");
            let (want, _) = tw.step(now, Some(&e2), None, &still_at(&sp, hold_p, e.q_wb));
            assert_eq!(bare(cw), bare(want));
            let f = v3(&cw.force_ref_b_n).norm();
            assert!(f <= prev);
            prev = f;
        }
        assert_eq!(prev, 0.0, "the force reference released");
    }

    #[test]
    fn estimate_lost_past_the_bound_asks_the_flight_controller_to_hold() {
        let res = l_slide();
        let (sp, _, e) = pressing(&res);
        for supervisor in [false, true] {
            let mut c = ControllerCore::new(&res);
            let t0 = fly(&mut c, &e, &sp, 1_000_000_000, 10);
            let lost_at = |now| if supervisor { Freshness { supervisor_lost: lost::ESTIMATE, ..at(now) } } else { Freshness { estimate_stale: true, ..at(now) } };
            for (dt, want) in [
                (0, safety::HOLD),
                (HOLD_ON_LAST_ESTIMATE_NS / 2, safety::HOLD),
                (HOLD_ON_LAST_ESTIMATE_NS, safety::HOLD),
                (HOLD_ON_LAST_ESTIMATE_NS + 1, safety::FC_HOLD),
                (10 * HOLD_ON_LAST_ESTIMATE_NS, safety::FC_HOLD),
            ] {
                let (cw, _) = c.step_guarded(t0 + dt, Some(&e), None, &sp, &lost_at(t0 + dt));
                assert_eq!(cw.safety, want, "supervisor {supervisor}, {dt} ns into the hold");
                assert_eq!(cw.lost, lost::ESTIMATE);
                assert_eq!(c.hold.map(|h| h.since_mono_ns), Some(t0));
            }
        }
        // Any other hold stays the controller's own, however long.
        let mut c = ControllerCore::new(&res);
        let t0 = fly(&mut c, &e, &sp, 0, 10);
        for dt in [0, HOLD_ON_LAST_ESTIMATE_NS + 1, 100 * HOLD_ON_LAST_ESTIMATE_NS] {
            let (cw, _) = c.step_guarded(t0 + dt, Some(&e), None, &sp, &Freshness { setpoint_stale: true, ..at(t0 + dt) });
            assert_eq!((cw.safety, cw.lost), (safety::HOLD, lost::SETPOINT));
        }
    }

    /// Holds from `t0` for `n` steps with the estimate `e` and the freshness `f`, then resumes
    /// (everything fresh) and checks the blend back to the plan against twins: returns whether
    /// the first resumed step matched a twin with its integrators reset (else: one without).
    fn hold_then_resume(res: &Resolved, held: impl Fn(u64) -> (EstimateState, Freshness)) -> bool {
        let (sp, _, e) = pressing(res);
        let mut c = ControllerCore::new(res);
        let t = fly(&mut c, &e, &sp, 0, 200);
        for k in 0..40 {
            let (eh, f) = held(t + k * DT_NS);
            let (cw, _) = c.step_guarded(t + k * DT_NS, Some(&eh), None, &sp, &f);
            assert!(cw.safety >= safety::HOLD);
        }
        let h = c.hold.expect("holding");
        let t1 = t + 40 * DT_NS;
        // The first step back flies the hold pose (the blend at 0), then halfway, then the plan.
        let hold_sp = still_at(&sp, h.position_w, h.q_wb);
        let (mut reset, mut kept) = (twin(&c), twin(&c));
        reset.ctrl.reset_integrators();
        let (cw, _) = c.step_guarded(t1, Some(&e), None, &sp, &at(t1));
        assert_eq!((cw.safety, cw.lost), (safety::NOMINAL, 0));
        assert!(c.hold.is_none());
        assert_eq!(c.resume.map(|(since, _)| since), Some(t1));
        let (want_reset, _) = reset.step(t1, Some(&e), None, &hold_sp);
        let (want_kept, _) = kept.step(t1, Some(&e), None, &hold_sp);
        assert_ne!(bare(want_reset), bare(want_kept), "the integrators had something to forget");
        let was_reset = bare(cw) == bare(want_reset);
        assert!(was_reset || bare(cw) == bare(want_kept));

        let mid = t1 + RESUME_NS / 2;
        let mut tw = twin(&c);
        let (cw, _) = c.step_guarded(mid, Some(&e), None, &sp, &at(mid));
        // At half time the smooth step is at half: pose halfway, rates and push halved.
        let half = |a: [f64; 3]| a.map(|x| x * 0.5);
        let q = quat_from_wxyz(&h.q_wb).slerp(&quat_from_wxyz(&sp.q_wb), 0.5);
        let want_sp = ReferenceSetpoint {
            position_w_m: arr3(&((v3(&h.position_w) + v3(&sp.position_w_m)) * 0.5)),
            q_wb: quat_to_wxyz(&q),
            velocity_w_mps: half(sp.velocity_w_mps),
            omega_r_radps: half(sp.omega_r_radps),
            accel_w_mps2: half(sp.accel_w_mps2),
            force_ref_p_n: half(sp.force_ref_p_n),
            ..sp
        };
        let (want, _) = tw.step(mid, Some(&e), None, &want_sp);
        let (a, b) = (bare(cw), bare(want));
        for (x, y) in a.force_b_n.iter().chain(&a.torque_b_nm).zip(b.force_b_n.iter().chain(&b.torque_b_nm)) {
            assert!((x - y).abs() < 1e-9, "halfway: {a:?} vs {b:?}");
        }
        assert!(c.resume.is_some());

        let end = t1 + RESUME_NS;
        let mut tw = twin(&c);
        let (cw, _) = c.step_guarded(end, Some(&e), None, &sp, &at(end));
        assert!(c.resume.is_none(), "the blend is over");
        assert_eq!(bare(cw), bare(tw.step(end, Some(&e), None, &sp).0), "back on the plan");
        was_reset
    }

    /// A task the failsafe held stays backed off after the loss is over, with nothing lost
    /// (so that the operator's `resume` is taken); resumed, it blends back to the plan and
    /// the way back to the surface it was on is the re-approach's. Aborted instead, the
    /// surface is forgotten.
    #[test]
    fn a_held_task_stays_backed_off_until_resumed_and_then_knows_its_surface() {
        let res = l_slide();
        let (sp, _, e) = pressing(&res);
        for (back_to, knows) in [(operator::RUNNING, true), (operator::LANDING, false)] {
            let mut c = ControllerCore::new(&res);
            let t = fly(&mut c, &e, &sp, 0, 200);
            assert!(c.ctrl.in_contact(), "pressing");
            let op = |operator, now| Freshness { operator, ..at(now) };
            let ft_lost = EstimateState { sensors_lost: lost::FT, ..e };
            let (cw, _) = c.step_guarded(t, Some(&ft_lost), None, &sp, &op(operator::RUNNING, t));
            assert_eq!(cw.safety, safety::HOLD);
            let h = c.hold.expect("holding");
            assert!(h.surface.is_some(), "it was on the surface");
            // Backed off: nothing touches the tool any more.
            let off = EstimateState { force_i_b_n: [0.0; 3], ..e };
            for k in 1..20 {
                let (cw, _) = c.step_guarded(t + k * DT_NS, Some(&off), None, &sp, &op(operator::HELD, t + k * DT_NS));
                assert_eq!((cw.safety, cw.lost), (safety::NOMINAL, 0), "the loss is over");
                assert_eq!(c.hold.map(|h| h.position_w), Some(h.position_w), "still backed off");
            }
            let t2 = t + 20 * DT_NS;
            c.step_guarded(t2, Some(&off), None, &sp, &op(back_to, t2));
            assert!(c.hold.is_none() && c.resume.is_some());
            assert_eq!(c.ctrl.knows_surface(), knows, "back to {back_to}");
        }
    }

    #[test]
    fn after_a_hold_not_flown_the_integrators_reset_and_the_plan_blends_back() {
        let res = l_slide();
        let (_, _, e) = pressing(&res);
        // The flight controller held: the estimate says so.
        let fc_held = EstimateState { fc_mode: fc::HOLD, ..e };
        assert!(hold_then_resume(&res, |now| (fc_held, at(now))));
        // The bridge is gone (the supervisor says so).
        assert!(hold_then_resume(&res, |now| (e, Freshness { supervisor_lost: lost::ACTUATORS, ..at(now) })));
        // Not flown for one step of the hold is enough.
        assert!(hold_then_resume(&res, |now| if now % (10 * DT_NS) == 0 { (fc_held, Freshness { setpoint_stale: true, ..at(now) }) } else { (e, Freshness { setpoint_stale: true, ..at(now) }) }));
    }

    #[test]
    fn after_a_hold_that_was_flown_the_integrators_are_kept() {
        let res = l_slide();
        let (_, _, e) = pressing(&res);
        assert!(!hold_then_resume(&res, |now| (e, Freshness { setpoint_stale: true, ..at(now) })));
        let ft_lost = EstimateState { sensors_lost: lost::FT, ..e };
        assert!(!hold_then_resume(&res, |now| (ft_lost, at(now))));
    }

    /// Down on the legs in an operated flight (landing, aborted or taking off): the legs'
    /// reaction that the EKF books as a disturbance is not fed back (the command is the one
    /// without it) and nothing is integrated; a centimetre and more above, in the air, the
    /// disturbance is rejected as in flight; a scenario flown on its own (AUTO) as before.
    #[test]
    fn on_its_legs_in_an_operated_flight_the_legs_reaction_is_not_rejected() {
        let res = l_slide();
        let (sp, _, e) = pressing(&res);
        let start = res.scenario.initial.position_w_m;
        let sp = still_at(&sp, start, [1.0, 0.0, 0.0, 0.0]);
        let cases = [
            (operator::LANDING, 0.0, false),
            (operator::LANDING, LEGS_DOWN_M * 0.9, false),
            (operator::LANDING, 0.05, true),
            (operator::ABORTED, 0.0, false),
            (operator::TAKEOFF, 0.0, false),
            (operator::TAKEOFF, 0.05, true),
            (operator::AUTO, 0.0, true),
        ];
        for (phase, above_m, rejected) in cases {
            let landing = |now| Freshness { operator: phase, ..at(now) };
            let at_z = EstimateState { position_w_m: [start[0], start[1], start[2] + above_m], q_wb: [1.0, 0.0, 0.0, 0.0], force_i_b_n: [0.0; 3], ..e };
            // The legs carry 30 N of the weight: booked as an upward disturbance.
            let legs = EstimateState { force_d_w_n: [0.0, 0.0, 30.0], ..at_z };
            let (mut a, mut b) = (ControllerCore::new(&res), ControllerCore::new(&res));
            let (mut cw_legs, mut cw_none) = (None, None);
            for k in 0..100 {
                let t = k * DT_NS;
                cw_legs = Some(a.step_guarded(t, Some(&legs), None, &sp, &landing(t)).0);
                cw_none = Some(b.step_guarded(t, Some(&at_z), None, &sp, &landing(t)).0);
            }
            let dz = (cw_legs.unwrap().force_b_n[2] - cw_none.unwrap().force_b_n[2]).abs();
            assert_eq!(dz > 10.0, rejected, "phase {phase}, {above_m} m above the standing height: the commands differ by {dz} N");
        }
    }

    #[test]
    fn safety_and_lost_bits() {
        let res = l_slide();
        let (sp, _, e) = pressing(&res);
        let f = at(0);
        let sup = |bits| Freshness { supervisor_lost: bits, ..f };
        let with = |m: fn(&mut EstimateState)| {
            let mut x = e;
            m(&mut x);
            x
        };
        let cases: [(&str, EstimateState, Freshness, u8, u32); 14] = [
            ("nominal", e, f, safety::NOMINAL, 0),
            ("imu (estimator)", with(|x| x.sensors_lost = lost::IMU), f, safety::DEGRADED, lost::IMU),
            ("imu (supervisor)", e, sup(lost::IMU), safety::DEGRADED, lost::IMU),
            ("recorder", e, sup(lost::RECORDER), safety::DEGRADED, lost::RECORDER),
            ("control", e, sup(lost::CONTROL), safety::DEGRADED, lost::CONTROL),
            ("ft (estimator)", with(|x| x.sensors_lost = lost::FT), f, safety::HOLD, lost::FT),
            ("ft (supervisor)", e, sup(lost::FT), safety::HOLD, lost::FT),
            ("mocap (estimator)", with(|x| x.sensors_lost = lost::MOCAP), f, safety::HOLD, lost::MOCAP),
            ("estimate (stale)", e, Freshness { estimate_stale: true, ..f }, safety::HOLD, lost::ESTIMATE),
            ("estimate (supervisor)", e, sup(lost::ESTIMATE), safety::HOLD, lost::ESTIMATE),
            ("setpoint (stale)", e, Freshness { setpoint_stale: true, ..f }, safety::HOLD, lost::SETPOINT),
            ("actuators", e, sup(lost::ACTUATORS), safety::HOLD, lost::ACTUATORS),
            ("flight controller holds", with(|x| x.fc_mode = fc::HOLD), f, safety::HOLD, 0),
            ("imu and recorder", with(|x| x.sensors_lost = lost::IMU), sup(lost::RECORDER), safety::DEGRADED, lost::IMU | lost::RECORDER),
        ];
        for (name, est, fr, want_safety, want_lost) in cases {
            let mut c = ControllerCore::new(&res);
            let (cw, _) = c.step_guarded(0, Some(&est), None, &sp, &fr);
            assert_eq!((cw.safety, cw.lost), (want_safety, want_lost), "{name}");
            assert_eq!(c.hold.is_some(), want_safety >= safety::HOLD, "{name}");
            assert_eq!(cw.armed, 1, "{name}");
        }
    }
}
