//! The plant simulator: it stands in for the OMAV and talks to the drivers the way the
//! hardware would (raw `hw/*` frames at their own rates, with noise, bias and latency).
//!
//! Physics (docs/models.md): the whole vehicle is one rigid body whose COG and inertia follow
//! the arm's configuration. The state is the system COG p (world), its velocity v, the
//! attitude q_WB and the body rate ω. Newton on the COG is exact for any internal arm motion;
//! Euler about the COG neglects the arm's internal angular momentum (the paper's quasi-static
//! arm). Forces: the rotors' wrench (actuators integrated with their lags and limits), gravity,
//! wind, tool-tip contact with finite workpieces and the ground (penalty + regularised
//! Coulomb), and the landing legs on the ground. Integration: fixed-step RK4 at the plant rate
//! with sub-steps for stiff contact; the quaternion is renormalised after every step.
//!
//! Model mismatch: the plant draws its own mass, inertia, thrust constant and COG offset per
//! seed around the nominal parameters the flight services use. Deterministic for a seed.
// Index loops over the three joints read as the kinematics equations do.
#![allow(clippy::needless_range_loop)]

pub mod contact;
pub mod fc;
pub mod params;
pub mod rng;
pub mod wind;

use contact::Surface;
use nalgebra::Quaternion;
use omav_messages::{Header, HwActuators, HwFt, HwImu, HwMocap, SimClock, SimTruth};
use omav_models::math::{arr3, g_w, quat_to_wxyz, Quat, M3, V3};
use omav_models::vehicle::airframe_inertia;
use omav_models::{mass_properties, Airframe, Arm, ArmConfig, ArmKind, ArmParams, MassProperties, SensorParams, VehicleParams, Wrench};
pub use params::{PlantParams, WindParams, WorkpieceSpec};
use rng::{Noise, Stream};
use wind::Wind;

/// Workpieces a scenario may place (plus the ground).
pub const MAX_WORKPIECES: usize = 8;
/// Mocap frames in flight at once (latency / period, with margin).
pub const MOCAP_QUEUE: usize = 32;
/// Radius of a landing-leg foot for collision checks against workpieces (m).
pub const FOOT_RADIUS_M: f64 = 0.01;
/// No part of the vehicle but the tool lies farther than this from the body origin (m): a
/// surface farther away than this cannot be touched by rotors, body or legs, so the checks
/// skip it.
pub const VEHICLE_RADIUS_M: f64 = 0.6;

/// A start whose lowest foot is within this of the ground (m, above or below) stands on its
/// legs: the plant puts it at rest on them ([`Plant::new`]). The scenarios' "resting on the
/// legs" heights are rounded to the centimetre.
pub const SETTLE_BAND_M: f64 = 0.01;

/// Everything the plant needs to start.
#[derive(Debug, Clone)]
pub struct PlantConfig {
    /// Nominal parameters: the plant perturbs them per seed unless `mismatch` is false.
    pub vehicle: VehicleParams,
    pub arm: ArmParams,
    pub sensors: SensorParams,
    pub plant: PlantParams,
    pub workpieces: Vec<WorkpieceSpec>,
    pub wind: WindParams,
    /// Body origin at start (m) and yaw (rad); the vehicle starts level and at rest.
    pub initial_position_w_m: [f64; 3],
    pub initial_yaw_rad: f64,
    /// The delta arm's joints at start (rad); None = its home. Ignored for the stick.
    pub initial_joints_rad: Option<[f64; 3]>,
    pub seed: u64,
    pub mismatch: bool,
}

/// Why a plant could not be built.
#[derive(Debug, Clone, PartialEq)]
pub enum PlantError {
    /// A sensor's rate does not divide the plant rate (name, rate).
    RateNotDivisor(&'static str, f64),
    /// More workpieces than [`MAX_WORKPIECES`].
    TooManyWorkpieces(usize),
    /// The mocap latency needs more frames in flight than [`MOCAP_QUEUE`].
    LatencyTooLong,
    /// The initial joint angles put the delta arm outside its workspace.
    InitialJoints(omav_models::KinematicsError),
}

impl std::fmt::Display for PlantError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PlantError::RateNotDivisor(n, r) => write!(f, "sensor rate {n} = {r} Hz does not divide the plant rate"),
            PlantError::InitialJoints(e) => write!(f, "initial arm joints: {e}"),
            PlantError::TooManyWorkpieces(n) => write!(f, "{n} workpieces: at most {MAX_WORKPIECES}"),
            PlantError::LatencyTooLong => write!(f, "mocap latency too long for the frame queue ({MOCAP_QUEUE})"),
        }
    }
}

impl std::error::Error for PlantError {}

/// The parameters the plant really has after the per-seed draw.
#[derive(Debug, Clone, PartialEq)]
pub struct TrueModel {
    pub vehicle: VehicleParams,
    pub k_f: f64,
    /// Each rotor's thrust constant: `k_f` times its own spread factor.
    pub rotor_k_f: [f64; 12],
    pub cog_offset_b: V3,
}

/// The rigid-body state integrated by RK4.
#[derive(Debug, Clone, Copy)]
struct Rb {
    p: V3,
    v: V3,
    q: Quaternion<f64>,
    w: V3,
}

#[derive(Debug, Clone, Copy)]
struct Deriv {
    dp: V3,
    dv: V3,
    dq: Quaternion<f64>,
    dw: V3,
}

/// Contact bookkeeping from one derivative evaluation.
#[derive(Debug, Clone, Copy, Default)]
struct ContactInfo {
    tip_force_w: V3,
    tip_depth: f64,
    tip_surface: Option<usize>,
    ground_w: V3,
}

/// What the plant emits at one tick.
#[derive(Debug, Clone, Copy, Default)]
pub struct Outputs {
    pub clock: SimClock,
    pub ft: Option<HwFt>,
    pub imu: Option<HwImu>,
    pub mocap: Option<HwMocap>,
    pub truth: SimTruth,
}

pub struct Plant {
    airframe: Airframe,
    truth_model: TrueModel,
    arm: Arm,
    arm_cfg: ArmConfig,
    joints: [f64; 3],
    joint_targets: [f64; 3],
    airframe_inertia: M3,
    mass: MassProperties,
    inertia_inv: M3,
    rb: Rb,
    rotor: [f64; 12],
    tilt: [f64; 6],
    rotor_cmd: [f64; 12],
    tilt_cmd: [f64; 6],
    act: Wrench,
    surfaces: [Option<Surface>; MAX_WORKPIECES + 1],
    wind: Wind,
    wind_f_w: V3,
    wind_t_b: V3,
    /// Extra world force added to the actuators' input upstream (eq. 76), for the truth only.
    virtual_force_w: V3,
    virtual_torque_b: V3,
    tick: u64,
    dt: f64,
    dt_ns: u64,
    substeps: u32,
    sensors: SensorParams,
    ft_period: u64,
    imu_period: u64,
    /// The same periods in seconds (the bias walks' steps).
    ft_period_s: f64,
    imu_period_s: f64,
    mocap_period: u64,
    mocap_latency_ticks: u64,
    mocap_queue: [Option<(u64, HwMocap)>; MOCAP_QUEUE],
    n_mocap: Noise,
    n_imu: Noise,
    n_ft: Noise,
    n_drift: Noise,
    ft_bias: Wrench,
    gyro_bias: V3,
    accel_bias: V3,
    seq_ft: u64,
    seq_imu: u64,
    seq_mocap: u64,
    seq_truth: u64,
    collisions: u32,
    colliding: bool,
    last: ContactInfo,
    acc_cog_w: V3,
    alpha_b: V3,
    /// Per-tick gains of the first-order lags, 1 − exp(−dt/τ), computed once.
    k_rotor_up: f64,
    k_rotor_down: f64,
    k_tilt: f64,
    k_joint: f64,
    /// The flight controller's failsafe (hold, land, offboard loss).
    pub fc: fc::FlightController,
}

fn period(name: &'static str, plant_hz: f64, rate_hz: f64) -> Result<u64, PlantError> {
    let p = plant_hz / rate_hz;
    if (p - p.round()).abs() > 1e-9 || p < 1.0 {
        return Err(PlantError::RateNotDivisor(name, rate_hz));
    }
    Ok(p.round() as u64)
}

impl Plant {
    pub fn new(cfg: &PlantConfig) -> Result<Self, PlantError> {
        let truth_model = draw_mismatch(cfg);
        let mut af_params = truth_model.vehicle.clone();
        af_params.rotor.k_f = truth_model.k_f;
        let airframe = Airframe::new(&af_params);
        let arm = Arm::new(&cfg.arm);
        let joints = match &arm.kind {
            ArmKind::Stick(_) => [0.0; 3],
            ArmKind::Delta(d) => cfg.initial_joints_rad.unwrap_or_else(|| d.home_joints()),
        };
        let arm_cfg = arm.config(&joints).map_err(PlantError::InitialJoints)?;
        let ai = airframe_inertia(&truth_model.vehicle);

        if cfg.workpieces.len() > MAX_WORKPIECES {
            return Err(PlantError::TooManyWorkpieces(cfg.workpieces.len()));
        }
        let mut surfaces: [Option<Surface>; MAX_WORKPIECES + 1] = Default::default();
        surfaces[0] = Some(Surface::ground(&cfg.plant.ground));
        for (i, w) in cfg.workpieces.iter().enumerate() {
            surfaces[i + 1] = Some(Surface::from_spec(w, &cfg.plant.contact));
        }

        let hz = cfg.plant.integration.rate_hz;
        let dt_ns = (1e9 / hz).round() as u64;
        let s = &cfg.sensors;
        let mocap_period = period("mocap.rate_hz", hz, s.mocap.rate_hz)?;
        let mocap_latency_ticks = (s.mocap.latency_s * hz).round() as u64;
        if mocap_latency_ticks / mocap_period + 2 > MOCAP_QUEUE as u64 {
            return Err(PlantError::LatencyTooLong);
        }

        let mut nb = Noise::new(cfg.seed, Stream::Bias);
        let fb = s.ft.force_bias_max_n;
        let tb = s.ft.torque_bias_max_nm;
        let ft_bias = Wrench::new(nb.symmetric(fb), nb.symmetric(fb), nb.symmetric(fb), nb.symmetric(tb), nb.symmetric(tb), nb.symmetric(tb));
        let gb = s.imu.gyro_bias_sigma_radps;
        let gyro_bias = V3::new(gb * nb.gauss(), gb * nb.gauss(), gb * nb.gauss());
        // Drawn after the gyro's, so a seed's earlier draws are as they were.
        let ab = s.imu.accel_bias_sigma_mps2;
        let accel_bias = V3::new(ab * nb.gauss(), ab * nb.gauss(), ab * nb.gauss());

        let q0 = Quat::from_axis_angle(&V3::z_axis(), cfg.initial_yaw_rad);
        let mut plant = Self {
            airframe,
            truth_model: truth_model.clone(),
            arm: arm.clone(),
            arm_cfg,
            joints,
            joint_targets: joints,
            airframe_inertia: ai,
            mass: MassProperties { mass_kg: 1.0, cog_b: V3::zeros(), inertia_cog: M3::identity() },
            inertia_inv: M3::identity(),
            rb: Rb { p: V3::zeros(), v: V3::zeros(), q: *q0.quaternion(), w: V3::zeros() },
            rotor: [0.0; 12],
            tilt: [0.0; 6],
            rotor_cmd: [0.0; 12],
            tilt_cmd: [0.0; 6],
            act: Wrench::zeros(),
            surfaces,
            wind: Wind::new(&cfg.wind, cfg.seed),
            wind_f_w: V3::zeros(),
            wind_t_b: V3::zeros(),
            virtual_force_w: V3::zeros(),
            virtual_torque_b: V3::zeros(),
            tick: 0,
            dt: 1.0 / hz,
            dt_ns,
            substeps: cfg.plant.integration.substeps,
            sensors: s.clone(),
            ft_period: period("ft.rate_hz", hz, s.ft.rate_hz)?,
            imu_period: period("imu.rate_hz", hz, s.imu.rate_hz)?,
            ft_period_s: 1.0 / s.ft.rate_hz,
            imu_period_s: 1.0 / s.imu.rate_hz,
            mocap_period,
            mocap_latency_ticks,
            mocap_queue: [None; MOCAP_QUEUE],
            n_mocap: Noise::new(cfg.seed, Stream::Mocap),
            n_imu: Noise::new(cfg.seed, Stream::Imu),
            n_ft: Noise::new(cfg.seed, Stream::Ft),
            n_drift: Noise::new(cfg.seed, Stream::Drift),
            ft_bias,
            gyro_bias,
            accel_bias,
            seq_ft: 0,
            seq_imu: 0,
            seq_mocap: 0,
            seq_truth: 0,
            collisions: 0,
            colliding: false,
            last: ContactInfo::default(),
            acc_cog_w: V3::zeros(),
            alpha_b: V3::zeros(),
            k_rotor_up: lag_gain(truth_model.vehicle.rotor.tau_up_s, 1.0 / hz),
            k_rotor_down: lag_gain(truth_model.vehicle.rotor.tau_down_s, 1.0 / hz),
            k_tilt: lag_gain(truth_model.vehicle.tilt.tau_s, 1.0 / hz),
            k_joint: match &arm.kind {
                ArmKind::Delta(d) => lag_gain(d.p.servo_tau_s, 1.0 / hz),
                ArmKind::Stick(_) => 1.0,
            },
            fc: fc::FlightController::default(),
        };
        plant.update_mass();
        let r0 = omav_models::math::v3(&cfg.initial_position_w_m);
        plant.rb.p = r0 + q0 * plant.mass.cog_b;
        plant.settle_on_ground(cfg.plant.ground.stiffness_n_per_m);
        plant.refresh_accelerations(None);
        Ok(plant)
    }

    /// A start with a foot within [`SETTLE_BAND_M`] of the ground is a start standing on the
    /// legs, at rest: the body is moved vertically until the ground's springs carry its weight
    /// (the rotors are still). From the nominal height the run began with a drop and a bounce
    /// on the legs that a vehicle standing on them never makes, and the FT read the arm's
    /// reaction to it as most of a newton at t = 0.
    fn settle_on_ground(&mut self, k_n_per_m: f64) {
        let r = *Quat::from_quaternion(self.rb.q).to_rotation_matrix().matrix();
        let feet: Vec<f64> = self.truth_model.vehicle.geometry.leg_feet_b_m.iter().map(|f| (self.rb.p + r * (omav_models::math::v3(f) - self.mass.cog_b)).z).collect();
        let lowest = feet.iter().cloned().fold(f64::INFINITY, f64::min);
        if feet.is_empty() || lowest.abs() > SETTLE_BAND_M || k_n_per_m <= 0.0 {
            return;
        }
        // Σ k max(0, δ − z_i) = m g, piecewise linear and increasing in the sinking δ: bisect.
        let weight = self.mass.mass_kg * omav_models::math::GRAVITY_MPS2;
        let load = |d: f64| feet.iter().map(|z| k_n_per_m * (d - z).max(0.0)).sum::<f64>();
        let (mut lo, mut hi) = (lowest, lowest + weight / k_n_per_m);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if load(mid) < weight {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        self.rb.p.z -= 0.5 * (lo + hi);
    }

    /// The parameters this plant really has.
    pub fn true_model(&self) -> &TrueModel {
        &self.truth_model
    }

    /// The FT bias now (sensor frame: drawn at power-on, drifting), for tests and evaluation.
    pub fn ft_bias(&self) -> Wrench {
        self.ft_bias
    }

    /// The IMU's biases now (gyro rad/s, accelerometer m/s², IMU frame = body), for tests
    /// and evaluation.
    pub fn imu_biases(&self) -> (V3, V3) {
        (self.gyro_bias, self.accel_bias)
    }

    pub fn time_s(&self) -> f64 {
        self.tick as f64 * self.dt
    }

    pub fn tick(&self) -> u64 {
        self.tick
    }

    pub fn dt_s(&self) -> f64 {
        self.dt
    }

    pub fn arm(&self) -> &Arm {
        &self.arm
    }

    pub fn arm_config(&self) -> &ArmConfig {
        &self.arm_cfg
    }

    /// What the arm's joint encoders read: each joint angle rounded to a count
    /// (`sensors.arm.encoder_counts_per_rev`).
    pub fn joint_encoders_rad(&self) -> [f64; 3] {
        let res = self.sensors.arm.resolution_rad();
        self.arm_cfg.joints_rad.map(|j| (j / res).round() * res)
    }

    fn update_mass(&mut self) {
        let mut mp = mass_properties(&self.truth_model.vehicle, &self.airframe_inertia, &self.arm, &self.arm_cfg);
        mp.cog_b += self.truth_model.cog_offset_b;
        self.inertia_inv = mp.inertia_cog.try_inverse().expect("inertia is positive definite");
        self.mass = mp;
    }

    /// Applies an actuator frame as the flight controller would: rotor speeds are clamped to
    /// [0, max] and tilts to the mechanical range; disarmed stops the rotors. Invalid frames
    /// must be rejected upstream (the bridge validates before sending).
    pub fn set_actuators(&mut self, a: &HwActuators) {
        let (p, q, _, _) = self.body_state();
        self.fc.on_frame(self.time_s(), a.armed != 0, a.fc_mode, omav_models::math::v3(&a.hold_offset_w_m), p, q);
        if self.fc.mode != omav_messages::fc::OFFBOARD {
            return; // the flight controller flies on its own
        }
        let r = &self.truth_model.vehicle.rotor;
        let lim = self.truth_model.vehicle.tilt.limit_rad;
        for i in 0..12 {
            self.rotor_cmd[i] = if a.armed != 0 { a.rotor_speed_radps[i].clamp(0.0, r.max_speed_radps) } else { 0.0 };
        }
        for i in 0..6 {
            self.tilt_cmd[i] = a.tilt_rad[i].clamp(-lim, lim);
        }
    }

    /// A flight-controller command from the companion (hold, land, hand back).
    pub fn fc_command(&mut self, fc_mode: u8, hold_offset_w_m: &[f64; 3]) {
        let (p, q, _, _) = self.body_state();
        self.fc.on_command(fc_mode, omav_models::math::v3(hold_offset_w_m), p, q);
    }

    /// Joint position targets for the delta arm's servos (ignored for the stick).
    pub fn set_arm_joint_targets(&mut self, j: &[f64; 3]) {
        self.joint_targets = *j;
    }

    /// The virtual disturbance d_v of eq. 75 (world force) and a virtual torque τ_v (body)
    /// that the runner feeds into the allocation as −[R_WBᵀ d_v; τ_v] (eq. 76): set here so
    /// the truth can report the −d_v, −τ_v they add as a disturbance. The plant applies
    /// nothing itself: the rotors do (so the truth's actuation contains it too).
    pub fn set_virtual_disturbance(&mut self, d_v_w: &V3, tau_v_b: &V3) {
        self.virtual_force_w = *d_v_w;
        self.virtual_torque_b = *tau_v_b;
    }

    /// Angular acceleration of the body (body frame) at the current state, for evaluation.
    pub fn angular_accel_b(&self) -> V3 {
        self.alpha_b
    }

    /// Body origin position, attitude, world velocity of the origin and body rate.
    pub fn body_state(&self) -> (V3, Quat, V3, V3) {
        let q = Quat::from_quaternion(self.rb.q);
        let c = self.mass.cog_b;
        let r = self.rb.p - q * c;
        let v = self.rb.v + q * self.rb.w.cross(&(-c));
        (r, q, v, self.rb.w)
    }

    /// Advances one tick: actuators and arm servos first, then the rigid body.
    pub fn advance(&mut self) {
        let dt = self.dt;
        // The flight controller's own failsafe; in OFFBOARD (every normal tick) nothing to do.
        if self.fc.active(self.time_s()) {
            let (p, q, v, w) = self.body_state();
            match self.fc.step(self.time_s(), dt, p, q, v, w, self.mass.mass_kg, self.mass.cog_b, &self.mass.inertia_cog) {
                fc::FcOutput::Offboard => {}
                fc::FcOutput::Disarmed => self.rotor_cmd = [0.0; 12],
                fc::FcOutput::Wrench(wr) => {
                    let al = self.airframe.allocate(&wr, &self.tilt_cmd);
                    self.rotor_cmd = al.rotor_speed_radps;
                    self.tilt_cmd = al.tilt_rad;
                }
            }
        }
        for i in 0..12 {
            let k = if self.rotor_cmd[i] > self.rotor[i] { self.k_rotor_up } else { self.k_rotor_down };
            self.rotor[i] += (self.rotor_cmd[i] - self.rotor[i]) * k;
        }
        let t = &self.truth_model.vehicle.tilt;
        for i in 0..6 {
            self.tilt[i] = servo(self.tilt[i], self.tilt_cmd[i], self.k_tilt, t.max_rate_radps, dt);
        }
        if let ArmKind::Delta(d) = &self.arm.kind {
            let mut j = self.joints;
            for k in 0..3 {
                let tgt = self.joint_targets[k].clamp(d.p.joint_min_rad, d.p.joint_max_rad);
                j[k] = servo(j[k], tgt, self.k_joint, d.p.servo_max_rate_radps, dt);
            }
            // A target the arm cannot reach leaves the joints where they were.
            if let Ok(c) = self.arm.config(&j) {
                self.joints = j;
                self.arm_cfg = c;
                self.update_mass();
            }
        }
        self.act = self.airframe.forward_each(&self.rotor, &self.tilt, &self.truth_model.rotor_k_f);
        self.wind.step(dt);
        let t_mid = self.time_s() + dt / 2.0;
        let (wf, wt) = self.wind.wrench(t_mid);
        self.wind_f_w = wf;
        self.wind_t_b = wt;

        let h = dt / self.substeps as f64;
        let before = (self.rb.v, self.rb.w);
        for _ in 0..self.substeps {
            self.rk4(h);
        }
        self.tick += 1;
        self.refresh_accelerations(Some((before, dt)));
        self.check_collisions();
    }

    fn rk4(&mut self, h: f64) {
        let s0 = self.rb;
        let (k1, _) = self.deriv(&s0);
        let (k2, _) = self.deriv(&add(&s0, &k1, h / 2.0));
        let (k3, _) = self.deriv(&add(&s0, &k2, h / 2.0));
        let (k4, _) = self.deriv(&add(&s0, &k3, h));
        let mut s = s0;
        s.p += (k1.dp + k2.dp * 2.0 + k3.dp * 2.0 + k4.dp) * (h / 6.0);
        s.v += (k1.dv + k2.dv * 2.0 + k3.dv * 2.0 + k4.dv) * (h / 6.0);
        s.q += (k1.dq + k2.dq * 2.0 + k3.dq * 2.0 + k4.dq) * (h / 6.0);
        s.w += (k1.dw + k2.dw * 2.0 + k3.dw * 2.0 + k4.dw) * (h / 6.0);
        s.q = s.q.normalize();
        self.rb = s;
    }

    /// World position and velocity of a body-frame point (`r` = R_WB as a matrix: cheaper
    /// than rotating by the quaternion for the several points of every evaluation).
    fn point(&self, s: &Rb, r: &M3, x_b: &V3) -> (V3, V3) {
        let d = x_b - self.mass.cog_b;
        (s.p + r * d, s.v + r * s.w.cross(&d))
    }

    fn deriv(&self, s: &Rb) -> (Deriv, ContactInfo) {
        let r: M3 = *Quat::from_quaternion(s.q).to_rotation_matrix().matrix();
        let rt = r.transpose();
        let c = self.mass.cog_b;
        let m = self.mass.mass_kg;
        let f_act_b = self.act.fixed_rows::<3>(0).into_owned();
        let t_act_b = self.act.fixed_rows::<3>(3).into_owned();
        let mut f_w = r * f_act_b + g_w() * m + self.wind_f_w;
        let mut t_b = t_act_b - c.cross(&f_act_b) + self.wind_t_b;

        let mut info = ContactInfo::default();
        let (tip_w, tip_v) = self.point(s, &r, &self.arm_cfg.tip_b);
        for (i, surf) in self.surfaces.iter().enumerate() {
            let Some(surf) = surf else { continue };
            let cf = surf.contact(&tip_w, &tip_v);
            if cf.touching {
                info.tip_force_w += cf.force_w;
                info.tip_depth = info.tip_depth.max(cf.depth_m);
                info.tip_surface = Some(i);
            }
        }
        f_w += info.tip_force_w;
        t_b += (self.arm_cfg.tip_b - c).cross(&(rt * info.tip_force_w));

        let origin_w = s.p - r * c;
        if let Some(ground) = self.surfaces[0].as_ref().filter(|_| origin_w.z < VEHICLE_RADIUS_M) {
            for foot in &self.truth_model.vehicle.geometry.leg_feet_b_m {
                let fb = omav_models::math::v3(foot);
                let (x, v) = self.point(s, &r, &fb);
                let cf = ground.contact(&x, &v);
                if cf.touching {
                    f_w += cf.force_w;
                    t_b += (fb - c).cross(&(rt * cf.force_w));
                    info.ground_w += cf.force_w;
                }
            }
        }

        let iw = self.mass.inertia_cog * s.w;
        let dw = self.inertia_inv * (t_b - s.w.cross(&iw));
        let dq = s.q * Quaternion::new(0.0, s.w.x, s.w.y, s.w.z) * 0.5;
        (Deriv { dp: s.v, dv: f_w / m, dq, dw }, info)
    }

    /// The accelerations the sensors read and the contact state. After a tick (`over` = the
    /// velocities before it and its length) they are the tick's mean, Δv/Δt and Δω/Δt, as a
    /// sampled accelerometer reports them (its anti-aliasing filter averages over the sample):
    /// the instantaneous derivative at the tick's end is not, and where a stiff term (the
    /// legs' regularised friction on the ground, a time constant near one tick) makes it
    /// alternate from tick to tick it read 60 rad/s² of angular acceleration, and so several
    /// newtons of arm reaction on the FT, for a vehicle standing still.
    fn refresh_accelerations(&mut self, over: Option<((V3, V3), f64)>) {
        let (d, info) = self.deriv(&self.rb);
        match over {
            Some(((v0, w0), dt)) => {
                self.acc_cog_w = (self.rb.v - v0) / dt;
                self.alpha_b = (self.rb.w - w0) / dt;
            }
            None => {
                self.acc_cog_w = d.dv;
                self.alpha_b = d.dw;
            }
        }
        self.last = info;
    }

    fn check_collisions(&mut self) {
        let s = self.rb;
        let r: M3 = *Quat::from_quaternion(s.q).to_rotation_matrix().matrix();
        let g = &self.truth_model.vehicle.geometry;
        let mut hit = false;
        let (origin_w, _) = self.point(&s, &r, &V3::zeros());
        let mut near = [false; MAX_WORKPIECES + 1];
        for (i, surf) in self.surfaces.iter().enumerate() {
            near[i] = surf.as_ref().is_some_and(|sf| sf.sphere_touches(&origin_w, VEHICLE_RADIUS_M));
        }
        if !near.iter().any(|n| *n) {
            self.colliding = false;
            return;
        }
        let check = |x_b: V3, rad: f64, ground_too: bool, this: &Self| {
            let (x, _) = this.point(&s, &r, &x_b);
            for (i, surf) in this.surfaces.iter().enumerate() {
                let Some(surf) = surf.as_ref().filter(|_| near[i]) else { continue };
                if (i > 0 || ground_too) && surf.sphere_touches(&x, rad) {
                    return true;
                }
            }
            false
        };
        for i in 0..6 {
            let n = self.airframe.thrust_axis(i, self.tilt[i]);
            for sgn in [1.0, -1.0] {
                hit |= check(self.airframe.arm_pos_b[i] + n * (sgn * g.rotor_offset_m), g.rotor_radius_m, true, self);
            }
        }
        hit |= check(V3::zeros(), g.body_radius_m, true, self);
        for foot in &g.leg_feet_b_m {
            hit |= check(omav_models::math::v3(foot), FOOT_RADIUS_M, false, self);
        }
        if hit && !self.colliding {
            self.collisions += 1;
        }
        self.colliding = hit;
    }

    fn header(&self, seq: u64, stamp_ns: u64) -> Header {
        let now = self.tick * self.dt_ns;
        Header { seq, stamp_ns, origin_ns: 0, publish_ns: now }
    }

    /// The clock, the truth and every sensor sample due at the current tick.
    pub fn outputs(&mut self) -> Outputs {
        let now_ns = self.tick * self.dt_ns;
        let (r, q, v, w) = self.body_state();
        let rot = q;
        let c = self.mass.cog_b;
        let mut out = Outputs { clock: SimClock { header: self.header(self.tick, now_ns), tick: self.tick, dt_ns: self.dt_ns }, ..Default::default() };

        if self.tick.is_multiple_of(self.ft_period) {
            let p = &self.sensors.ft;
            let d = self.arm_cfg.cog_b - c;
            let a_arm_w = self.acc_cog_w + rot * (self.alpha_b.cross(&d) + w.cross(&w.cross(&d)));
            let g_b = rot.inverse() * g_w();
            let f_tip_b = rot.inverse() * self.last.tip_force_w;
            let ideal = omav_models::ft::ft_ideal(&self.arm, &self.arm_cfg, &g_b, &(rot.inverse() * a_arm_w), &f_tip_b);
            let n = &mut self.n_ft;
            let (fs, ts) = (p.force_sigma_n, p.torque_sigma_nm);
            // The bias drifts (a random walk over the sample's period), then is read.
            let (df, dt) = (p.force_bias_rw_n_sqrt_s * self.ft_period_s.sqrt(), p.torque_bias_rw_nm_sqrt_s * self.ft_period_s.sqrt());
            if df > 0.0 || dt > 0.0 {
                let d = &mut self.n_drift;
                self.ft_bias += Wrench::new(df * d.gauss(), df * d.gauss(), df * d.gauss(), dt * d.gauss(), dt * d.gauss(), dt * d.gauss());
            }
            let noise = Wrench::new(fs * n.gauss(), fs * n.gauss(), fs * n.gauss(), ts * n.gauss(), ts * n.gauss(), ts * n.gauss());
            let (m, sat) = omav_models::ft::ft_measure(&ideal, &self.ft_bias, &noise, p);
            self.seq_ft += 1;
            out.ft = Some(HwFt { header: self.header(self.seq_ft, now_ns), force_s_n: [m[0], m[1], m[2]], torque_s_nm: [m[3], m[4], m[5]], status: 0, saturated: sat as u8 });
        }

        if self.tick.is_multiple_of(self.imu_period) {
            let p = &self.sensors.imu;
            let a_o = self.acc_cog_w + rot * (self.alpha_b.cross(&(-c)) + w.cross(&w.cross(&(-c))));
            let spec = rot.inverse() * (a_o - g_w());
            let (dg, da) = (p.gyro_bias_rw_radps_sqrt_s * self.imu_period_s.sqrt(), p.accel_bias_rw_mps2_sqrt_s * self.imu_period_s.sqrt());
            if dg > 0.0 || da > 0.0 {
                let d = &mut self.n_drift;
                self.gyro_bias += V3::new(d.gauss(), d.gauss(), d.gauss()) * dg;
                self.accel_bias += V3::new(d.gauss(), d.gauss(), d.gauss()) * da;
            }
            let n = &mut self.n_imu;
            let gyro = w + self.gyro_bias + V3::new(n.gauss(), n.gauss(), n.gauss()) * p.gyro_sigma_radps;
            let acc = spec + self.accel_bias + V3::new(n.gauss(), n.gauss(), n.gauss()) * p.accel_sigma_mps2;
            self.seq_imu += 1;
            out.imu = Some(HwImu { header: self.header(self.seq_imu, now_ns), gyro_i_radps: arr3(&gyro), accel_i_mps2: arr3(&acc), fc_mode: self.fc.mode });
        }

        if self.tick.is_multiple_of(self.mocap_period) {
            let p = &self.sensors.mocap;
            let n = &mut self.n_mocap;
            let pos = r + V3::new(n.gauss(), n.gauss(), n.gauss()) * p.position_sigma_m;
            let s = p.attitude_sigma_deg.to_radians();
            let dq = Quat::from_scaled_axis(V3::new(n.gauss(), n.gauss(), n.gauss()) * s);
            let frame = self.tick / self.mocap_period;
            let msg = HwMocap { header: Header { seq: 0, stamp_ns: now_ns, origin_ns: 0, publish_ns: 0 }, frame_number: frame, position_w_m: arr3(&pos), q_wm: quat_to_wxyz(&(q * dq)), tracked: 1 };
            let due = self.tick + self.mocap_latency_ticks;
            if let Some(slot) = self.mocap_queue.iter_mut().find(|s| s.is_none()) {
                *slot = Some((due, msg));
            }
        }
        // Deliver the oldest frame that is due (at most one per tick: the period exceeds one tick).
        let mut best: Option<usize> = None;
        for (i, s) in self.mocap_queue.iter().enumerate() {
            if let Some((due, m)) = s {
                if *due <= self.tick && best.is_none_or(|b| self.mocap_queue[b].unwrap().1.frame_number > m.frame_number) {
                    best = Some(i);
                }
            }
        }
        if let Some(i) = best {
            let (_, mut m) = self.mocap_queue[i].take().unwrap();
            self.seq_mocap += 1;
            m.header.seq = self.seq_mocap;
            m.header.publish_ns = now_ns;
            out.mocap = Some(m);
        }

        let f_tip_b = rot.inverse() * self.last.tip_force_w;
        let m = self.mass.mass_kg;
        self.seq_truth += 1;
        out.truth = SimTruth {
            header: self.header(self.seq_truth, now_ns),
            position_w_m: arr3(&r),
            q_wb: quat_to_wxyz(&q),
            velocity_w_mps: arr3(&v),
            omega_b_radps: arr3(&w),
            accel_w_mps2: arr3(&self.acc_cog_w),
            cog_b_m: arr3(&c),
            tip_w_m: arr3(&(r + q * self.arm_cfg.tip_b)),
            actuation_force_b_n: [self.act[0], self.act[1], self.act[2]],
            actuation_torque_b_nm: [self.act[3], self.act[4], self.act[5]],
            contact_force_b_n: arr3(&f_tip_b),
            disturbance_force_w_n: arr3(&(self.wind_f_w - self.virtual_force_w)),
            disturbance_torque_b_nm: arr3(&(self.wind_t_b - self.virtual_torque_b)),
            virtual_force_w_n: arr3(&(-self.virtual_force_w)),
            gravity_force_w_n: arr3(&(g_w() * m)),
            ground_force_w_n: arr3(&self.last.ground_w),
            in_contact: self.last.tip_surface.is_some_and(|s| s > 0) as u8,
            contact_surface: self.last.tip_surface.map(|s| s as u8).unwrap_or(255),
            penetration_m: self.last.tip_depth,
            collisions: self.collisions,
        };
        out
    }

    /// Angular momentum about the COG (world frame) and rotational kinetic energy, for tests.
    pub fn rotational_invariants(&self) -> (V3, f64) {
        let q = Quat::from_quaternion(self.rb.q);
        let iw = self.mass.inertia_cog * self.rb.w;
        (q * iw, 0.5 * self.rb.w.dot(&iw))
    }

    pub fn mass_properties(&self) -> &MassProperties {
        &self.mass
    }

    /// Sets the rigid-body state directly (tests of the dynamics against closed forms).
    pub fn set_state(&mut self, cog_w: V3, v_w: V3, q: Quat, w_b: V3) {
        self.rb = Rb { p: cog_w, v: v_w, q: *q.quaternion(), w: w_b };
        self.refresh_accelerations(None);
    }

    pub fn cog_state(&self) -> (V3, V3) {
        (self.rb.p, self.rb.v)
    }
}

fn add(s: &Rb, d: &Deriv, h: f64) -> Rb {
    Rb { p: s.p + d.dp * h, v: s.v + d.dv * h, q: s.q + d.dq * h, w: s.w + d.dw * h }
}

/// The exact per-step gain of a first-order lag with time constant `tau`.
fn lag_gain(tau: f64, dt: f64) -> f64 {
    1.0 - (-dt / tau).exp()
}

/// A first-order position servo (per-step gain `k`) with a rate limit, one step of `dt`.
fn servo(x: f64, target: f64, k: f64, max_rate: f64, dt: f64) -> f64 {
    let step = (target - x) * k;
    x + step.clamp(-max_rate * dt, max_rate * dt)
}

/// Draws the plant's true parameters for the seed (uniform within the mismatch ranges).
fn draw_mismatch(cfg: &PlantConfig) -> TrueModel {
    let mut v = cfg.vehicle.clone();
    let mut k_f = v.rotor.k_f;
    let mut cog = V3::zeros();
    if cfg.mismatch {
        let m = &cfg.plant.mismatch;
        let mut n = Noise::new(cfg.seed, Stream::Mismatch);
        let s = 1.0 + n.symmetric(m.mass_frac);
        v.body.core_mass_kg *= s;
        v.body.tilt_unit_mass_kg *= s;
        v.body.rotor_mass_kg *= s;
        for i in 0..3 {
            v.body.inertia_kg_m2[i] *= 1.0 + n.symmetric(m.inertia_frac);
        }
        k_f *= 1.0 + n.symmetric(m.k_f_frac);
        // Uniform in the ball: rejection from the cube.
        loop {
            let c = V3::new(n.symmetric(1.0), n.symmetric(1.0), n.symmetric(1.0));
            if c.norm() <= 1.0 {
                cog = c * m.cog_offset_max_m;
                break;
            }
        }
    }
    v.rotor.k_f = k_f;
    // Drawn after the others, from their own stream, so that a seed's mass, thrust constant,
    // inertia and COG are what they were before the spread was modelled.
    let mut rotor_k_f = [k_f; 12];
    if cfg.mismatch {
        let mut n = Noise::new(cfg.seed, Stream::RotorSpread);
        for k in rotor_k_f.iter_mut() {
            *k *= 1.0 + n.symmetric(cfg.plant.mismatch.rotor_k_f_spread_frac);
        }
    }
    TrueModel { vehicle: v, k_f, rotor_k_f, cog_offset_b: cog }
}

#[cfg(test)]
mod tests;
