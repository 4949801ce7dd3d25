//! The message types, one per topic (see [`crate::topics`]), and their range checks.

use crate::{check_range, check_unit_quat, impl_message, ros_struct, Invalid, Message, RangeCheck};
// The ZeroCopySend derive names the trait unqualified: it must be in scope here.
use crate::ZeroCopySend;

/// Largest |position| component accepted anywhere (m): far beyond any flight arena, small
/// enough to catch a uninitialised or corrupted value.
pub const MAX_POSITION_M: f64 = 1.0e4;
/// Largest |velocity| component accepted (m/s).
pub const MAX_VELOCITY_MPS: f64 = 100.0;
/// Largest |body rate| component accepted (rad/s): beyond any gyro's range.
pub const MAX_RATE_RADPS: f64 = 50.0;
/// Largest |acceleration| component accepted (m/s²): beyond a ±16 g accelerometer.
pub const MAX_ACCEL_MPS2: f64 = 200.0;
/// Largest |force| component accepted on any force field (N).
pub const MAX_FORCE_N: f64 = 2000.0;
/// Largest |torque| component accepted on any torque field (N m).
pub const MAX_TORQUE_NM: f64 = 200.0;
/// Largest rotor speed a command may carry (rad/s); the vehicle's own limit is lower and lives
/// in its parameters.
pub const MAX_ROTOR_SPEED_RADPS: f64 = 3000.0;
/// Largest |tilt angle| a command may carry (rad).
pub const MAX_TILT_RAD: f64 = 2.0 * core::f64::consts::PI;
/// Number of rotors on the vehicle.
pub const N_ROTORS: usize = 12;
/// Number of tilt units on the vehicle.
pub const N_TILTS: usize = 6;
/// Size of the estimate's covariance diagonal (the EKF's error-state dimension).
pub const N_COV: usize = 21;
/// Services a `system/health` message can describe.
pub const MAX_SERVICES: usize = 16;
/// Wire links a `system/health` message can describe.
pub const MAX_LINKS: usize = 4;

/// The wire links (`system/link.link`, the index of `system/health`'s link arrays), and their
/// states.
pub mod link {
    /// The Rokubi FT sensor over EtherCAT (the FT driver's MainDevice).
    pub const ETHERCAT_FT: u8 = 0;
    /// The flight controller over MAVLink (as the IMU driver receives it).
    pub const MAVLINK_FC: u8 = 1;
    /// The motion-capture system over NatNet.
    pub const NATNET_MOCAP: u8 = 2;
    /// The delta arm's servos over Dynamixel Protocol 2.0 (the arm driver).
    pub const DYNAMIXEL_ARM: u8 = 3;
    /// Not (yet) talking.
    pub const DOWN: u8 = 0;
    /// Connecting (EtherCAT: before OP; NatNet: before the model description).
    pub const CONNECTING: u8 = 1;
    /// Up (EtherCAT: in OP).
    pub const UP: u8 = 2;

    /// The links' names, by index, as preflight and the run's JSON print them.
    pub const NAMES: [&str; super::MAX_LINKS] = ["ethercat-ft", "mavlink-fc", "natnet-mocap", "dynamixel-arm"];

    /// A link state's name, as logs and the run's JSON print it ("?" for none).
    pub fn state_name(state: u8) -> &'static str {
        ["down", "connecting", "up"].get(state as usize).copied().unwrap_or("?")
    }
}

/// What the flight chain is doing about a fault, on `control/wrench` and `actuators/command`
/// (`safety` fields), from the mildest to the strongest. docs/safety.md has the policy.
pub mod safety {
    /// Everything fresh.
    pub const NOMINAL: u8 = 0;
    /// Flying on with less: a sensor or an optional service lost, the task goes on.
    pub const DEGRADED: u8 = 1;
    /// The controller holds pose and releases the contact force (an input is lost).
    pub const HOLD: u8 = 2;
    /// The flight controller holds position on its own estimate (the chain cannot fly).
    pub const FC_HOLD: u8 = 3;
    /// The flight controller lands.
    pub const FC_LAND: u8 = 4;

    /// A safety state's name, as logs and the run's JSON print it ("?" for none).
    pub fn name(state: u8) -> &'static str {
        ["NOMINAL", "DEGRADED", "HOLD", "FC_HOLD", "FC_LAND"].get(state as usize).copied().unwrap_or("?")
    }
}

/// Bits naming what was lost: `lost` fields, `estimate/state.sensors_lost` and the
/// `system/mode` reason.
pub mod lost {
    pub const FT: u32 = 1;
    pub const IMU: u32 = 1 << 1;
    pub const MOCAP: u32 = 1 << 2;
    /// `estimate/state` (the EKF).
    pub const ESTIMATE: u32 = 1 << 3;
    /// `reference/setpoint` (the trajectory).
    pub const SETPOINT: u32 = 1 << 4;
    /// `control/wrench` (the controller).
    pub const CONTROL: u32 = 1 << 5;
    /// The actuator frames (the bridge), as the flight controller sees it.
    pub const ACTUATORS: u32 = 1 << 6;
    /// The recorder (nothing is logged).
    pub const RECORDER: u32 = 1 << 7;
    /// The plant (simulation only).
    pub const PLANT: u32 = 1 << 8;
    /// The clock service (the vehicle's set: `sim/clock` without the plant).
    pub const CLOCK: u32 = 1 << 9;
    /// The arm driver (`arm/joint_state` on the vehicle): the servos hold their last goal.
    pub const ARM: u32 = 1 << 10;
    /// The ground link (services/ground-link): nothing reaches the ground station.
    pub const GROUND_LINK: u32 = 1 << 11;
    /// The losses the vehicle holds its position for (docs/safety.md): a sensor the estimate
    /// cannot fly without, the estimate, the setpoint, the command, the actuators' path or
    /// the set's clock (the estimator and the trajectory stop with it). The IMU (the
    /// estimate predicts on) and the recorder only degrade.
    pub const HOLDS: u32 = FT | MOCAP | ESTIMATE | SETPOINT | CONTROL | ACTUATORS | CLOCK;
}

/// The flight controller's mode: asked for in `hw/actuators.fc_mode`, reported in
/// `hw/imu.fc_mode` (its heartbeat).
pub mod fc {
    /// Rotor and tilt commands from the bridge.
    pub const OFFBOARD: u8 = 0;
    /// Position and attitude hold on its own estimate.
    pub const HOLD: u8 = 1;
    /// Descent at a fixed rate, then disarm.
    pub const LAND: u8 = 2;
}

ros_struct! {
    /// The common header of every message.
    pub struct Header {
        /// Per-publisher sequence number, +1 per message: gaps mean loss.
        pub seq: u64,
        /// Time of the quantity the message carries (ns, the stack's clock).
        pub stamp_ns: u64,
        /// Monotonic time at which the newest raw sample behind this message was received by
        /// its driver (ns); end-to-end latency is `publish_ns - origin_ns` of the last hop.
        /// 0: no new sample is behind it (an estimator tick that only predicted, a controller
        /// step on an estimate it has already answered): it is never timed.
        pub origin_ns: u64,
        /// Monotonic wall clock when published (ns), for per-hop latency.
        pub publish_ns: u64,
    }
}
impl RangeCheck for Header {}

ros_struct! {
    /// `sim/clock`: lockstep tick k (the plant publishes it with every sample due by tick k).
    pub struct SimClock {
        pub header: Header,
        pub tick: u64,
        pub dt_ns: u64,
    }
}
impl RangeCheck for SimClock {}

ros_struct! {
    /// `hw/ft`: the raw force-torque frame as the sensor sends it, in the sensor frame S.
    pub struct HwFt {
        pub header: Header,
        pub force_s_n: [f64; 3],
        pub torque_s_nm: [f64; 3],
        /// Sensor status word; 0 is healthy.
        pub status: u32,
        /// Non-zero when any channel saturated.
        pub saturated: u8,
    }
}
impl RangeCheck for HwFt {
    fn check_ranges(&self) -> Result<(), Invalid> {
        check_range(&self.force_s_n, -MAX_FORCE_N, MAX_FORCE_N, "force_s_n")?;
        check_range(&self.torque_s_nm, -MAX_TORQUE_NM, MAX_TORQUE_NM, "torque_s_nm")
    }
}

ros_struct! {
    /// `hw/mocap`: one rigid-body frame from the motion-capture system (marker frame M).
    pub struct HwMocap {
        pub header: Header,
        pub frame_number: u64,
        pub position_w_m: [f64; 3],
        pub q_wm: [f64; 4],
        /// 1 when the body was tracked in this frame.
        pub tracked: u8,
    }
}
impl RangeCheck for HwMocap {
    fn check_ranges(&self) -> Result<(), Invalid> {
        check_range(&self.position_w_m, -MAX_POSITION_M, MAX_POSITION_M, "position_w_m")?;
        check_unit_quat(&self.q_wm, "q_wm")
    }
}

ros_struct! {
    /// `hw/imu`: gyro and accelerometer in the IMU frame I.
    pub struct HwImu {
        pub header: Header,
        pub gyro_i_radps: [f64; 3],
        pub accel_i_mps2: [f64; 3],
        /// The flight controller's mode ([`fc`]), as its heartbeat reports it.
        pub fc_mode: u8,
    }
}
impl RangeCheck for HwImu {
    fn check_ranges(&self) -> Result<(), Invalid> {
        check_range(&self.gyro_i_radps, -MAX_RATE_RADPS, MAX_RATE_RADPS, "gyro_i_radps")?;
        check_range(&self.accel_i_mps2, -MAX_ACCEL_MPS2, MAX_ACCEL_MPS2, "accel_i_mps2")
    }
}

ros_struct! {
    /// `hw/actuators`: what the flight controller receives: rotor speeds and tilt angles.
    pub struct HwActuators {
        pub header: Header,
        pub rotor_speed_radps: [f64; N_ROTORS],
        pub tilt_rad: [f64; N_TILTS],
        /// 1 when armed; 0 stops the rotors (on the ground).
        pub armed: u8,
        /// The mode asked of the flight controller ([`fc`]); in HOLD and LAND it flies on its
        /// own and ignores the rotor and tilt commands.
        pub fc_mode: u8,
        /// Where HOLD holds, relative to the position when it engaged (world frame): backed off
        /// from the surface the tool pressed on, so the contact force is released.
        pub hold_offset_w_m: [f64; 3],
    }
}
impl RangeCheck for HwActuators {
    fn check_ranges(&self) -> Result<(), Invalid> {
        check_range(&self.rotor_speed_radps, 0.0, MAX_ROTOR_SPEED_RADPS, "rotor_speed_radps")?;
        check_range(&self.tilt_rad, -MAX_TILT_RAD, MAX_TILT_RAD, "tilt_rad")?;
        check_range(&self.hold_offset_w_m, -1.0, 1.0, "hold_offset_w_m")?;
        if self.fc_mode > fc::LAND {
            return Err(Invalid::OutOfRange("fc_mode"));
        }
        Ok(())
    }
}

impl HwActuators {
    /// The origin this frame's end-to-end latency is timed from, if it is timed at all: an
    /// armed frame the flight controller flies (OFFBOARD; in HOLD and LAND it flies on its own)
    /// with a new sample behind it (`origin_ns` not 0). The plant and `omav latency` both
    /// count by this rule.
    pub fn timed_origin_ns(&self) -> Option<u64> {
        (self.armed == 1 && self.fc_mode == fc::OFFBOARD && self.header.origin_ns != 0).then_some(self.header.origin_ns)
    }
}

ros_struct! {
    /// `sensors/ft`: the FT wrench in the body frame, raw (bias and arm gravity not removed:
    /// the estimator compensates them).
    pub struct SensorsFt {
        pub header: Header,
        pub force_b_n: [f64; 3],
        pub torque_b_nm: [f64; 3],
        pub saturated: u8,
    }
}
impl RangeCheck for SensorsFt {
    fn check_ranges(&self) -> Result<(), Invalid> {
        check_range(&self.force_b_n, -MAX_FORCE_N, MAX_FORCE_N, "force_b_n")?;
        check_range(&self.torque_b_nm, -MAX_TORQUE_NM, MAX_TORQUE_NM, "torque_b_nm")
    }
}

ros_struct! {
    /// `sensors/mocap`: body pose, and velocity by differentiation.
    pub struct SensorsMocap {
        pub header: Header,
        pub position_w_m: [f64; 3],
        pub q_wb: [f64; 4],
        pub velocity_w_mps: [f64; 3],
    }
}
impl RangeCheck for SensorsMocap {
    fn check_ranges(&self) -> Result<(), Invalid> {
        check_range(&self.position_w_m, -MAX_POSITION_M, MAX_POSITION_M, "position_w_m")?;
        check_unit_quat(&self.q_wb, "q_wb")?;
        check_range(&self.velocity_w_mps, -MAX_VELOCITY_MPS, MAX_VELOCITY_MPS, "velocity_w_mps")
    }
}

/// Workpieces a task may have located by motion capture (`sensors/workpieces`): the plant's
/// `MAX_WORKPIECES` too.
pub const MAX_LOCATED_WORKPIECES: usize = 8;

ros_struct! {
    /// One workpiece's frame as motion capture sees it.
    pub struct WorkpiecePose {
        pub position_w_m: [f64; 3],
        /// q_WP, w first.
        pub q_wp: [f64; 4],
    }
}
impl RangeCheck for WorkpiecePose {}

ros_struct! {
    /// `sensors/workpieces`: the task's workpieces as motion capture sees them (their rigid
    /// bodies, found by the task's names), by the task's index: bit i of `located_mask` says
    /// workpiece i was tracked in this frame; the other poses are zero and mean nothing.
    pub struct SensorsWorkpieces {
        pub header: Header,
        pub located_mask: u32,
        /// How many workpieces the task names (the mask's bits above are never set).
        pub count: u32,
        pub poses: [WorkpiecePose; MAX_LOCATED_WORKPIECES],
    }
}
impl RangeCheck for SensorsWorkpieces {
    fn check_ranges(&self) -> Result<(), Invalid> {
        if self.count as usize > MAX_LOCATED_WORKPIECES || self.located_mask >> self.count != 0 {
            return Err(Invalid::OutOfRange("located_mask"));
        }
        for (i, p) in self.poses.iter().enumerate() {
            if self.located_mask & (1 << i) != 0 {
                check_range(&p.position_w_m, -MAX_POSITION_M, MAX_POSITION_M, "position_w_m")?;
                check_unit_quat(&p.q_wp, "q_wp")?;
            }
        }
        Ok(())
    }
}

ros_struct! {
    /// `sensors/imu`: body rate and specific force in the body frame.
    pub struct SensorsImu {
        pub header: Header,
        pub omega_b_radps: [f64; 3],
        pub accel_b_mps2: [f64; 3],
        /// The flight controller's mode ([`fc`]).
        pub fc_mode: u8,
    }
}
impl RangeCheck for SensorsImu {
    fn check_ranges(&self) -> Result<(), Invalid> {
        check_range(&self.omega_b_radps, -MAX_RATE_RADPS, MAX_RATE_RADPS, "omega_b_radps")?;
        check_range(&self.accel_b_mps2, -MAX_ACCEL_MPS2, MAX_ACCEL_MPS2, "accel_b_mps2")
    }
}

ros_struct! {
    /// `arm/joint_state`: measured arm joints and the end-effector they put the tool tip at.
    pub struct ArmJointState {
        pub header: Header,
        pub joint_rad: [f64; 3],
        pub joint_rate_radps: [f64; 3],
        /// Tool tip in the body frame.
        pub tip_b_m: [f64; 3],
    }
}
impl RangeCheck for ArmJointState {
    fn check_ranges(&self) -> Result<(), Invalid> {
        check_range(&self.joint_rad, -MAX_TILT_RAD, MAX_TILT_RAD, "joint_rad")?;
        check_range(&self.tip_b_m, -2.0, 2.0, "tip_b_m")
    }
}

ros_struct! {
    /// `arm/command`: end-effector (tool tip) target in the body frame.
    pub struct ArmCommand {
        pub header: Header,
        pub tip_target_b_m: [f64; 3],
    }
}
impl RangeCheck for ArmCommand {
    fn check_ranges(&self) -> Result<(), Invalid> {
        check_range(&self.tip_target_b_m, -2.0, 2.0, "tip_target_b_m")
    }
}

ros_struct! {
    /// `reference/setpoint`: one sample of the task trajectory.
    pub struct ReferenceSetpoint {
        pub header: Header,
        pub position_w_m: [f64; 3],
        pub q_wb: [f64; 4],
        pub velocity_w_mps: [f64; 3],
        /// Angular velocity of the reference frame, in the reference frame.
        pub omega_r_radps: [f64; 3],
        pub accel_w_mps2: [f64; 3],
        /// Workpiece pose T_WP: origin and orientation (its z axis is the outward normal).
        pub workpiece_position_w_m: [f64; 3],
        pub workpiece_q_wp: [f64; 4],
        /// Force the tool should exert on the surface, in the workpiece frame.
        pub force_ref_p_n: [f64; 3],
        /// Arm end-effector target in the body frame.
        pub tip_target_b_m: [f64; 3],
        /// Task phase (see `Phase` in the control crate).
        pub phase: u8,
    }
}
impl RangeCheck for ReferenceSetpoint {
    fn check_ranges(&self) -> Result<(), Invalid> {
        check_range(&self.position_w_m, -MAX_POSITION_M, MAX_POSITION_M, "position_w_m")?;
        check_unit_quat(&self.q_wb, "q_wb")?;
        check_unit_quat(&self.workpiece_q_wp, "workpiece_q_wp")?;
        check_range(&self.velocity_w_mps, -MAX_VELOCITY_MPS, MAX_VELOCITY_MPS, "velocity_w_mps")?;
        check_range(&self.force_ref_p_n, -MAX_FORCE_N, MAX_FORCE_N, "force_ref_p_n")
    }
}

ros_struct! {
    /// `estimate/state`: the EKF's state and the momentum observer's estimate beside it.
    pub struct EstimateState {
        pub header: Header,
        pub position_w_m: [f64; 3],
        pub q_wb: [f64; 4],
        pub velocity_w_mps: [f64; 3],
        pub omega_b_radps: [f64; 3],
        /// Interaction force on the vehicle at the tool tip, body frame.
        pub force_i_b_n: [f64; 3],
        /// Disturbance force, world frame.
        pub force_d_w_n: [f64; 3],
        /// Disturbance torque, body frame.
        pub torque_d_b_nm: [f64; 3],
        /// Diagonal of the error-state covariance.
        pub cov_diag: [f64; N_COV],
        /// Momentum observer: external force (world) and torque (body), FT wrench removed.
        pub momentum_force_w_n: [f64; 3],
        pub momentum_torque_b_nm: [f64; 3],
        /// Measurements rejected so far (non-finite, out of range, or gated).
        pub rejected: u32,
        /// The in-flight thrust calibration's scale (1 until it has run): the rotors make this
        /// many times what the nominal k_f says.
        pub thrust_scale: f64,
        /// Sensors lost ([`lost`] bits FT, IMU, MOCAP): no sample within their timeout. The
        /// covariance was inflated when each was lost.
        pub sensors_lost: u32,
        /// The flight controller's mode ([`fc`]) from the newest IMU sample: not OFFBOARD
        /// means the controller's commands are not being flown.
        pub fc_mode: u8,
        /// Where the tool touches ([`contact_point`]): none, on the tool, or off its tip.
        pub contact_point_state: u8,
        /// Contacts flagged off the tip so far.
        pub off_tip_contacts: u32,
        /// The contact point, body frame, from the FT wrench's line of action (issue 18 §1;
        /// omav_estimation::contact_point), while `contact_point_state` is not NONE.
        pub contact_point_b_m: [f64; 3],
        /// Its standard deviation (m).
        pub contact_point_sigma_m: f64,
    }
}
/// `estimate/state.contact_point_state` values.
pub mod contact_point {
    /// Under 1 N at the FT: nothing to locate.
    pub const NONE: u8 = 0;
    /// Located on the tool: at its tip (the line of action passes within 4 cm of it).
    pub const ON_TOOL: u8 = 1;
    /// Located off the tip for longer than its debounce: a side of the tool, or not the tool.
    pub const OFF_TIP: u8 = 2;
}
impl RangeCheck for EstimateState {
    fn check_ranges(&self) -> Result<(), Invalid> {
        check_unit_quat(&self.q_wb, "q_wb")?;
        check_range(&self.position_w_m, -MAX_POSITION_M, MAX_POSITION_M, "position_w_m")?;
        check_range(&self.force_i_b_n, -MAX_FORCE_N, MAX_FORCE_N, "force_i_b_n")?;
        check_range(&self.force_d_w_n, -MAX_FORCE_N, MAX_FORCE_N, "force_d_w_n")?;
        check_range(&self.cov_diag, 0.0, f64::MAX, "cov_diag")?;
        if self.contact_point_state > contact_point::OFF_TIP {
            return Err(Invalid::OutOfRange("contact_point_state"));
        }
        check_range(&self.contact_point_b_m, -2.0, 2.0, "contact_point_b_m")?;
        check_range(&[self.contact_point_sigma_m], 0.0, 2.0, "contact_point_sigma_m")
    }
}

ros_struct! {
    /// `control/wrench`: the hybrid controller's output and its parts, body frame.
    pub struct ControlWrench {
        pub header: Header,
        /// w_act: what the allocation should produce (eq. 29/37).
        pub force_b_n: [f64; 3],
        pub torque_b_nm: [f64; 3],
        /// w_M, the motion controller's part.
        pub motion_force_b_n: [f64; 3],
        pub motion_torque_b_nm: [f64; 3],
        /// w_F, the force controller's part.
        pub force_ctrl_force_b_n: [f64; 3],
        pub force_ctrl_torque_b_nm: [f64; 3],
        /// Interaction axis ζ: 0 = x_B, 1 = y_B, 2 = z_B, 255 = none.
        pub zeta_axis: u8,
        pub sigma_p: u8,
        pub sigma_r: u8,
        /// The adapted force reference (eq. 36), body frame.
        pub force_ref_b_n: [f64; 3],
        pub phase: u8,
        /// 0 until the controller has a state to fly on: the bridge keeps the rotors stopped.
        pub armed: u8,
        /// The attitude the wrench was computed for (the virtual disturbance of eq. 76 is
        /// rotated into the body with it).
        pub q_wb_state: [f64; 4],
        /// The estimator's thrust scale, passed on to the allocation.
        pub thrust_scale: f64,
        /// What the controller is doing about a fault ([`safety`]).
        pub safety: u8,
        /// What it lost ([`lost`] bits).
        pub lost: u32,
        /// Where a flight-controller hold should back off to, relative to the vehicle, world
        /// frame: away from the surface the tool presses on (zero off contact).
        pub retreat_w_m: [f64; 3],
    }
}
impl RangeCheck for ControlWrench {
    fn check_ranges(&self) -> Result<(), Invalid> {
        check_range(&self.force_b_n, -MAX_FORCE_N, MAX_FORCE_N, "force_b_n")?;
        check_range(&self.torque_b_nm, -MAX_TORQUE_NM, MAX_TORQUE_NM, "torque_b_nm")?;
        check_unit_quat(&self.q_wb_state, "q_wb_state")?;
        check_range(&[self.thrust_scale], 0.5, 2.0, "thrust_scale")?;
        check_range(&self.retreat_w_m, -1.0, 1.0, "retreat_w_m")?;
        if self.safety > safety::FC_LAND {
            return Err(Invalid::OutOfRange("safety"));
        }
        Ok(())
    }
}

ros_struct! {
    /// `actuators/command`: the allocation's output and the wrench it achieves.
    pub struct ActuatorsCommand {
        pub header: Header,
        pub rotor_speed_radps: [f64; N_ROTORS],
        pub tilt_rad: [f64; N_TILTS],
        /// The wrench these commands produce at steady state (after saturation), body frame.
        pub achieved_force_b_n: [f64; 3],
        pub achieved_torque_b_nm: [f64; 3],
        /// Bit i set: arm i saturated.
        pub saturated_mask: u32,
        /// The bridge's safety state ([`safety`]): the controller's, raised by what the bridge
        /// and the supervisor know.
        pub safety: u8,
        /// What was lost ([`lost`] bits).
        pub lost: u32,
    }
}
impl RangeCheck for ActuatorsCommand {
    fn check_ranges(&self) -> Result<(), Invalid> {
        check_range(&self.rotor_speed_radps, 0.0, MAX_ROTOR_SPEED_RADPS, "rotor_speed_radps")?;
        check_range(&self.tilt_rad, -MAX_TILT_RAD, MAX_TILT_RAD, "tilt_rad")?;
        if self.safety > safety::FC_LAND {
            return Err(Invalid::OutOfRange("safety"));
        }
        Ok(())
    }
}

/// `system/mode.mode` values.
pub mod mode {
    pub const NOMINAL: u8 = 0;
    /// A non-critical part lost: flying on.
    pub const DEGRADED: u8 = 1;
    /// A flight-critical part lost: the failsafe of docs/safety.md is in effect.
    pub const FAILSAFE: u8 = 2;

    /// The mode's name ("?" for a code that is none).
    pub fn name(m: u8) -> &'static str {
        ["NOMINAL", "DEGRADED", "FAILSAFE"].get(m as usize).copied().unwrap_or("?")
    }
}

/// `system/health.state` values, per service.
pub mod service_state {
    /// Spawned, not yet heard from.
    pub const STARTING: u8 = 0;
    pub const RUNNING: u8 = 1;
    /// Alive but silent past its stall deadline.
    pub const STALLED: u8 = 2;
    /// Ended and not (yet) restarted.
    pub const DEAD: u8 = 3;
    /// Waiting out its restart backoff.
    pub const RESTARTING: u8 = 4;
}

ros_struct! {
    /// `system/mode`: NOMINAL (0), DEGRADED (1), FAILSAFE (2) ([`mode`]), published by the
    /// supervisor on every change and at least every 100 ms.
    pub struct SystemMode {
        pub header: Header,
        pub mode: u8,
        /// What is lost ([`lost`] bits).
        pub reason: u32,
        /// Where the operator has the flight ([`operator`] phases; AUTO: no operator, the
        /// task flies on its own from the start).
        pub operator: u8,
        /// The task's time at `header.publish_ns` (s; 0 under AUTO): the trajectory follows
        /// it, running on from it in TAKEOFF and RUNNING.
        pub task_s: f64,
        /// The time in the current phase at `header.publish_ns` (s): in LANDING, the time
        /// along the landing route.
        pub phase_s: f64,
    }
}
impl RangeCheck for SystemMode {
    fn check_ranges(&self) -> Result<(), Invalid> {
        if self.mode > 2 {
            return Err(Invalid::OutOfRange("mode"));
        }
        if self.operator > operator::LANDING {
            return Err(Invalid::OutOfRange("operator"));
        }
        Ok(())
    }
}

/// The operator's control of a flight: the phases (`system/mode.operator`), the commands
/// (`omav ctl`, [`OperatorRequest`]), and the service they travel on. docs/safety.md
/// "Operator control" has the rules.
pub mod operator {
    /// No operator: the task flies on its own from the start (simulation without
    /// `--operator`).
    pub const AUTO: u8 = 0;
    /// On the ground, rotors stopped; `arm` (gated by the preflight checks) arms.
    pub const DISARMED: u8 = 1;
    /// Rotors at the task's start, on the ground; `takeoff` flies the task's first segment.
    pub const ARMED: u8 = 2;
    /// Flying the task's first segment, then holding at its end; `start` goes on.
    pub const TAKEOFF: u8 = 3;
    /// The task's clock runs.
    pub const RUNNING: u8 = 4;
    /// The task's clock stopped by `pause`: held where the task was, still; `resume` goes on.
    pub const PAUSED: u8 = 5;
    /// The task's clock stopped by a fault (a failsafe while running): held as paused; the
    /// task goes on only when the operator says `resume` (and the set is NOMINAL again).
    pub const HELD: u8 = 6;
    /// Aborted (by `abort`, a first `land` in flight, or the operator lost): the controller
    /// holds backed off from the surface, the contact released; `land` lands.
    pub const ABORTED: u8 = 7;
    /// Flying the landing route: back off, up, across to above the task's start, down onto
    /// it; DISARMED once down.
    pub const LANDING: u8 = 8;

    /// The phases' names, by code.
    pub const PHASE_NAMES: [&str; 9] = ["AUTO", "DISARMED", "ARMED", "TAKEOFF", "RUNNING", "PAUSED", "HELD", "ABORTED", "LANDING"];

    /// `omav ctl` commands ([`super::OperatorRequest::command`]), by code: their names.
    pub const COMMAND_NAMES: [&str; 8] = ["status", "arm", "takeoff", "start", "pause", "resume", "abort", "land"];
    pub const CMD_STATUS: u8 = 0;
    pub const CMD_ARM: u8 = 1;
    pub const CMD_TAKEOFF: u8 = 2;
    pub const CMD_START: u8 = 3;
    pub const CMD_PAUSE: u8 = 4;
    pub const CMD_RESUME: u8 = 5;
    pub const CMD_ABORT: u8 = 6;
    pub const CMD_LAND: u8 = 7;

    /// The request-response service the supervisor serves the commands on.
    pub const SERVICE: &str = "operator/command";
    /// Clients (`omav ctl` invocations) at once.
    pub const MAX_CLIENTS: usize = 4;
    /// Requests a client may have unanswered.
    pub const MAX_ACTIVE_REQUESTS: usize = 1;
    /// Bytes of the reply's text (UTF-8, NUL-padded).
    pub const REPLY_TEXT: usize = 480;

    /// The phase's name.
    pub fn phase_name(phase: u8) -> &'static str {
        PHASE_NAMES.get(phase as usize).copied().unwrap_or("?")
    }

    /// A command's code from its name.
    pub fn command_of(name: &str) -> Option<u8> {
        COMMAND_NAMES.iter().position(|n| *n == name).map(|i| i as u8)
    }
}

/// One operator command (`omav ctl`), on the [`operator::SERVICE`] request-response service.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
pub struct OperatorRequest {
    /// [`operator`] command code.
    pub command: u8,
}

/// The supervisor's answer to an [`OperatorRequest`]: accepted or refused, and why; the
/// phase and the set's mode after it.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct OperatorReply {
    pub command: u8,
    /// 1: done; 0: refused (the text says why).
    pub accepted: u8,
    /// [`operator`] phase after the command.
    pub phase: u8,
    /// `system/mode.mode` and `.reason` when answered.
    pub mode: u8,
    pub reason: u32,
    /// The task's time after the command (s).
    pub task_s: f64,
    /// What was done, or why not (UTF-8, NUL-padded; cut at a character boundary).
    pub text: [u8; operator::REPLY_TEXT],
}

impl Default for OperatorReply {
    fn default() -> Self {
        Self { command: 0, accepted: 0, phase: 0, mode: 0, reason: 0, task_s: 0.0, text: [0; operator::REPLY_TEXT] }
    }
}

impl OperatorReply {
    /// A reply with `text` (cut to fit, at a character boundary).
    pub fn new(command: u8, accepted: bool, phase: u8, text: &str) -> Self {
        let mut r = Self { command, accepted: accepted as u8, phase, ..Default::default() };
        let mut n = text.len().min(operator::REPLY_TEXT);
        while !text.is_char_boundary(n) {
            n -= 1;
        }
        r.text[..n].copy_from_slice(&text.as_bytes()[..n]);
        r
    }

    /// The reply's text.
    pub fn text(&self) -> &str {
        let n = self.text.iter().position(|b| *b == 0).unwrap_or(self.text.len());
        core::str::from_utf8(&self.text[..n]).unwrap_or("(not UTF-8)")
    }
}

ros_struct! {
    /// `system/health`: per service, state, restarts, last seen and deadline misses.
    pub struct SystemHealth {
        pub header: Header,
        pub n_services: u32,
        pub state: [u8; MAX_SERVICES],
        pub restarts: [u32; MAX_SERVICES],
        pub last_seen_ns: [u64; MAX_SERVICES],
        pub deadline_misses: [u32; MAX_SERVICES],
        /// Times each was found stalled.
        pub stalls: [u32; MAX_SERVICES],
        /// Per wire link ([`link`] index): its state, frames, errors (every kind its decoder
        /// names), frames lost (gaps, timeouts) and, for EtherCAT, wrong working counters.
        pub link_state: [u8; MAX_LINKS],
        pub link_frames: [u64; MAX_LINKS],
        pub link_errors: [u32; MAX_LINKS],
        pub link_lost: [u32; MAX_LINKS],
        pub link_wkc_errors: [u32; MAX_LINKS],
    }
}
impl RangeCheck for SystemHealth {
    fn check_ranges(&self) -> Result<(), Invalid> {
        if self.n_services as usize > MAX_SERVICES {
            return Err(Invalid::OutOfRange("n_services"));
        }
        Ok(())
    }
}

ros_struct! {
    /// `sim/truth`: the plant's true state and every wrench it applied, by source. For
    /// evaluation and logs only: no flight service reads it.
    pub struct SimTruth {
        pub header: Header,
        pub position_w_m: [f64; 3],
        pub q_wb: [f64; 4],
        pub velocity_w_mps: [f64; 3],
        pub omega_b_radps: [f64; 3],
        /// Acceleration of the whole vehicle's COG (position and velocity above are the body
        /// origin's), world frame.
        pub accel_w_mps2: [f64; 3],
        /// Whole-vehicle COG in the body frame (moves with the arm).
        pub cog_b_m: [f64; 3],
        /// Tool tip, world frame.
        pub tip_w_m: [f64; 3],
        /// Actuation: the rotors' wrench about the body origin, body frame (the virtual
        /// disturbance of eq. 76, when active, is inside it).
        pub actuation_force_b_n: [f64; 3],
        pub actuation_torque_b_nm: [f64; 3],
        /// Contact at the tool tip: the force on the vehicle (f_i), body frame.
        pub contact_force_b_n: [f64; 3],
        /// Disturbance: wind and the virtual disturbance (as the force it adds), world force
        /// and body torque about the COG.
        pub disturbance_force_w_n: [f64; 3],
        pub disturbance_torque_b_nm: [f64; 3],
        /// The virtual disturbance part alone (world).
        pub virtual_force_w_n: [f64; 3],
        /// Gravity on the whole vehicle, world frame.
        pub gravity_force_w_n: [f64; 3],
        /// Contact force from the legs on the ground, world frame.
        pub ground_force_w_n: [f64; 3],
        /// 1 while the tool touches a workpiece.
        pub in_contact: u8,
        /// Index of the touched workpiece (0 = the ground, 255 = none).
        pub contact_surface: u8,
        pub penetration_m: f64,
        /// Collision events so far (a non-tool part entering any surface).
        pub collisions: u32,
    }
}
impl RangeCheck for SimTruth {
    fn check_ranges(&self) -> Result<(), Invalid> {
        check_unit_quat(&self.q_wb, "q_wb")
    }
}

ros_struct! {
    /// `sim/ack`: in lockstep, a service says it has done everything for a plant tick, so
    /// the plant may advance (and no subscriber queue ever overflows).
    pub struct TickAck {
        pub header: Header,
        pub tick: u64,
        /// Who acknowledges (`omav_kit::ServiceId`).
        pub service: u8,
    }
}
impl RangeCheck for TickAck {}

ros_struct! {
    /// `system/link`: a wire driver's link, at 10 Hz (the supervisor folds it into
    /// `system/health`).
    pub struct LinkStatus {
        pub header: Header,
        /// Which link ([`link`]).
        pub link: u8,
        pub state: u8,
        pub frames: u64,
        pub errors: u32,
        pub lost: u32,
        pub wkc_errors: u32,
    }
}
impl RangeCheck for LinkStatus {
    fn check_ranges(&self) -> Result<(), Invalid> {
        if self.link as usize >= MAX_LINKS {
            return Err(Invalid::OutOfRange("link"));
        }
        if self.state > link::UP {
            return Err(Invalid::OutOfRange("state"));
        }
        Ok(())
    }
}

impl_message!(
    LinkStatus,
    SimClock,
    TickAck,
    HwFt,
    HwMocap,
    HwImu,
    HwActuators,
    SensorsFt,
    SensorsMocap,
    SensorsWorkpieces,
    SensorsImu,
    ArmJointState,
    ArmCommand,
    ReferenceSetpoint,
    EstimateState,
    ControlWrench,
    ActuatorsCommand,
    SystemMode,
    SystemHealth,
    SimTruth,
);

/// Identity quaternion, w first.
pub const Q_IDENTITY: [f64; 4] = [1.0, 0.0, 0.0, 0.0];
