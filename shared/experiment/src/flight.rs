//! The flight services' step functions: messages in, messages out, no IO and no clock. The
//! process set (`services/`, one process per service over iceoryx2) and `omav experiment`
//! (all of them in one loop) call exactly these, in the same order for each plant tick, so
//! a lockstep run of the process set reproduces an experiment bit for bit.
//!
//! - [`TrajectoryCore`]: the task reference at a time → `reference/setpoint` (and the arm's
//!   tool target, `arm/command`).
//! - [`EkfCore`]: `sensors/*`, `arm/joint_state` and `control/wrench` in → `estimate/state`.
//! - [`ControllerCore`]: `estimate/state` (or `sim/truth`), `reference/setpoint` and
//!   `arm/joint_state` → `control/wrench`.
//! - [`BridgeCore`]: `control/wrench` → allocation → `actuators/command` and `hw/actuators`,
//!   with the virtual disturbance of eq. 75–76 added at the actuators.
//!
//! Allocation happens once, in `new`; the steps allocate nothing.

use crate::scenario::{Resolved, StateSource, VirtualDisturbance, MAX_VIRTUAL};
use omav_control::hybrid::SLIDE_SPEED_MPS;
use omav_control::motion::NominalModel;
use omav_control::{ForceReference, HybridController, HybridOutput, MotionController, MotionReference, Phase, RigidState, WrenchEstimate};
use omav_estimation::{EkfModel, Estimator, Meas};
use omav_messages::*;
use omav_models::math::{arr3, quat_from_wxyz, quat_to_wxyz, v3, Quat, M3, V3};
use omav_models::vehicle::airframe_inertia;
use omav_models::{mass_properties, Airframe, Arm, ArmConfig, ArmKind, VehicleParams, Wrench};
use omav_trajectory::task::{Setpoint, TaskReference, Waypoint};

fn hdr(seq: u64, stamp_ns: u64, origin_ns: u64) -> Header {
    Header { seq, stamp_ns, origin_ns, publish_ns: stamp_ns }
}

/// The arm's configuration from its joint encoders, and what follows from it for the models.
#[derive(Debug, Clone)]
struct ArmModel {
    arm: Arm,
    cfg: ArmConfig,
    vehicle: VehicleParams,
    af_inertia: M3,
}

impl ArmModel {
    fn new(res: &Resolved, joints: &[f64; 3]) -> Self {
        let arm = Arm::new(&res.arm);
        let cfg = arm.config(joints).unwrap_or_else(|_| arm.home());
        Self { arm, cfg, vehicle: res.vehicle.clone(), af_inertia: airframe_inertia(&res.vehicle) }
    }

    /// Takes the encoders' reading; true when the configuration changed (the stick never does).
    fn update(&mut self, js: &ArmJointState) -> bool {
        if matches!(self.arm.kind, ArmKind::Stick(_)) || js.joint_rad == self.cfg.joints_rad {
            return false;
        }
        match self.arm.config(&js.joint_rad) {
            Ok(c) => {
                self.cfg = c;
                true
            }
            Err(_) => false,
        }
    }

    fn mass(&self) -> omav_models::MassProperties {
        mass_properties(&self.vehicle, &self.af_inertia, &self.arm, &self.cfg)
    }
}

/// The delta arm's joints for the task's first tool target (the stick: none).
pub fn initial_joints(res: &Resolved) -> Option<[f64; 3]> {
    Arm::new(&res.arm).joints_for_tip(&res.reference.sample(0.0).tool_b).ok()
}

/// The joints the plant starts with: [`initial_joints`], or the arm's home.
fn start_joints(res: &Resolved) -> [f64; 3] {
    initial_joints(res).unwrap_or_else(|| Arm::new(&res.arm).home().joints_rad)
}

/// `trajectory`: samples the task at the control rate.
#[derive(Debug, Clone)]
pub struct TrajectoryCore {
    reference: TaskReference,
    waypoints: Vec<Waypoint>,
    workpiece_pose: Vec<([f64; 3], [f64; 4], Quat)>,
    seq: u64,
}

impl TrajectoryCore {
    pub fn new(res: &Resolved) -> Self {
        let workpiece_pose = res.scenario.workpiece.iter().map(|w| (w.position_w_m, w.q_wp, quat_from_wxyz(&w.q_wp))).collect();
        Self { reference: res.reference.clone(), waypoints: res.scenario.waypoint.clone(), workpiece_pose, seq: 0 }
    }

    /// The setpoint message for time `time_s` (stamped `now_ns`) and the sample behind it.
    pub fn step(&mut self, time_s: f64, now_ns: u64) -> (ReferenceSetpoint, Setpoint) {
        self.seq += 1;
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
        } else {
            Phase::Free
        };
        let (wp_pos, wp_q, q_wp) = sp.workpiece.map(|i| self.workpiece_pose[i]).unwrap_or(([0.0; 3], Q_IDENTITY, Quat::identity()));
        let msg = ReferenceSetpoint {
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
        };
        (msg, sp)
    }
}

/// `ekf`: the estimator core with the arm's configuration and the command fed from messages.
pub struct EkfCore {
    pub est: Estimator,
    arm: ArmModel,
    /// The nominal model the filter uses now (it moves with the arm).
    pub model: EkfModel,
}

impl EkfCore {
    pub fn new(res: &Resolved) -> Self {
        let arm = ArmModel::new(res, &start_joints(res));
        let mp = arm.mass();
        let model = EkfModel { mass_kg: mp.mass_kg, inertia: mp.inertia_cog, cog_b: mp.cog_b, tip_b: arm.cfg.tip_b, ft_pos_b: arm.arm.ft_pos_b };
        let mut gains = vec![res.estimation.momentum.gain_per_s];
        gains.extend_from_slice(&res.scenario.estimator.momentum_sweep_per_s);
        let tare = (res.estimation.ft.tare_s * res.sensors.ft.rate_hz).round() as u32;
        let est = Estimator::new(model, res.estimation.ekf.clone(), res.estimation.input.lag_s, res.estimation.input.thrust_calibration_s, arm.arm.mass_kg(), arm.cfg.cog_b, tare, &gains);
        Self { est, arm, model }
    }

    pub fn push(&mut self, m: Meas) {
        self.est.push(m);
    }

    /// One control step: predict to `now_ns` and apply what was pushed.
    pub fn step(&mut self, now_ns: u64) -> Option<EstimateState> {
        self.est.step(now_ns)
    }

    /// The arm moved: tool lever, arm COG and the whole vehicle's mass properties follow.
    pub fn on_joint_state(&mut self, js: &ArmJointState) {
        if self.arm.update(js) {
            let mp = self.arm.mass();
            let c = &self.arm.cfg;
            self.model = EkfModel { mass_kg: mp.mass_kg, inertia: mp.inertia_cog, cog_b: mp.cog_b, tip_b: c.tip_b, ft_pos_b: self.arm.arm.ft_pos_b };
            self.est.set_arm(c.tip_b, c.cog_b, mp.mass_kg, mp.inertia_cog, mp.cog_b);
        }
    }

    /// The command the controller sent: the models' input. The calibration's thrust scale
    /// acts on the command (the allocation is asked for w / scale), so the estimator's input
    /// is that command, which its model scales back to w.
    pub fn on_wrench(&mut self, cw: &ControlWrench) {
        let w = Wrench::new(cw.force_b_n[0], cw.force_b_n[1], cw.force_b_n[2], cw.torque_b_nm[0], cw.torque_b_nm[1], cw.torque_b_nm[2]);
        let s = self.est.thrust_scale();
        self.est.set_input(&(w / s));
    }
}

/// How far a hold backs off from the surface the tool pressed on (m): past the tool's
/// compliance and the surface's, so the contact force is released.
pub const RETREAT_M: f64 = 0.05;
/// The controller holds pose on its last estimate at most this long (ns) before it asks the
/// flight controller to hold: beyond it the stale state is no longer fit to fly on.
pub const HOLD_ON_LAST_ESTIMATE_NS: u64 = 100_000_000;

/// After a hold the reference blends from the hold pose back to the plan over this long (ns):
/// the plan moved on meanwhile, and a step back onto it would be a kick.
pub const RESUME_NS: u64 = 1_000_000_000;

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
        let needs_hold = est_lost || sp_lost || not_flown || sensors & (lost::FT | lost::MOCAP) != 0;
        let mut safety = if needs_hold {
            safety::HOLD
        } else if lost_now != 0 {
            safety::DEGRADED
        } else {
            safety::NOMINAL
        };
        let mut sp = *sp_in;
        let retreat;
        if let (true, Some(e)) = (needs_hold, estimate) {
            let h = self.hold.get_or_insert_with(|| {
                let r = retreat_for(sp_in);
                Hold { since_mono_ns: f.now_mono_ns, position_w: arr3(&(v3(&e.position_w_m) + v3(&r))), q_wb: e.q_wb, retreat_w: r, not_flown: false }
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
            retreat = h.retreat_w;
        } else {
            if let Some(h) = self.hold.take() {
                if h.not_flown {
                    self.ctrl.reset_integrators();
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
        let fr = ForceReference { q_wp: quat_from_wxyz(&sp.workpiece_q_wp), force_p: v3(&sp.force_ref_p_n) };
        let west = estimate
            .map(|e| WrenchEstimate { f_i_b: v3(&e.force_i_b_n), f_d_w: v3(&e.force_d_w_n), tau_d_b: v3(&e.torque_d_b_nm) })
            .unwrap_or(WrenchEstimate { f_i_b: V3::zeros(), f_d_w: V3::zeros(), tau_d_b: V3::zeros() });
        let out = x.as_ref().map(|x| self.ctrl.step(self.dt_s, x, &r, &fr, &west, &self.model, &self.arm.cfg.tip_b, self.motion_integral));
        let w = out.map(|o| o.w_act).unwrap_or_else(Wrench::zeros);
        let thrust_scale = estimate.map(|e| e.thrust_scale).unwrap_or(1.0);
        let msg = ControlWrench {
            header: hdr(self.seq, now_ns, estimate.map(|e| e.header.origin_ns).unwrap_or(now_ns)),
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

/// The virtual disturbance (d_v world, τ_v body) a schedule has in effect at time t.
pub fn virtual_at(schedule: &[VirtualDisturbance], t: f64) -> (V3, V3) {
    let mut f = V3::zeros();
    let mut tq = V3::zeros();
    for v in schedule.iter().take(MAX_VIRTUAL) {
        if t >= v.start_s && t < v.end_s {
            f += v3(&v.force_w_n);
            tq += v3(&v.torque_b_nm);
        }
    }
    (f, tq)
}

/// What the bridge made of one wrench.
#[derive(Debug, Clone, Copy)]
pub struct BridgeOutput {
    pub command: ActuatorsCommand,
    /// The frame for the flight controller; None when it failed validation (the previous
    /// frame stays in effect and the rejection is counted).
    pub hw: Option<HwActuators>,
    /// The virtual disturbance it added (for the plant's bookkeeping of the truth).
    pub virtual_force_w_n: V3,
    pub virtual_torque_b_nm: V3,
}

/// The flight controller holds at most this long (s) for the chain to come back; then it
/// lands.
pub const FC_HOLD_MAX_S: f64 = 10.0;

/// `actuator-bridge`: allocation and the last check before the hardware, and the last line of
/// the failsafe (docs/safety.md): it raises the controller's safety state with what the
/// supervisor says is lost, refuses a disarm in the air, and asks the flight controller to
/// hold (then land) when the chain cannot fly. With the controller silent past its timeout
/// the shell calls [`BridgeCore::timeout`], which needs no supervisor.
#[derive(Debug, Clone)]
pub struct BridgeCore {
    airframe: Airframe,
    prev_tilt: [f64; 6],
    schedule: Vec<VirtualDisturbance>,
    pub rejections: u64,
    /// Armed once: from then on a disarm is a fault, not a command.
    flying: bool,
    /// Since when (simulated s) the flight controller has been asked to hold.
    fc_hold_since_s: Option<f64>,
    last: Option<ControlWrench>,
}

impl BridgeCore {
    pub fn new(res: &Resolved) -> Self {
        Self { airframe: Airframe::new(&res.vehicle), prev_tilt: [0.0; 6], schedule: res.scenario.virtual_disturbance.clone(), rejections: 0, flying: false, fc_hold_since_s: None, last: None }
    }

    pub fn step(&mut self, time_s: f64, now_ns: u64, cw: &ControlWrench) -> BridgeOutput {
        self.step_guarded(time_s, now_ns, cw, 0)
    }

    /// One wrench from the controller, with `supervisor_lost` ([`lost`] bits) from
    /// `system/mode`.
    pub fn step_guarded(&mut self, time_s: f64, now_ns: u64, cw: &ControlWrench, supervisor_lost: u32) -> BridgeOutput {
        self.last = Some(*cw);
        let mut c = *cw;
        let mut s = c.safety;
        let mut lost_now = c.lost | supervisor_lost;
        if supervisor_lost & lost::CONTROL != 0 {
            s = s.max(safety::FC_HOLD);
        }
        if self.flying && c.armed == 0 {
            // A controller without a state (restarted, no estimate yet) in the air.
            s = s.max(safety::FC_HOLD);
            lost_now |= lost::ESTIMATE;
            c.armed = 1;
        }
        if lost_now != 0 && s == safety::NOMINAL {
            s = safety::DEGRADED;
        }
        self.flying |= c.armed == 1;
        self.emit(time_s, now_ns, &c, s, lost_now)
    }

    /// The controller has been silent past its timeout: the last wrench's frame, with the
    /// flight controller asked to hold. None on the ground (nothing to hold).
    pub fn timeout(&mut self, time_s: f64, now_ns: u64, supervisor_lost: u32) -> Option<BridgeOutput> {
        let c = self.last?;
        if !self.flying {
            return None;
        }
        let mut c = c;
        c.armed = 1;
        Some(self.emit(time_s, now_ns, &c, safety::FC_HOLD, c.lost | supervisor_lost | lost::CONTROL))
    }

    fn emit(&mut self, time_s: f64, now_ns: u64, cw: &ControlWrench, mut s: u8, lost_now: u32) -> BridgeOutput {
        let fc_mode = if s >= safety::FC_HOLD {
            let since = *self.fc_hold_since_s.get_or_insert(time_s);
            if s == safety::FC_LAND || time_s - since > FC_HOLD_MAX_S {
                s = safety::FC_LAND;
                fc::LAND
            } else {
                fc::HOLD
            }
        } else {
            self.fc_hold_since_s = None;
            fc::OFFBOARD
        };
        let w = Wrench::new(cw.force_b_n[0], cw.force_b_n[1], cw.force_b_n[2], cw.torque_b_nm[0], cw.torque_b_nm[1], cw.torque_b_nm[2]);
        // eq. 76: the virtual disturbance enters at the actuators, not at the EKF's input.
        let (d_v, tau_v) = virtual_at(&self.schedule, time_s);
        let dvb = quat_from_wxyz(&cw.q_wb_state).inverse() * d_v;
        let w_alloc = w - Wrench::new(dvb.x, dvb.y, dvb.z, tau_v.x, tau_v.y, tau_v.z);
        let al = if cw.armed == 0 {
            // Disarmed on the ground: nothing spins, nothing saturates.
            omav_models::Allocation { rotor_speed_radps: [0.0; 12], tilt_rad: self.prev_tilt, saturated_mask: 0, achieved: Wrench::zeros() }
        } else {
            self.airframe.allocate(&(w_alloc / cw.thrust_scale), &self.prev_tilt)
        };
        self.prev_tilt = al.tilt_rad;
        let a = al.achieved;
        let seq = cw.header.seq;
        let command = ActuatorsCommand {
            header: hdr(seq, now_ns, cw.header.origin_ns),
            rotor_speed_radps: al.rotor_speed_radps,
            tilt_rad: al.tilt_rad,
            achieved_force_b_n: [a[0], a[1], a[2]],
            achieved_torque_b_nm: [a[3], a[4], a[5]],
            saturated_mask: al.saturated_mask,
            safety: s,
            lost: lost_now,
        };
        let hw = HwActuators { header: hdr(seq, now_ns, cw.header.origin_ns), rotor_speed_radps: al.rotor_speed_radps, tilt_rad: al.tilt_rad, armed: cw.armed, fc_mode, hold_offset_w_m: cw.retreat_w_m };
        let hw = if hw.validate().is_ok() {
            Some(hw)
        } else {
            self.rejections += 1;
            None
        };
        BridgeOutput { command, hw, virtual_force_w_n: d_v, virtual_torque_b_nm: tau_v }
    }
}
