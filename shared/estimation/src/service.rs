//! The estimator service's core: buffers the sensor messages of a control period, then at the
//! control tick predicts, applies them in stamp order, runs the momentum observers on the same
//! data, and returns `estimate/state`. Pure: the EKF service and `omav experiment` both call
//! it; nothing here does IO or allocates after construction.

use crate::contact_point::ContactLocator;
use crate::ekf::{Ekf, EkfModel, EkfNoise, UpdateRejection};
use crate::ft_comp::FtCompensator;
use crate::momentum::MomentumObserver;
use crate::VelocitySource;
use omav_messages::{contact_point, EstimateState, Header, SensorsFt, SensorsImu, SensorsMocap, Validate};
use omav_models::math::{arr3, quat_from_wxyz, quat_to_wxyz, v3, V3};
use omav_models::Wrench;

/// Sensor messages one control period may bring (1 kHz FT + 500 Hz IMU + 100 Hz mocap at a
/// 200 Hz control rate is 8; the margin covers jitter in real time). More are counted as
/// overflow and not used.
pub const PENDING: usize = 64;
/// Momentum observers run side by side (the default gain and a sweep).
pub const MAX_OBSERVERS: usize = 8;

/// One momentum observer run beside the EKF: its gain and where it reads the velocity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObserverSpec {
    /// K_I (1/s), the same on all six axes.
    pub gain_per_s: f64,
    pub velocity: VelocitySource,
}

/// Thrust calibration runs only while |f̂_i| (N), |v̂| (m/s) and |ω̂| (rad/s) stay below these.
pub const CAL_MAX_FORCE_N: f64 = 0.5;
pub const CAL_MAX_SPEED_MPS: f64 = 0.1;
pub const CAL_MAX_RATE_RADPS: f64 = 0.2;
/// ... and only once the vehicle has climbed this far above where the filter started (m): on
/// the legs, with the thrust still below the weight, the ground's reaction is booked as f̂_d
/// and would be taken for a thrust error (a slow take-off found this).
pub const CAL_MIN_CLIMB_M: f64 = 0.2;
/// A thrust error beyond ±30 % is a fault, not a calibration: it is left alone.
pub const CAL_MAX_ERROR: f64 = 0.3;
/// A sensor is lost when its newest sample is older than this at a control tick (ns), in
/// the set's time (in simulation a stalled plant stalls the clock too: no false loss). The FT
/// sensor's loss releases the contact, so its bound is tight: 8 periods of the 1 kHz FT, so
/// that with the 5 ms control tick and the controller's step the hold is in effect within
/// 20 ms of the last sample (on the rig the FT stream's longest gap was 3.1 ms).
pub const FT_TIMEOUT_NS: u64 = 8_000_000;
/// 10 periods of the 500 Hz IMU (its loss only degrades: the task goes on).
pub const IMU_TIMEOUT_NS: u64 = 20_000_000;
/// Motion capture's stream is lost when its newest frame's capture is older than its latency
/// plus this many periods at a control tick: one frame late by up to a period, or one lost,
/// must not back the tool off a surface (on the rig at 100 Hz the longest gap was 10.9 ms,
/// and before the clock's timer two past 20 ms were seen in one run). The stop is then seen
/// within two periods of the last frame: a 20 ms failsafe on a Motive stop needs Motive at
/// 200 Hz or more (at 100 Hz it would need 1.5 periods, which the stream's jitter trips).
pub const MOCAP_TIMEOUT_PERIODS: f64 = 2.0;
/// [`mocap_timeout_ns`] at DESIGN.md's 100 Hz and 5 ms (the estimator's until told the
/// stream's rate).
pub const MOCAP_TIMEOUT_NS: u64 = 25_000_000;

/// The mocap stream's timeout (ns) for its rate and its capture-to-receipt latency.
pub fn mocap_timeout_ns(rate_hz: f64, latency_s: f64) -> u64 {
    ((latency_s + MOCAP_TIMEOUT_PERIODS / rate_hz) * 1e9).round() as u64
}
/// The covariance is multiplied by this when a sensor is lost: what it kept in check is now
/// trusted less (the prediction then grows it further).
pub const LOSS_INFLATION: f64 = 4.0;

/// What a flight's start calibrates and a restarted estimator must not redo in the air: the
/// thrust scale (needs a quiet climb) and the FT bias (needs no contact).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Calibration {
    pub thrust_scale: f64,
    pub ft_bias: [f64; 6],
}

#[derive(Debug, Clone, Copy, Default)]
struct ThrustCal {
    /// Height at which the filter started (the take-off spot).
    z0: Option<f64>,
    proj: f64,
    mag: f64,
    t: f64,
    done: bool,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Meas {
    Ft(SensorsFt),
    Imu(SensorsImu),
    Mocap(SensorsMocap),
}

impl Meas {
    fn stamp(&self) -> u64 {
        match self {
            Meas::Ft(m) => m.header.stamp_ns,
            Meas::Imu(m) => m.header.stamp_ns,
            Meas::Mocap(m) => m.header.stamp_ns,
        }
    }
    fn origin(&self) -> u64 {
        match self {
            Meas::Ft(m) => m.header.origin_ns,
            Meas::Imu(m) => m.header.origin_ns,
            Meas::Mocap(m) => m.header.origin_ns,
        }
    }
}

/// Counters beyond the EKF's own.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CoreStats {
    /// Messages that failed validation on arrival.
    pub invalid: u64,
    /// Messages that found the pending queue full.
    pub overflow: u64,
    /// FT samples used for the tare.
    pub tare_samples: u64,
}

pub struct Estimator {
    pub ekf: Option<Ekf>,
    model: EkfModel,
    noise: EkfNoise,
    pub comp: FtCompensator,
    pub observers: [Option<MomentumObserver>; MAX_OBSERVERS],
    /// Where each observer reads its velocity from.
    observer_velocity: [VelocitySource; MAX_OBSERVERS],
    pending: [Option<Meas>; PENDING],
    /// The input the models use (the command through the nominal lag) and the command.
    u: Wrench,
    u_cmd: Wrench,
    input_lag_s: f64,
    thrust_scale: f64,
    cal_s: f64,
    cal: ThrustCal,
    spec_b: V3,
    gyro_b: V3,
    have_imu: bool,
    last_mocap: Option<SensorsMocap>,
    last_t_ns: Option<u64>,
    seq: u64,
    pub stats: CoreStats,
    /// The last FT wrench after compensation (what the EKF and the observers used).
    pub last_ft_compensated: Option<Wrench>,
    /// Where the tool touches, from the compensated wrench (issue 18 §1).
    pub locator: ContactLocator,
    last_ft_ns: Option<u64>,
    /// Newest stamp seen per sensor (FT, IMU, mocap), for loss detection.
    newest_ns: [Option<u64>; 3],
    /// [`lost`](omav_messages::lost) bits of the sensors lost now.
    pub sensors_lost: u32,
    /// The flight controller's mode from the newest IMU sample.
    fc_mode: u8,
    /// The mocap stream's timeout ([`mocap_timeout_ns`]).
    mocap_timeout_ns: u64,
    /// The controller flies free of contact (its phase with the newest command): the FT
    /// re-tare's condition.
    free_of_contact: bool,
    /// The FT bias's drift (N, N m per √s): with the time since the last (re-)tare
    /// ([`FtCompensator::since_tare_s`]), the bias's uncertainty, which the contact locator
    /// allows for.
    ft_bias_rw: (f64, f64),
}

/// The FT compensation's set-up: the start-up tare and the re-tare windows (samples; 0 for
/// no re-tare), and the sensor's bias drift (N, N m per √s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FtSetup {
    pub tare_samples: u32,
    pub retare_samples: u32,
    pub bias_rw: (f64, f64),
}

impl Estimator {
    /// `observers` are the momentum observers run beside the EKF (at most
    /// [`MAX_OBSERVERS`]): the first is the one published.
    #[allow(clippy::too_many_arguments)]
    pub fn new(model: EkfModel, noise: EkfNoise, input_lag_s: f64, thrust_calibration_s: f64, arm_mass_kg: f64, arm_cog_b: V3, ft: FtSetup, observers_spec: &[ObserverSpec]) -> Self {
        let mut observers: [Option<MomentumObserver>; MAX_OBSERVERS] = Default::default();
        let mut observer_velocity = [VelocitySource::Ekf; MAX_OBSERVERS];
        for ((o, v), spec) in observers.iter_mut().zip(observer_velocity.iter_mut()).zip(observers_spec.iter()) {
            *o = Some(MomentumObserver::new(spec.gain_per_s, model.mass_kg, model.inertia, model.cog_b));
            *v = spec.velocity;
        }
        Self {
            ekf: None,
            comp: FtCompensator::new(arm_mass_kg, arm_cog_b, model.ft_pos_b, ft.tare_samples, ft.retare_samples),
            ft_bias_rw: ft.bias_rw,
            model,
            noise,
            observers,
            observer_velocity,
            pending: [None; PENDING],
            u: Wrench::zeros(),
            u_cmd: Wrench::zeros(),
            input_lag_s,
            thrust_scale: 1.0,
            cal_s: thrust_calibration_s,
            cal: ThrustCal::default(),
            spec_b: V3::new(0.0, 0.0, omav_models::math::GRAVITY_MPS2),
            gyro_b: V3::zeros(),
            have_imu: false,
            last_mocap: None,
            last_t_ns: None,
            seq: 0,
            stats: CoreStats::default(),
            last_ft_compensated: None,
            locator: ContactLocator::default(),
            last_ft_ns: None,
            newest_ns: [None; 3],
            sensors_lost: 0,
            fc_mode: omav_messages::fc::OFFBOARD,
            mocap_timeout_ns: MOCAP_TIMEOUT_NS,
            free_of_contact: false,
        }
    }

    /// The estimator for a mocap stream of this rate (Hz) and latency (s): its loss is
    /// declared [`mocap_timeout_ns`] after the newest frame's capture.
    pub fn with_mocap_stream(mut self, rate_hz: f64, latency_s: f64) -> Self {
        self.mocap_timeout_ns = mocap_timeout_ns(rate_hz, latency_s);
        self
    }

    /// The calibration, once both the tare and the thrust calibration are done.
    pub fn calibration(&self) -> Option<Calibration> {
        let b = self.comp.bias?;
        self.cal.done.then(|| Calibration { thrust_scale: self.thrust_scale, ft_bias: [b[0], b[1], b[2], b[3], b[4], b[5]] })
    }

    /// A restarted estimator takes the flight's calibration instead of redoing it (in the air
    /// and perhaps in contact, neither can be redone).
    pub fn restore(&mut self, c: &Calibration) {
        let b = c.ft_bias;
        self.comp.bias = Some(Wrench::new(b[0], b[1], b[2], b[3], b[4], b[5]));
        self.thrust_scale = c.thrust_scale;
        self.cal.done = true;
    }

    /// The arm moved (a delta's joints, from their encoders): the tool lever of eq. 49/60, the
    /// arm's COG for the FT compensation, and the whole vehicle's COG, mass and inertia for the
    /// process model and the observers. The EKF's state is kept: only the model changes.
    pub fn set_arm(&mut self, tip_b: V3, arm_cog_b: V3, mass_kg: f64, inertia_cog: omav_models::math::M3, cog_b: V3) {
        self.model.tip_b = tip_b;
        self.model.mass_kg = mass_kg;
        self.model.inertia = inertia_cog;
        self.model.cog_b = cog_b;
        self.comp.set_arm_cog(arm_cog_b);
        if !self.cal.done {
            // A moving arm is not a quiet hover: its reaction would be booked as thrust error.
            self.cal = ThrustCal { z0: self.cal.z0, ..ThrustCal::default() };
        }
        if let Some(e) = self.ekf.as_mut() {
            e.model = self.model;
        }
        for o in self.observers.iter_mut().flatten() {
            o.set_model(mass_kg, inertia_cog, cog_b);
        }
    }

    /// Queues a sensor message for the next step; an invalid one is counted and dropped here.
    pub fn push(&mut self, m: Meas) {
        let ok = match &m {
            Meas::Ft(x) => x.validate().is_ok(),
            Meas::Imu(x) => x.validate().is_ok(),
            Meas::Mocap(x) => x.validate().is_ok(),
        };
        if !ok {
            self.stats.invalid += 1;
            return;
        }
        let (i, st) = match &m {
            Meas::Ft(x) => (0, x.header.stamp_ns),
            Meas::Imu(x) => (1, x.header.stamp_ns),
            Meas::Mocap(x) => (2, x.header.stamp_ns),
        };
        self.newest_ns[i] = Some(self.newest_ns[i].map_or(st, |n| n.max(st)));
        match self.pending.iter_mut().find(|p| p.is_none()) {
            Some(slot) => *slot = Some(m),
            None => self.stats.overflow += 1,
        }
    }

    /// The wrench commanded for the coming period (the EKF's input, eq. 39/47): the
    /// controller's output without any virtual disturbance.
    pub fn set_input(&mut self, u: &Wrench) {
        self.u_cmd = *u;
    }

    /// Whether the controller flies free of contact now (no force commanded, none felt: its
    /// phase `Free`); only then does the FT bias re-tare (shared/estimation/src/ft_comp.rs).
    pub fn set_free_of_contact(&mut self, free: bool) {
        self.free_of_contact = free;
    }

    /// The input wrench the models used over the last period: the lagged command, scaled by
    /// the thrust calibration.
    pub fn input(&self) -> Wrench {
        self.u * self.thrust_scale
    }

    /// The calibrated thrust scale (1 until the calibration has run).
    pub fn thrust_scale(&self) -> f64 {
        self.thrust_scale
    }

    /// Thrust calibration (PX4 estimates its hover thrust the same way): after take-off, in a
    /// quiet hover free of contact, the part of f̂_d along the thrust is the thrust-constant
    /// error times the thrust. Averaged over `cal_s`, it gives a scale for the commanded
    /// wrench, and f̂_d is relieved of it. Once per flight. It relies on the paper's
    /// initialisation assumption (no disturbance then): a steady wind along the thrust during
    /// the calibration would be booked as thrust error.
    fn calibrate_thrust(&mut self, dt: f64) {
        let (Some(e), false) = (&mut self.ekf, self.cal.done || self.cal_s <= 0.0) else { return };
        let uf = V3::new(self.u[0], self.u[1], self.u[2]);
        let fw = e.x.q * uf;
        let climbed = self.cal.z0.is_some_and(|z0| e.x.r.z > z0 + CAL_MIN_CLIMB_M);
        let airborne = climbed && uf.norm() > 0.5 * self.model.mass_kg * omav_models::math::GRAVITY_MPS2;
        let quiet = e.x.f_i.norm() < CAL_MAX_FORCE_N && e.x.v.norm() < CAL_MAX_SPEED_MPS && e.x.w.norm() < CAL_MAX_RATE_RADPS;
        if !(airborne && quiet) {
            self.cal = ThrustCal { z0: self.cal.z0, ..ThrustCal::default() };
            return;
        }
        let n = fw.normalize();
        self.cal.proj += e.x.f_d.dot(&n) * dt;
        self.cal.mag += uf.norm() * dt;
        self.cal.t += dt;
        if self.cal.t >= self.cal_s {
            let k = self.cal.proj / self.cal.mag;
            if k.abs() <= CAL_MAX_ERROR {
                self.thrust_scale = 1.0 + k;
                e.x.f_d -= fw * k;
                for p in e.history_mut() {
                    p.f_d -= fw * k;
                }
            }
            self.cal.done = true;
        }
    }

    /// Advances the nominal actuator lag on the commanded wrench by `dt`: the wrench the
    /// rotors really produce follows the command with the rotors' lag (12.5–25 ms), which the
    /// paper's model (instantaneous wrench) books as disturbance. `input_lag_s` = 0 turns it
    /// off. Both the EKF and the momentum observers get this same input.
    fn advance_input(&mut self, dt: f64) {
        if self.input_lag_s <= 0.0 || dt <= 0.0 {
            self.u = self.u_cmd;
        } else {
            let a = 1.0 - (-dt / self.input_lag_s).exp();
            self.u += (self.u_cmd - self.u) * a;
        }
    }

    fn apply(&mut self, m: &Meas) {
        let u = self.input();
        match m {
            Meas::Imu(x) => {
                self.fc_mode = x.fc_mode;
                self.spec_b = v3(&x.accel_b_mps2);
                self.gyro_b = v3(&x.omega_b_radps);
                self.have_imu = true;
                if let Some(e) = &mut self.ekf {
                    let _ = e.update_gyro(x.header.stamp_ns, &self.gyro_b, &u);
                    if e.noise.accel_mps2 > 0.0 {
                        let _ = e.update_accel(x.header.stamp_ns, &self.spec_b, &u);
                    }
                }
            }
            Meas::Mocap(x) => {
                self.last_mocap = Some(*x);
                if let Some(e) = &mut self.ekf {
                    let _ = e.update_pose(x.header.stamp_ns, &v3(&x.position_w_m), &quat_from_wxyz(&x.q_wb), &u);
                    let _ = e.update_velocity(x.header.stamp_ns, &v3(&x.velocity_w_mps), &u);
                }
            }
            Meas::Ft(x) => {
                if !self.have_imu {
                    return; // compensation needs the specific force: wait for the IMU
                }
                let raw = Wrench::new(x.force_b_n[0], x.force_b_n[1], x.force_b_n[2], x.torque_b_nm[0], x.torque_b_nm[1], x.torque_b_nm[2]);
                // The arm is compensated with the IMU's raw readings, not less the filter's bias
                // estimates: the accelerometer's bias is constant in the body frame, so the
                // tare took up the arm's share of it (m_a b_a) for good, and subtracting the
                // estimate as it converges (in contact too) would put that share back.
                let dt = self.last_ft_ns.map_or(0.0, |t| x.header.stamp_ns.saturating_sub(t) as f64 * 1e-9).min(0.1);
                self.last_ft_ns = Some(x.header.stamp_ns);
                let (z, taring) = self.comp.compensate(&raw, &self.spec_b, &self.gyro_b, self.free_of_contact, dt);
                self.stats.tare_samples += taring as u64;
                self.last_ft_compensated = Some(z);
                if !taring && x.saturated == 0 {
                    let t = self.comp.since_tare_s().sqrt();
                    let bias_sigma = (self.ft_bias_rw.0 * t, self.ft_bias_rw.1 * t);
                    self.locator.feed(&z, dt, &self.model.ft_pos_b, &self.model.tip_b, self.noise.ft_force_n, self.noise.ft_torque_nm, bias_sigma);
                }
                if x.saturated == 0 {
                    if let Some(e) = &mut self.ekf {
                        let _: Result<f64, UpdateRejection> = e.update_ft(x.header.stamp_ns, &z, &u);
                    }
                }
            }
        }
    }

    /// One control tick at `t_ns`: predict, apply the queued messages in stamp order, step
    /// the observers. None until the first mocap frame has initialised the filter.
    pub fn step(&mut self, t_ns: u64) -> Option<EstimateState> {
        // Insertion sort by stamp on the fixed queue (at most a few dozen entries).
        let mut n = 0;
        for i in 0..PENDING {
            if let Some(m) = self.pending[i].take() {
                self.pending[n] = Some(m);
                n += 1;
            }
        }
        for i in 1..n {
            let mut j = i;
            while j > 0 && self.pending[j - 1].unwrap().stamp() > self.pending[j].unwrap().stamp() {
                self.pending.swap(j - 1, j);
                j -= 1;
            }
        }
        // The estimate's origin: the newest sample it includes (end-to-end latency is measured
        // from there to the actuator frame the estimate leads to); 0 on a tick that only
        // predicted (no sample came: nothing to time, and the tick's simulated stamp is no
        // monotonic origin).
        let mut origin = 0u64;
        if self.ekf.is_none() {
            // Initialise from the newest mocap frame and the gyro, at the frame's stamp.
            let init = (0..n).rev().find_map(|i| match self.pending[i] {
                Some(Meas::Mocap(m)) => Some(m),
                _ => None,
            });
            if let Some(m) = init {
                let mut e = Ekf::new(m.header.stamp_ns, v3(&m.position_w_m), quat_from_wxyz(&m.q_wb), self.gyro_b, self.model, self.noise.clone());
                // f_i starts from the compensated FT, not from zero (a restart in contact).
                // f_d starts from zero: on the legs the accelerometer feels their support,
                // which is a reaction to the command, not a disturbance; started there, its
                // rejection (eq. 37) took the thrust away and pinned the vehicle to the ground.
                if let Some(z) = self.last_ft_compensated {
                    e.x.f_i = V3::new(z[0], z[1], z[2]);
                }
                self.ekf = Some(e);
                self.cal.z0 = Some(m.position_w_m[2]);
            }
        }
        let dt = self.last_t_ns.map(|t| (t_ns.saturating_sub(t)) as f64 * 1e-9).unwrap_or(0.0);
        self.last_t_ns = Some(t_ns);
        // The input over the period just ended: the lag state at its end (one step, exact for
        // the held command).
        self.advance_input(dt);
        if let Some(e) = &mut self.ekf {
            let u = self.u * self.thrust_scale;
            e.predict(t_ns, &u);
        }
        for i in 0..n {
            let m = self.pending[i].take().unwrap();
            origin = origin.max(m.origin());
            self.apply(&m);
        }

        if self.last_ft_compensated.is_none() {
            // No FT sample yet (the EtherCAT link comes up after the filter starts): f_i stays
            // at its prior until one comes (at rest before, the legs' support became ≈ 17 N
            // of f̂_i in the first 20 ms of a run over the wire).
            if let Some(e) = &mut self.ekf {
                e.hold_interaction_prior();
            }
        }
        self.calibrate_thrust(dt);
        self.watch_sensors(t_ns);
        let u = self.input();
        if let (Some(mc), true) = (self.last_mocap, dt > 0.0) {
            let z = self.last_ft_compensated.unwrap_or_default();
            let f_i = V3::new(z[0], z[1], z[2]);
            // The FT torque is about the sensor: move it to the COG.
            let tau_i = V3::new(z[3], z[4], z[5]) + (self.model.ft_pos_b - self.model.cog_b).cross(&f_i);
            let q = quat_from_wxyz(&mc.q_wb);
            let mocap = (v3(&mc.velocity_w_mps), self.gyro_b, q);
            // Before the filter is initialised, an observer on its velocity waits (its
            // momentum's start is taken at its first step).
            let filtered = self.ekf.as_ref().map(|e| (e.x.v, e.x.w, e.x.q));
            for (o, src) in self.observers.iter_mut().zip(self.observer_velocity.iter()) {
                let (Some(o), Some((v, w, q))) = (o, if *src == VelocitySource::Mocap { Some(mocap) } else { filtered }) else { continue };
                o.step(dt, &v, &w, &q, &u, &f_i, &tau_i);
            }
        }

        let e = self.ekf.as_ref()?;
        self.seq += 1;
        let x = &e.x;
        // The message carries the paper's 21 states' variances (its layout is fixed); the IMU
        // biases stay inside the estimator.
        let mut cov = [0.0; omav_messages::N_COV];
        for (i, c) in cov.iter_mut().enumerate() {
            *c = e.p[(i, i)];
        }
        let (mf, mt) = self.observers[0].as_ref().map(|o| (o.force_w, o.torque_b)).unwrap_or((V3::zeros(), V3::zeros()));
        Some(EstimateState {
            header: Header { seq: self.seq, stamp_ns: t_ns, origin_ns: origin, publish_ns: t_ns },
            position_w_m: arr3(&x.r),
            q_wb: quat_to_wxyz(&x.q),
            velocity_w_mps: arr3(&x.v),
            omega_b_radps: arr3(&x.w),
            force_i_b_n: arr3(&x.f_i),
            force_d_w_n: arr3(&x.f_d),
            torque_d_b_nm: arr3(&x.tau_d),
            cov_diag: cov,
            momentum_force_w_n: arr3(&mf),
            momentum_torque_b_nm: arr3(&mt),
            rejected: (e.stats.rejected() + self.stats.invalid + self.stats.overflow) as u32,
            thrust_scale: self.thrust_scale,
            sensors_lost: self.sensors_lost,
            fc_mode: self.fc_mode,
            contact_point_state: match self.locator.point {
                None => contact_point::NONE,
                Some(_) if self.locator.off_tip => contact_point::OFF_TIP,
                Some(_) => contact_point::ON_TOOL,
            },
            off_tip_contacts: self.locator.off_tip_count as u32,
            contact_point_b_m: self.locator.point.map_or([0.0; 3], |p| arr3(&p.point_b.map(|v| v.clamp(-2.0, 2.0)))),
            contact_point_sigma_m: self.locator.point.map_or(0.0, |p| p.sigma_m.min(2.0)),
        })
    }

    /// Marks the sensors whose newest sample is older than their timeout (only once one has
    /// been seen) and inflates the covariance at each new loss.
    fn watch_sensors(&mut self, t_ns: u64) {
        use omav_messages::lost;
        let mut now = 0;
        for (i, (bit, timeout)) in [(lost::FT, FT_TIMEOUT_NS), (lost::IMU, IMU_TIMEOUT_NS), (lost::MOCAP, self.mocap_timeout_ns)].into_iter().enumerate() {
            if self.newest_ns[i].is_some_and(|n| t_ns > n + timeout) {
                now |= bit;
            }
        }
        if now & !self.sensors_lost != 0 {
            if let Some(e) = self.ekf.as_mut() {
                e.inflate(LOSS_INFLATION);
            }
        }
        self.sensors_lost = now;
    }
}
