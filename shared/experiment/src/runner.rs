//! The lockstep, in-process run: plant tick k → drivers → (reference, controller,
//! allocation at the control rate) → actuator frame for tick k → plant steps. No threads and
//! no wall clock in the loop, so a seed gives the same figures on every machine; the wall
//! clock is read only around the loop, for the real-time factor.

use crate::reference::WaypointReference;
use crate::scenario::Resolved;
use omav_control::motion::NominalModel;
use omav_control::{MotionController, RigidState};
use omav_drivers::{FtDriver, ImuDriver, MocapDriver};
use omav_log::{LogError, McapLog};
use omav_messages::topics as t;
use omav_messages::*;
use omav_models::math::{arr3, quat_from_wxyz, quat_to_wxyz, v3};
use omav_models::vehicle::airframe_inertia;
use omav_models::{mass_properties, Airframe, Arm, Wrench};
use omav_plant::{Plant, PlantConfig, PlantError};
use std::collections::BTreeMap;
use std::io::{Seek, Write};

/// Why a run could not be completed.
#[derive(Debug)]
pub enum RunError {
    Plant(PlantError),
    Log(LogError),
}

impl std::fmt::Display for RunError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RunError::Plant(e) => write!(f, "plant: {e}"),
            RunError::Log(e) => write!(f, "log: {e}"),
        }
    }
}

impl std::error::Error for RunError {}

impl From<LogError> for RunError {
    fn from(e: LogError) -> Self {
        RunError::Log(e)
    }
}

/// The figures of one run. Everything but `wall_time_s` and `realtime_factor` is a
/// deterministic function of the scenario and the seed.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Report {
    pub scenario: String,
    pub seed: u64,
    pub duration_s: f64,
    pub wall_time_s: f64,
    pub realtime_factor: f64,
    pub position_error_rms_m: f64,
    pub position_error_max_m: f64,
    pub attitude_error_max_deg: f64,
    pub attitude_error_rms_deg: f64,
    pub min_altitude_m: f64,
    pub collisions: u32,
    /// Control steps in which the allocation clipped any arm.
    pub saturated_steps: u64,
    pub control_steps: u64,
    pub sensor_rejections: u64,
    /// The plant's drawn mismatch, for the record.
    pub true_mass_kg: f64,
    pub true_k_f_ratio: f64,
}

impl Report {
    /// The JSON object `omav experiment --json` prints (keys sorted, so the text is stable).
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "scenario": self.scenario,
            "seed": self.seed,
            "duration_s": self.duration_s,
            "wall_time_s": self.wall_time_s,
            "realtime_factor": self.realtime_factor,
            "position_error_rms_m": self.position_error_rms_m,
            "position_error_max_m": self.position_error_max_m,
            "attitude_error_max_deg": self.attitude_error_max_deg,
            "attitude_error_rms_deg": self.attitude_error_rms_deg,
            "min_altitude_m": self.min_altitude_m,
            "collisions": self.collisions,
            "saturated_steps": self.saturated_steps,
            "control_steps": self.control_steps,
            "sensor_rejections": self.sensor_rejections,
            "true_mass_kg": self.true_mass_kg,
            "true_k_f_ratio": self.true_k_f_ratio,
        })
    }

    /// Field names that depend on the wall clock: excluded from determinism comparisons.
    pub const TIMING_FIELDS: [&'static str; 2] = ["wall_time_s", "realtime_factor"];
}

/// Where a run's messages go: an MCAP log, or nowhere.
pub trait Sink {
    fn put<M: Message>(&mut self, topic: &t::Topic<M>, msg: &M) -> Result<(), LogError>;
}

/// Discards everything (the fast path for metrics-only runs and Monte Carlo).
pub struct NoSink;

impl Sink for NoSink {
    fn put<M: Message>(&mut self, _: &t::Topic<M>, _: &M) -> Result<(), LogError> {
        Ok(())
    }
}

impl<W: Write + Seek> Sink for McapLog<W> {
    fn put<M: Message>(&mut self, topic: &t::Topic<M>, msg: &M) -> Result<(), LogError> {
        self.log(topic, msg)
    }
}

/// Metadata a log of this run carries: the scenario, every parameter file, the seed.
pub fn run_metadata(res: &Resolved, seed: u64, git_revision: &str) -> Vec<(String, BTreeMap<String, String>)> {
    let mut run = BTreeMap::new();
    run.insert("scenario_path".into(), res.path.display().to_string());
    run.insert("seed".into(), seed.to_string());
    run.insert("git_revision".into(), git_revision.to_string());
    run.insert("mode".into(), "experiment (in-process, lockstep)".into());
    let mut scen = BTreeMap::new();
    scen.insert(res.path.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default(), res.text.clone());
    let params: BTreeMap<String, String> = res.param_files.iter().cloned().collect();
    vec![("run".into(), run), ("scenario".into(), scen), ("params".into(), params)]
}

fn hdr(seq: u64, stamp_ns: u64, origin_ns: u64) -> Header {
    Header { seq, stamp_ns, origin_ns, publish_ns: stamp_ns }
}

/// Runs a resolved scenario with a seed, sending every message to `sink`.
pub fn run<S: Sink>(res: &Resolved, seed: u64, sink: &mut S) -> Result<Report, RunError> {
    let sc = &res.scenario;
    let cfg = PlantConfig {
        vehicle: res.vehicle.clone(),
        arm: res.arm.clone(),
        sensors: res.sensors.clone(),
        plant: res.plant.clone(),
        workpieces: sc.workpiece.clone(),
        wind: sc.wind.clone(),
        initial_position_w_m: sc.initial.position_w_m,
        initial_yaw_rad: sc.initial.yaw_deg.to_radians(),
        seed,
        mismatch: sc.mismatch,
    };
    let mut plant = Plant::new(&cfg).map_err(RunError::Plant)?;

    // The flight side: nominal parameters only.
    let airframe = Airframe::new(&res.vehicle);
    let arm = Arm::new(&res.arm);
    let arm_cfg = arm.home();
    let mp = mass_properties(&res.vehicle, &airframe_inertia(&res.vehicle), &arm, &arm_cfg);
    let model = NominalModel { mass_kg: mp.mass_kg, inertia: mp.inertia_cog, cog_b: mp.cog_b };
    let mut motion = MotionController::new(res.controller.motion.clone());
    let reference = WaypointReference::new(&sc.waypoint);
    let (mut ft_drv, mut imu_drv, mut mocap_drv) = (FtDriver::default(), ImuDriver::default(), MocapDriver::default());

    let dt_plant = plant.dt_s();
    let period = (res.plant.integration.rate_hz / sc.control_rate_hz).round() as u64;
    let dt_ctrl = dt_plant * period as f64;
    let n_ticks = (sc.duration_s / dt_plant).round() as u64;

    let mut rep = Report { scenario: sc.name.clone(), seed, duration_s: n_ticks as f64 * dt_plant, min_altitude_m: f64::INFINITY, ..Default::default() };
    rep.true_mass_kg = plant.mass_properties().mass_kg;
    rep.true_k_f_ratio = plant.true_model().k_f / res.vehicle.rotor.k_f;

    let mut prev_tilt = [0.0; 6];
    let mut seq_ctrl = 0u64;
    let (mut sum_e2, mut sum_a2, mut n_err) = (0.0, 0.0, 0u64);
    let mut mode_sent = false;

    let start = std::time::Instant::now();
    for k in 0..n_ticks {
        let out = plant.outputs();
        let now = out.clock.header.stamp_ns;
        sink.put(&t::SIM_CLOCK, &out.clock)?;
        if let Some(m) = &out.ft {
            sink.put(&t::HW_FT, m)?;
            match ft_drv.step(m, now) {
                Ok(s) => sink.put(&t::SENSORS_FT, &s)?,
                Err(_) => rep.sensor_rejections += 1,
            }
        }
        if let Some(m) = &out.imu {
            sink.put(&t::HW_IMU, m)?;
            match imu_drv.step(m, now) {
                Ok(s) => sink.put(&t::SENSORS_IMU, &s)?,
                Err(_) => rep.sensor_rejections += 1,
            }
        }
        if let Some(m) = &out.mocap {
            sink.put(&t::HW_MOCAP, m)?;
            match mocap_drv.step(m, now) {
                Ok(s) => sink.put(&t::SENSORS_MOCAP, &s)?,
                Err(_) => rep.sensor_rejections += 1,
            }
        }
        let truth = out.truth;
        sink.put(&t::SIM_TRUTH, &truth)?;
        if !mode_sent {
            sink.put(&t::SYSTEM_MODE, &SystemMode { header: hdr(1, now, now), mode: 0, reason: 0 })?;
            mode_sent = true;
        }

        let time = k as f64 * dt_plant;
        if k % period == 0 {
            seq_ctrl += 1;
            let r = reference.sample(time);
            sink.put(
                &t::REFERENCE_SETPOINT,
                &ReferenceSetpoint {
                    header: hdr(seq_ctrl, now, now),
                    position_w_m: arr3(&r.position_w),
                    q_wb: quat_to_wxyz(&r.q_wr),
                    velocity_w_mps: arr3(&r.velocity_w),
                    omega_r_radps: arr3(&r.omega_r),
                    accel_w_mps2: arr3(&r.accel_w),
                    workpiece_position_w_m: [0.0; 3],
                    workpiece_q_wp: Q_IDENTITY,
                    force_ref_p_n: [0.0; 3],
                    tip_target_b_m: arr3(&arm_cfg.tip_b),
                    phase: 0,
                },
            )?;
            // The controller reads the true state until the estimator is in the loop.
            let x = RigidState {
                position_w: v3(&truth.position_w_m),
                q_wb: quat_from_wxyz(&truth.q_wb),
                velocity_w: v3(&truth.velocity_w_mps),
                omega_b: v3(&truth.omega_b_radps),
            };
            let mo = motion.step(dt_ctrl, &x, &r, &model, true);
            let w: Wrench = mo.wrench_b;
            sink.put(
                &t::CONTROL_WRENCH,
                &ControlWrench {
                    header: hdr(seq_ctrl, now, now),
                    force_b_n: [w[0], w[1], w[2]],
                    torque_b_nm: [w[3], w[4], w[5]],
                    motion_force_b_n: [w[0], w[1], w[2]],
                    motion_torque_b_nm: [w[3], w[4], w[5]],
                    force_ctrl_force_b_n: [0.0; 3],
                    force_ctrl_torque_b_nm: [0.0; 3],
                    zeta_axis: 255,
                    sigma_p: 0,
                    sigma_r: 0,
                    force_ref_b_n: [0.0; 3],
                    phase: 0,
                },
            )?;
            let al = airframe.allocate(&w, &prev_tilt);
            prev_tilt = al.tilt_rad;
            if al.saturated_mask != 0 {
                rep.saturated_steps += 1;
            }
            rep.control_steps += 1;
            let a = al.achieved;
            sink.put(
                &t::ACTUATORS_COMMAND,
                &ActuatorsCommand {
                    header: hdr(seq_ctrl, now, now),
                    rotor_speed_radps: al.rotor_speed_radps,
                    tilt_rad: al.tilt_rad,
                    achieved_force_b_n: [a[0], a[1], a[2]],
                    achieved_torque_b_nm: [a[3], a[4], a[5]],
                    saturated_mask: al.saturated_mask,
                },
            )?;
            let hw = HwActuators { header: hdr(seq_ctrl, now, now), rotor_speed_radps: al.rotor_speed_radps, tilt_rad: al.tilt_rad, armed: 1 };
            sink.put(&t::HW_ACTUATORS, &hw)?;
            plant.set_actuators(&hw);
            sink.put(
                &t::ARM_JOINT_STATE,
                &ArmJointState { header: hdr(seq_ctrl, now, now), joint_rad: plant.arm_config().joints_rad, joint_rate_radps: [0.0; 3], tip_b_m: arr3(&plant.arm_config().tip_b) },
            )?;

            // Metrics at the control rate, on the true state against the reference.
            let e = (v3(&truth.position_w_m) - r.position_w).norm();
            let ea = quat_from_wxyz(&truth.q_wb).angle_to(&r.q_wr).to_degrees();
            sum_e2 += e * e;
            sum_a2 += ea * ea;
            n_err += 1;
            rep.position_error_max_m = rep.position_error_max_m.max(e);
            rep.attitude_error_max_deg = rep.attitude_error_max_deg.max(ea);
        }
        rep.min_altitude_m = rep.min_altitude_m.min(truth.position_w_m[2]);
        plant.advance();
    }
    rep.wall_time_s = start.elapsed().as_secs_f64();
    rep.realtime_factor = rep.duration_s / rep.wall_time_s.max(1e-9);
    rep.position_error_rms_m = (sum_e2 / n_err.max(1) as f64).sqrt();
    rep.attitude_error_rms_deg = (sum_a2 / n_err.max(1) as f64).sqrt();
    rep.collisions = plant.outputs().truth.collisions;
    Ok(rep)
}
