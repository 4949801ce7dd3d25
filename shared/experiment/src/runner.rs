//! The lockstep, in-process run: plant tick k → drivers → (reference, controller,
//! allocation at the control rate) → actuator frame for tick k → plant steps. No threads and
//! no wall clock in the loop, so a seed gives the same figures on every machine; the wall
//! clock is read only around the loop, for the real-time factor.

use crate::eval::{self, Step};
use crate::flight;
use crate::scenario::Resolved;
use omav_drivers::{FtDriver, ImuDriver, MocapDriver};
use omav_estimation::ekf::State as EkfState;
use omav_estimation::{EkfModel, Meas, ObserverSpec};
use omav_flight::SLIDE_SPEED_MPS;
use omav_log::{LogError, McapLog};
use omav_messages::topics as t;
use omav_messages::*;
use omav_models::math::{arr3, g_w, quat_from_wxyz, v3, Quat, V3};
use omav_models::{Arm, Wrench};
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
    /// Actuator frames the bridge refused to send (non-finite or out of range).
    pub actuator_rejections: u64,
    /// Control steps whose tool target the arm's inverse kinematics refused (the joints then
    /// hold their last targets).
    pub arm_rejections: u64,
    /// The plant's drawn mismatch, for the record.
    pub true_mass_kg: f64,
    pub true_k_f_ratio: f64,
    /// The estimator's in-flight thrust calibration (1 = never ran or no error found).
    pub thrust_scale: f64,
    /// Force tracking while a force is commanded, from the first contact on: RMS and largest
    /// error of the true normal push against the reference (N), and the contact losses.
    pub force_rmse_n: f64,
    /// Tool-tip error (m) while the arm moves the tool: the true tip against the planned one
    /// (reference pose ∘ tool target), in the workpiece's plane when pushing (the force loop
    /// owns the normal). NaN (absent from the JSON) when no segment moves the arm.
    pub ee_position_rmse_m: f64,
    pub force_error_max_n: f64,
    pub contact_losses: u32,
    /// Standard deviation (N) of the true normal push over the steady slides: control steps in
    /// contact while the reference slides along the surface (faster than the controller's
    /// `SLIDE_SPEED_MPS`) at a constant force level. The spread about its own mean: a limit
    /// cycle shows here, an offset does not. NaN (absent from the JSON) when nothing slides.
    pub force_ripple_std_n: f64,
    /// Largest |f̂_i| (N) the estimator reported before the tool first touched anything: what
    /// it books as interaction force while there is none. NaN when no estimate came first.
    pub fi_at_rest_max_n: f64,
    /// RMS distance (m) between the estimated contact point (omav_estimation::contact_point,
    /// from the FT's line of action) and the true tool tip, over the control steps in contact
    /// with at least 1 N of true contact force (the plant touches with the tip only). NaN when
    /// nothing touched.
    pub contact_point_error_rms_m: f64,
    /// Contacts the estimator flagged off the tool's tip (debounced, counted at each start).
    pub off_tip_contacts: u32,
    /// The IMU biases the EKF estimates against the plant's (issue 15 point 4): RMS error over
    /// the run after [`NEES_WARMUP_S`] (rad/s, m/s²); NaN without an estimate.
    pub gyro_bias_error_rms_radps: f64,
    pub accel_bias_error_rms_mps2: f64,
    /// The counts only the in-process run holds (the estimator's re-tares beside the plant's
    /// true biases, the controller's own counts): None (absent from the JSON) from `omav up`.
    pub in_process: Option<InProcessCounts>,
    /// The FT force bias left at the end: the compensator's against what a compensated
    /// reading shows with nothing touching (the plant's drifted bias plus the arm's share of
    /// the accelerometer's, m_a b_a), |b̂ − b| (N; the sensor and body axes are parallel on
    /// both arms).
    pub ft_bias_error_end_n: f64,
    /// Per hold (consecutive waypoints with the same force): the level and, over the hold's
    /// second half, the mean true push, its mean relative error and the contact losses.
    pub force_levels: Vec<ForceLevel>,
    /// Mean NEES of the EKF's 27-D error state against the model-equivalent truth, after
    /// [`NEES_WARMUP_S`] (consistent: ≈ 27).
    pub ekf_nees_mean: f64,
    /// Estimator figures, for scenarios with an `[evaluation]` table.
    pub estimation: Option<EstimationReport>,
}

/// What only the in-process run counts ([`Report::in_process`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct InProcessCounts {
    /// The FT re-tare out of contact: windows taken, windows refused.
    pub ft_retares: u64,
    pub ft_retares_refused: u64,
    /// Touches in free flight that the controller's force guard stopped at (a surface nearer
    /// than planned, omav_control's `early_standoff_m`).
    pub early_touches: u32,
    /// Pushes whose surface the guarded approach's creep did not find within its bound.
    pub surfaces_not_found: u32,
}

#[derive(Debug, Clone, PartialEq, Default)]
/// One force hold of a scenario and how it went.
pub struct ForceLevel {
    pub level_n: f64,
    pub window_s: [f64; 2],
    pub mean_push_n: f64,
    pub mean_relative_error: f64,
    pub contact_losses: u32,
    samples: u64,
}

impl ForceLevel {
    /// Control steps in contact that the figures were taken over.
    pub fn samples_used(&self) -> u64 {
        self.samples
    }
}

/// The EKF against the momentum observer on the same data (scenario `[evaluation]`).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct EstimationReport {
    pub ekf: eval::Figures,
    pub ekf_torque_settle_s: f64,
    /// The spread of the model-equivalent true f_d itself over the quiet window (the noise
    /// figure's definition against zero): how much real variation an estimate must follow
    /// there, which the error's noise does not count.
    pub truth_equivalent_noise_std_n: f64,
    /// Mean NEES of the 27-dimensional error state (consistent: ≈ 27), after the warm-up.
    pub nees_mean: f64,
    /// Mean normalised innovation squared per degree of freedom (consistent: ≈ 1).
    pub nis_mean: f64,
    pub ekf_rejected: u64,
    /// The published observer (default gain) first, then the sweep, then those on the mocap
    /// velocity, each (its gain and input, figures).
    pub momentum: Vec<(ObserverSpec, eval::Figures)>,
    pub momentum_torque_settle_s: f64,
    /// `[estimator] compare_ekf`: the second filter's parameter file, its figures and its
    /// torque settle time, on the same data, out of the loop.
    pub compare_ekf: Option<(String, eval::Figures, f64)>,
}

fn figures_json(f: &eval::Figures) -> serde_json::Value {
    serde_json::json!({
        "disturbance_settle_s": f.settle_s,
        "disturbance_rise_s": f.rise_s,
        "disturbance_noise_std_n": f.noise_std,
        "contact_leak_ratio": f.leak_ratio,
        "contact_leak_ratio_physical": f.leak_ratio_physical,
    })
}

impl Report {
    /// The JSON object `omav experiment --json` prints (keys sorted, so the text is stable).
    pub fn to_json(&self) -> serde_json::Value {
        let mut v = serde_json::json!({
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
            "actuator_rejections": self.actuator_rejections,
            "arm_rejections": self.arm_rejections,
            "true_mass_kg": self.true_mass_kg,
            "true_k_f_ratio": self.true_k_f_ratio,
            "thrust_scale": self.thrust_scale,
            "ekf_nees_mean": self.ekf_nees_mean,
        });
        if self.fi_at_rest_max_n.is_finite() {
            v["fi_at_rest_max_n"] = self.fi_at_rest_max_n.into();
        }
        if self.contact_point_error_rms_m.is_finite() {
            v["contact_point_error_rms_m"] = self.contact_point_error_rms_m.into();
        }
        v["off_tip_contacts"] = self.off_tip_contacts.into();
        for (k, x) in [("gyro_bias_error_rms_radps", self.gyro_bias_error_rms_radps), ("accel_bias_error_rms_mps2", self.accel_bias_error_rms_mps2), ("ft_bias_error_end_n", self.ft_bias_error_end_n)]
        {
            if x.is_finite() {
                v[k] = x.into();
            }
        }
        if let Some(c) = self.in_process {
            v["ft_retares"] = c.ft_retares.into();
            v["ft_retares_refused"] = c.ft_retares_refused.into();
            v["early_touches"] = c.early_touches.into();
            v["surfaces_not_found"] = c.surfaces_not_found.into();
        }
        if self.ee_position_rmse_m.is_finite() {
            v["ee_position_rmse_m"] = self.ee_position_rmse_m.into();
        }
        if self.force_rmse_n.is_finite() {
            v["force_rmse_n"] = self.force_rmse_n.into();
            v["force_error_max_n"] = self.force_error_max_n.into();
            v["contact_losses"] = self.contact_losses.into();
            if self.force_ripple_std_n.is_finite() {
                v["force_ripple_std_n"] = self.force_ripple_std_n.into();
            }
            let levels: Vec<serde_json::Value> = self
                .force_levels
                .iter()
                .map(|l| {
                    serde_json::json!({
                        "level_n": l.level_n,
                        "window_s": l.window_s,
                        "mean_push_n": l.mean_push_n,
                        "mean_relative_error": l.mean_relative_error,
                        "contact_losses": l.contact_losses,
                    })
                })
                .collect();
            v["force_levels"] = levels.into();
        }
        if let Some(e) = &self.estimation {
            let mut ekf = figures_json(&e.ekf);
            ekf["disturbance_torque_settle_s"] = e.ekf_torque_settle_s.into();
            ekf["nees_mean"] = e.nees_mean.into();
            ekf["nis_mean"] = e.nis_mean.into();
            ekf["rejected"] = e.ekf_rejected.into();
            ekf["truth_equivalent_noise_std_n"] = e.truth_equivalent_noise_std_n.into();
            // The key from before every figure was taken against the model-equivalent truth:
            // now the same as `contact_leak_ratio`.
            ekf["contact_leak_ratio_vs_model_truth"] = e.ekf.leak_ratio.into();
            v["ekf"] = ekf;
            if let Some((file, f, ts)) = &e.compare_ekf {
                let mut c = figures_json(f);
                c["params"] = file.as_str().into();
                c["disturbance_torque_settle_s"] = (*ts).into();
                v["compare_ekf"] = c;
            }
            let observer = |(o, f): &(ObserverSpec, eval::Figures)| {
                let mut m = figures_json(f);
                m["gain_per_s"] = o.gain_per_s.into();
                m["velocity"] = o.velocity.name().into();
                m
            };
            if let Some(first) = e.momentum.first() {
                let mut m = observer(first);
                m["disturbance_torque_settle_s"] = e.momentum_torque_settle_s.into();
                v["momentum"] = m;
            }
            let sweep: Vec<serde_json::Value> = e.momentum.iter().skip(1).map(observer).collect();
            v["momentum_sweep"] = sweep.into();
        }
        v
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

/// What a log's scene ([`omav_log::scene`]) draws of this run: the workpieces (in simulation
/// the world's bodies, where the plant has them; else the task's frames, as the trajectory
/// gives them to the controller) and the airframe's geometry.
pub fn scene_setup(res: &Resolved) -> omav_log::scene::SceneSetup {
    let g = &res.vehicle.geometry;
    let workpieces = res
        .scenario
        .workpiece
        .iter()
        .map(|w| {
            let f = res.scenario.body_of(w);
            omav_log::scene::SceneWorkpiece { name: w.name.clone(), position_w_m: f.position_w_m, q_wp: f.q_wp, half_size_m: w.half_size_m }
        })
        .collect();
    omav_log::scene::SceneSetup {
        workpieces,
        arm_length_m: g.arm_length_m,
        first_arm_angle_deg: g.first_arm_angle_deg,
        rotor_offset_m: g.rotor_offset_m,
        rotor_radius_m: g.rotor_radius_m,
        body_radius_m: g.body_radius_m,
        ft_position_b_m: res.arm.mount.ft_position_b_m,
    }
}

/// Metadata a log of this run carries: the scenario, every parameter file, the seed.
pub fn run_metadata(res: &Resolved, seed: u64, git_revision: &str) -> Vec<(String, BTreeMap<String, String>)> {
    let mut run = BTreeMap::new();
    run.insert("scenario_path".into(), res.path.display().to_string());
    run.insert("seed".into(), seed.to_string());
    run.insert("git_revision".into(), git_revision.to_string());
    run.insert("mode".into(), "experiment (in-process, lockstep)".into());
    let scen: BTreeMap<String, String> = res.files.iter().cloned().collect();
    let params: BTreeMap<String, String> = res.param_files.iter().cloned().collect();
    vec![("run".into(), run), ("scenario".into(), scen), ("params".into(), params)]
}

fn hdr(seq: u64, stamp_ns: u64, origin_ns: u64) -> Header {
    Header { seq, stamp_ns, origin_ns, publish_ns: stamp_ns }
}

/// Steps of the true disturbance the virtual schedule makes (its start edges): the
/// disturbance acting is −d_v and −τ_v.
fn virtual_steps(res: &Resolved) -> (Vec<Step>, Vec<Step>) {
    let mut fs = Vec::new();
    let mut ts = Vec::new();
    for v in &res.scenario.virtual_disturbance {
        let f = v3(&v.force_w_n);
        let t = v3(&v.torque_b_nm);
        if f.norm() > 0.0 {
            fs.push(Step { t_s: v.start_s, delta: -f });
        }
        if t.norm() > 0.0 {
            ts.push(Step { t_s: v.start_s, delta: -t });
        }
    }
    (fs, ts)
}

/// Time series for the estimator figures, preallocated for the whole run.
struct Series {
    t: Vec<f64>,
    ekf_f: Vec<V3>,
    ekf_t: Vec<V3>,
    obs_f: Vec<Vec<V3>>,
    obs_t: Vec<Vec<V3>>,
    contact_w: Vec<V3>,
    /// The model-equivalent true f_d and τ_d (see [`equivalent_truth`]), and the physical f_d.
    eq_fd: Vec<V3>,
    eq_td: Vec<V3>,
    phys_fd: Vec<V3>,
    /// The filter run beside (`[estimator] compare_ekf`): f_d, τ_d.
    cmp_f: Vec<V3>,
    cmp_t: Vec<V3>,
}

/// The model-equivalent truth of the EKF's state: f_d and τ_d are, by the filter's model,
/// whatever force and torque make its dynamics match the true motion under the commanded
/// wrench (wind and virtual disturbance, and also the thrust mismatch and the rotor lags).
fn equivalent_truth(truth: &SimTruth, alpha_b: &V3, u: &Wrench, m: &EkfModel, (b_g, b_a): (V3, V3)) -> EkfState {
    let q = quat_from_wxyz(&truth.q_wb);
    let f_i = v3(&truth.contact_force_b_n);
    let uf = V3::new(u[0], u[1], u[2]);
    let ut = V3::new(u[3], u[4], u[5]);
    let w = v3(&truth.omega_b_radps);
    let f_d = v3(&truth.accel_w_mps2) * m.mass_kg - q * (uf + f_i) - g_w() * m.mass_kg;
    let iw = m.inertia * w;
    let tau_d = m.inertia * alpha_b + w.cross(&iw) - (ut - m.cog_b.cross(&uf) + (m.tip_b - m.cog_b).cross(&f_i));
    EkfState { r: v3(&truth.position_w_m), q, v: v3(&truth.velocity_w_mps), w, f_i, f_d, tau_d, b_g, b_a }
}

/// NEES is averaged after this warm-up (s): the filter starts with broad priors.
pub const NEES_WARMUP_S: f64 = 2.0;

/// What an observer of a run sees at each control step (tests and evaluation tools).
pub struct StepView<'a> {
    pub time_s: f64,
    pub truth: &'a SimTruth,
    pub ekf: Option<&'a omav_estimation::Ekf>,
    /// The model-equivalent truth of the EKF's state (after [`NEES_WARMUP_S`], and from the
    /// filter's start in a run with an `[evaluation]`).
    pub equivalent_truth: Option<EkfState>,
}

/// Runs a resolved scenario with a seed, sending every message to `sink`.
/// The EKF's consistency (NEES against the model-equivalent truth, a 27×27 Cholesky per
/// control step) is computed for scenarios with an `[evaluation]` table only: elsewhere it
/// would cost a tenth of the run.
pub fn run<S: Sink>(res: &Resolved, seed: u64, sink: &mut S) -> Result<Report, RunError> {
    run_inner(res, seed, sink, res.scenario.evaluation.is_some(), |_| {})
}

/// [`run`], calling `observe` at every control step, with the NEES always computed.
pub fn run_observed<S: Sink, F: FnMut(&StepView)>(res: &Resolved, seed: u64, sink: &mut S, observe: F) -> Result<Report, RunError> {
    run_inner(res, seed, sink, true, observe)
}

/// The plant's configuration for a scenario and seed (the plant service builds the same).
pub fn plant_config(res: &Resolved, seed: u64) -> PlantConfig {
    let sc = &res.scenario;
    PlantConfig {
        vehicle: res.vehicle.clone(),
        arm: res.arm.clone(),
        sensors: res.sensors.clone(),
        plant: res.plant.clone(),
        workpieces: sc.bodies.clone(),
        wind: sc.wind.clone(),
        initial_position_w_m: sc.initial.position_w_m,
        initial_yaw_rad: sc.initial.yaw_deg.to_radians(),
        // The delta starts where the task's first tool target puts it.
        initial_joints_rad: flight::initial_joints(res),
        seed,
        mismatch: sc.mismatch,
    }
}

pub use omav_flight::{control_period, n_ticks};

/// The figures of a run, accumulated from what any observer of the topics sees: the true
/// state every tick, and at each control step the reference (re-sampled from the task, which
/// is deterministic) and the actuator command. `omav experiment` and the process set's
/// collector both fill one, so their figures agree bit for bit.
pub struct Metrics {
    waypoints: Vec<omav_trajectory::task::Waypoint>,
    workpiece_q: Vec<Quat>,
    reference: omav_trajectory::task::TaskReference,
    rep: Report,
    sum_e2: f64,
    sum_a2: f64,
    n_err: u64,
    f_sum2: f64,
    f_n: u64,
    touched: bool,
    was_in: bool,
    /// The tool has touched a workpiece at least once (ends the f̂_i-at-rest watch).
    ever_touched: bool,
    /// Steady-slide samples of the push error: count, sum, sum of squares.
    ripple: (u64, f64, f64),
    /// The contact point's squared error against the true tip, and its samples.
    cp: (f64, u64),
    ee_sum2: f64,
    ee_n: u64,
    collisions: u32,
    /// The task stood since the last touch ([`Metrics::interrupted`]): the next touch is the
    /// failsafe's re-engagement.
    after_stand: bool,
    /// Task time until which a re-engagement's ramp is not scored.
    settle_until_s: f64,
    /// The force loop's reference ramp (N/s) and contact time (s): a re-engagement's ramp
    /// lasts push / rate + contact_on_s.
    ramp: (f64, f64),
}

impl Metrics {
    /// `plant` gives the drawn mismatch, for the record.
    pub fn new(res: &Resolved, seed: u64, plant: &Plant) -> Self {
        let sc = &res.scenario;
        let mut rep = Report {
            scenario: sc.name.clone(),
            seed,
            duration_s: n_ticks(res) as f64 / res.plant.integration.rate_hz,
            min_altitude_m: f64::INFINITY,
            fi_at_rest_max_n: f64::NAN,
            contact_point_error_rms_m: f64::NAN,
            off_tip_contacts: 0,
            gyro_bias_error_rms_radps: f64::NAN,
            accel_bias_error_rms_mps2: f64::NAN,
            ft_bias_error_end_n: f64::NAN,
            ..Default::default()
        };
        rep.true_mass_kg = plant.mass_properties().mass_kg;
        rep.true_k_f_ratio = plant.true_model().k_f / res.vehicle.rotor.k_f;
        rep.thrust_scale = 1.0;
        for w in sc.waypoint.windows(2) {
            if w[0].force_n > 0.0 && w[0].force_n == w[1].force_n && w[0].workpiece == w[1].workpiece {
                let mid = 0.5 * (w[0].time_s + w[1].time_s);
                rep.force_levels.push(ForceLevel { level_n: w[0].force_n, window_s: [mid, w[1].time_s], ..Default::default() });
            }
        }
        Self {
            waypoints: sc.waypoint.clone(),
            workpiece_q: sc.workpiece.iter().map(|w| quat_from_wxyz(&w.q_wp)).collect(),
            reference: res.reference.clone(),
            rep,
            sum_e2: 0.0,
            sum_a2: 0.0,
            n_err: 0,
            f_sum2: 0.0,
            f_n: 0,
            touched: false,
            was_in: false,
            ever_touched: false,
            ripple: (0, 0.0, 0.0),
            cp: (0.0, 0),
            ee_sum2: 0.0,
            ee_n: 0,
            collisions: 0,
            after_stand: false,
            settle_until_s: f64::NEG_INFINITY,
            ramp: (res.controller.force.ref_rate_n_per_s, res.controller.force.contact_on_s),
        }
    }

    /// The task stood (an operated set paused, held by a failsafe, or aborted): the
    /// controller let the surface go, by the policy's design. Force tracking is scored again
    /// from the next touch, as from the first: the re-approach after a hold is the failsafe's
    /// doing, not a contact the force loop lost.
    /// The push comes back at the force loop's reference ramp (from zero, where the plan
    /// asks the whole push at once): that ramp is the failsafe's too, and is not scored.
    pub fn interrupted(&mut self) {
        self.touched = false;
        self.was_in = false;
        self.after_stand = true;
    }

    /// Every plant tick.
    pub fn tick(&mut self, truth: &SimTruth) {
        self.rep.min_altitude_m = self.rep.min_altitude_m.min(truth.position_w_m[2]);
        self.collisions = truth.collisions;
    }

    /// Every control step: the truth at that tick and the command the bridge made.
    pub fn control(&mut self, time: f64, truth: &SimTruth, cmd: &ActuatorsCommand, estimate: Option<&EstimateState>) {
        let sp = self.reference.sample(time);
        let rep = &mut self.rep;
        rep.control_steps += 1;
        if cmd.saturated_mask != 0 {
            rep.saturated_steps += 1;
        }
        if let Some(e) = estimate {
            rep.thrust_scale = e.thrust_scale;
        }
        let (push_n, wp) = (sp.push_n, sp.workpiece);
        self.ever_touched |= truth.in_contact == 1;
        if let Some(e) = estimate {
            rep.off_tip_contacts = e.off_tip_contacts;
            if truth.in_contact == 1 && v3(&truth.contact_force_b_n).norm() >= omav_estimation::contact_point::MIN_FORCE_N && e.contact_point_state != omav_messages::contact_point::NONE {
                let q = quat_from_wxyz(&truth.q_wb);
                let tip_b = q.inverse() * (v3(&truth.tip_w_m) - v3(&truth.position_w_m));
                self.cp.0 += (v3(&e.contact_point_b_m) - tip_b).norm_squared();
                self.cp.1 += 1;
            }
        }
        if let (false, Some(e)) = (self.ever_touched, estimate) {
            let fi = v3(&e.force_i_b_n).norm();
            rep.fi_at_rest_max_n = if rep.fi_at_rest_max_n.is_nan() { fi } else { rep.fi_at_rest_max_n.max(fi) };
        }
        // Force tracking is scored from the first touch while a force is commanded, except
        // on the ramp down to a motion-only waypoint: leaving the surface there is the plan.
        let ramp_out = self.waypoints.get(sp.segment + 1).is_some_and(|w| w.force_n == 0.0) && time < self.waypoints[self.waypoints.len() - 1].time_s;
        if push_n > 0.0 && !ramp_out {
            let in_c = truth.in_contact == 1;
            if in_c && !self.touched && self.after_stand {
                self.after_stand = false;
                self.settle_until_s = time + sp.push_w.norm() / self.ramp.0.max(1e-9) + self.ramp.1;
            }
            self.touched |= in_c;
            if self.touched && time < self.settle_until_s {
                // The re-engagement's ramp: a loss in it still counts.
                rep.contact_losses += (self.was_in && !in_c) as u32;
            } else if self.touched {
                let lost = self.was_in && !in_c;
                if lost {
                    rep.contact_losses += 1;
                }
                if let Some(i) = wp {
                    // Along the reference's push (the surface normal, or between two at a
                    // corner), against its magnitude.
                    let n_w = if sp.push_w.norm() > 1e-9 { -sp.push_w.normalize() } else { self.workpiece_q[i] * V3::z() };
                    let push = (quat_from_wxyz(&truth.q_wb) * v3(&truth.contact_force_b_n)).dot(&n_w);
                    let e = push - sp.push_w.norm();
                    self.f_sum2 += e * e;
                    self.f_n += 1;
                    rep.force_error_max_n = rep.force_error_max_n.max(e.abs());
                    let seg = &self.waypoints[sp.segment];
                    let steady_level = self.waypoints.get(sp.segment + 1).is_some_and(|w| w.force_n == seg.force_n && w.workpiece == seg.workpiece);
                    if in_c && steady_level && sp.velocity_w.norm() > SLIDE_SPEED_MPS {
                        self.ripple.0 += 1;
                        self.ripple.1 += e;
                        self.ripple.2 += e * e;
                    }
                    for l in rep.force_levels.iter_mut().filter(|l| time >= l.window_s[0] && time < l.window_s[1]) {
                        l.mean_push_n += push;
                        l.samples += 1;
                        l.contact_losses += lost as u32;
                    }
                }
            }
            self.was_in = in_c;
        } else {
            self.touched = false;
            self.was_in = false;
        }
        let (p_ref, q_ref) = (sp.position_w, sp.q_wr);
        if sp.tool_moving {
            let planned = p_ref + q_ref * sp.tool_b;
            let mut d = v3(&truth.tip_w_m) - planned;
            if let (Some(i), true) = (wp, push_n > 0.0) {
                let n_w = self.workpiece_q[i] * V3::z();
                d -= n_w * d.dot(&n_w);
            }
            self.ee_sum2 += d.norm_squared();
            self.ee_n += 1;
        }
        // On the true state against the reference.
        let e = (v3(&truth.position_w_m) - p_ref).norm();
        let ea = quat_from_wxyz(&truth.q_wb).angle_to(&q_ref).to_degrees();
        self.sum_e2 += e * e;
        self.sum_a2 += ea * ea;
        self.n_err += 1;
        rep.position_error_max_m = rep.position_error_max_m.max(e);
        rep.attitude_error_max_deg = rep.attitude_error_max_deg.max(ea);
    }

    /// The figures. `rejections` = (sensor frames the drivers refused, measurements the
    /// estimator rejected, actuator frames the bridge refused, tool targets the arm refused).
    pub fn finish(mut self, rejections: (u64, u64, u64, u64), wall_time_s: f64) -> Report {
        let rep = &mut self.rep;
        rep.wall_time_s = wall_time_s;
        rep.realtime_factor = rep.duration_s / wall_time_s.max(1e-9);
        rep.position_error_rms_m = (self.sum_e2 / self.n_err.max(1) as f64).sqrt();
        rep.attitude_error_rms_deg = (self.sum_a2 / self.n_err.max(1) as f64).sqrt();
        rep.force_rmse_n = if self.f_n > 0 { (self.f_sum2 / self.f_n as f64).sqrt() } else { f64::NAN };
        let (n, sum, sum2) = self.ripple;
        rep.force_ripple_std_n = if n > 1 { ((sum2 - sum * sum / n as f64) / (n - 1) as f64).max(0.0).sqrt() } else { f64::NAN };
        rep.contact_point_error_rms_m = if self.cp.1 > 0 { (self.cp.0 / self.cp.1 as f64).sqrt() } else { f64::NAN };
        rep.ee_position_rmse_m = if self.ee_n > 0 { (self.ee_sum2 / self.ee_n as f64).sqrt() } else { f64::NAN };
        for l in &mut rep.force_levels {
            l.mean_push_n /= l.samples.max(1) as f64;
            l.mean_relative_error = if l.samples > 0 { (l.mean_push_n - l.level_n).abs() / l.level_n } else { f64::NAN };
        }
        rep.collisions = self.collisions;
        rep.sensor_rejections = rejections.0 + rejections.1;
        rep.actuator_rejections = rejections.2;
        rep.arm_rejections = rejections.3;
        rep.ekf_nees_mean = f64::NAN;
        self.rep
    }
}

/// The plant's side of a control step: the tool target to the arm's servos through the
/// inverse kinematics (the scenario checked the path is reachable; a refusal is counted and
/// the joints hold), and the virtual disturbance's bookkeeping. Returns whether the arm
/// refused the target.
pub fn plant_control_inputs(plant: &mut Plant, arm: &Arm, sp: &ReferenceSetpoint, d_v: &V3, tau_v: &V3) -> bool {
    plant.set_virtual_disturbance(d_v, tau_v);
    if matches!(arm.kind, omav_models::ArmKind::Stick(_)) {
        return false;
    }
    match arm.joints_for_tip(&v3(&sp.tip_target_b_m)) {
        Ok(j) => {
            plant.set_arm_joint_targets(&j);
            false
        }
        Err(_) => true,
    }
}

/// The arm's joint encoders at a control tick.
/// The arm's encoders as the plant reads them (each joint rounded to a count) and the tip
/// they put the tool at.
pub fn joint_state(plant: &Plant, seq: u64, now: u64) -> ArmJointState {
    let q = plant.joint_encoders_rad();
    // The stick has no joints: its tip is the mount's.
    let tip = plant.arm().config(&q).map(|c| c.tip_b).unwrap_or(plant.arm_config().tip_b);
    ArmJointState { header: hdr(seq, now, now), joint_rad: q, joint_rate_radps: [0.0; 3], tip_b_m: arr3(&tip) }
}

fn run_inner<S: Sink, F: FnMut(&StepView)>(res: &Resolved, seed: u64, sink: &mut S, consistency: bool, mut observe: F) -> Result<Report, RunError> {
    let sc = &res.scenario;
    let mut plant = Plant::new(&plant_config(res, seed)).map_err(RunError::Plant)?;
    // The flight side: nominal parameters only, one core per service.
    let arm = Arm::new(&res.arm);
    let mut traj = flight::TrajectoryCore::new(res);
    let mut ekf = flight::EkfCore::new(res);
    // The filter compared with the flying one (§5.5): the same measurements, arm states and
    // commands, out of the loop; the observers run once, beside the flying filter.
    let mut cmp_ekf = res.compare_estimation.as_ref().map(|p| flight::EkfCore::with_params(res, p, &[]));
    let mut ctrl = flight::ControllerCore::new(res);
    let mut bridge = flight::BridgeCore::new(res);
    let (mut ft_drv, mut imu_drv, mut mocap_drv) = (FtDriver::default(), ImuDriver::default(), MocapDriver::default());
    let mut metrics = Metrics::new(res, seed, &plant);
    let (mut driver_rejections, mut arm_rejections) = (0u64, 0u64);
    let mut last_estimate: Option<EstimateState> = None;

    let dt_plant = plant.dt_s();
    let period = control_period(res);
    let n_ticks = n_ticks(res);
    let n_ctrl = (n_ticks / period + 1) as usize;
    let observers = flight::observers(res);

    let evaluate = sc.evaluation.is_some();
    let cap = if evaluate { n_ctrl } else { 0 };
    let mut series = Series {
        t: Vec::with_capacity(cap),
        ekf_f: Vec::with_capacity(cap),
        ekf_t: Vec::with_capacity(cap),
        obs_f: observers.iter().map(|_| Vec::with_capacity(cap)).collect(),
        obs_t: observers.iter().map(|_| Vec::with_capacity(cap)).collect(),
        contact_w: Vec::with_capacity(cap),
        eq_fd: Vec::with_capacity(cap),
        eq_td: Vec::with_capacity(cap),
        phys_fd: Vec::with_capacity(cap),
        cmp_f: Vec::with_capacity(if cmp_ekf.is_some() { cap } else { 0 }),
        cmp_t: Vec::with_capacity(if cmp_ekf.is_some() { cap } else { 0 }),
    };
    let (mut nees_sum, mut nees_n) = (0.0, 0u64);
    // Squared IMU-bias errors (gyro, accelerometer) and their count, after the warm-up.
    let (mut bias_sq, mut bias_n) = ((0.0, 0.0), 0u64);
    let mut mode_sent = false;

    let start = std::time::Instant::now();
    for k in 0..n_ticks {
        let out = plant.outputs();
        let now = out.clock.header.stamp_ns;
        sink.put(&t::SIM_CLOCK, &out.clock)?;
        // Each raw frame: logged, through its driver, logged again and queued for the
        // estimator; a rejected frame is counted.
        macro_rules! drive {
            ($hw:expr, $hw_topic:expr, $drv:expr, $s_topic:expr, $wrap:path) => {
                if let Some(m) = $hw {
                    sink.put(&$hw_topic, m)?;
                    match $drv.step(m, now) {
                        Ok(s) => {
                            sink.put(&$s_topic, &s)?;
                            ekf.push($wrap(s));
                            if let Some(c) = &mut cmp_ekf {
                                c.push($wrap(s));
                            }
                        }
                        Err(_) => driver_rejections += 1,
                    }
                }
            };
        }
        drive!(&out.ft, t::HW_FT, ft_drv, t::SENSORS_FT, Meas::Ft);
        drive!(&out.imu, t::HW_IMU, imu_drv, t::SENSORS_IMU, Meas::Imu);
        drive!(&out.mocap, t::HW_MOCAP, mocap_drv, t::SENSORS_MOCAP, Meas::Mocap);
        let truth = out.truth;
        sink.put(&t::SIM_TRUTH, &truth)?;
        if !mode_sent {
            sink.put(&t::SYSTEM_MODE, &SystemMode { header: hdr(1, now, now), mode: 0, reason: 0, ..Default::default() })?;
            mode_sent = true;
        }
        metrics.tick(&truth);

        let time = k as f64 * dt_plant;
        if k % period == 0 {
            // The order of the process set's lockstep: the plant's joint encoders, the
            // estimator, the trajectory, the controller, the estimator's input, the bridge.
            let js = joint_state(&plant, k / period + 1, now);
            let estimate = ekf.step(now);
            if let Some(e) = &estimate {
                sink.put(&t::ESTIMATE_STATE, e)?;
                last_estimate = Some(*e);
            }
            ekf.on_joint_state(&js);
            if let Some(c) = &mut cmp_ekf {
                c.step(now);
                c.on_joint_state(&js);
            }
            let (spm, _) = traj.step(time, now);
            sink.put(&t::REFERENCE_SETPOINT, &spm)?;
            if !matches!(arm.kind, omav_models::ArmKind::Stick(_)) {
                sink.put(&t::ARM_COMMAND, &ArmCommand { header: spm.header, tip_target_b_m: spm.tip_target_b_m })?;
            }
            ctrl.on_joint_state(&js);
            let (cw, _) = ctrl.step(now, last_estimate.as_ref(), Some(&truth), &spm);

            // NEES against the model-equivalent truth, for the input of the period just
            // predicted, before the new command replaces it.
            // Also always in an evaluated run: the estimator figures are taken against it.
            let mut eq_now = None;
            if let (Some(e), true) = (&ekf.est.ekf, evaluate || (consistency && time >= NEES_WARMUP_S)) {
                let tr = equivalent_truth(&truth, &plant.angular_accel_b(), &ekf.est.input(), &ekf.model, plant.imu_biases());
                eq_now = Some(tr);
                if consistency && time >= NEES_WARMUP_S {
                    let err = tr.minus(&e.x);
                    if let Some(ch) = e.p.cholesky() {
                        let nees = err.dot(&ch.solve(&err));
                        if nees.is_finite() {
                            nees_sum += nees;
                            nees_n += 1;
                        }
                    }
                }
            }
            if let (Some(e), true) = (&ekf.est.ekf, time >= NEES_WARMUP_S) {
                let (bg, ba) = plant.imu_biases();
                bias_sq.0 += (e.x.b_g - bg).norm_squared();
                bias_sq.1 += (e.x.b_a - ba).norm_squared();
                bias_n += 1;
            }
            observe(&StepView { time_s: time, truth: &truth, ekf: ekf.est.ekf.as_ref(), equivalent_truth: eq_now });
            ekf.on_wrench(&cw);
            if let Some(c) = &mut cmp_ekf {
                c.on_wrench(&cw);
            }
            sink.put(&t::CONTROL_WRENCH, &cw)?;

            let b = bridge.step(time, now, &cw);
            arm_rejections += plant_control_inputs(&mut plant, &arm, &spm, &b.virtual_force_w_n, &b.virtual_torque_b_nm) as u64;
            sink.put(&t::ACTUATORS_COMMAND, &b.command)?;
            if let Some(hw) = &b.hw {
                sink.put(&t::HW_ACTUATORS, hw)?;
                plant.set_actuators(hw);
            }
            sink.put(&t::ARM_JOINT_STATE, &js)?;
            metrics.control(time, &truth, &b.command, estimate.as_ref());

            if evaluate {
                series.t.push(time);
                let (ef, et) = ekf.est.ekf.as_ref().map(|e| (e.x.f_d, e.x.tau_d)).unwrap_or_default();
                series.ekf_f.push(ef);
                series.ekf_t.push(et);
                for (i, o) in ekf.est.observers.iter().flatten().enumerate() {
                    series.obs_f[i].push(o.force_w);
                    series.obs_t[i].push(o.torque_b);
                }
                series.contact_w.push(quat_from_wxyz(&truth.q_wb) * v3(&truth.contact_force_b_n));
                series.eq_fd.push(eq_now.map(|e| e.f_d).unwrap_or_default());
                series.eq_td.push(eq_now.map(|e| e.tau_d).unwrap_or_default());
                series.phys_fd.push(v3(&truth.disturbance_force_w_n));
                if let Some(c) = &cmp_ekf {
                    let (f, t) = c.est.ekf.as_ref().map(|e| (e.x.f_d, e.x.tau_d)).unwrap_or_default();
                    series.cmp_f.push(f);
                    series.cmp_t.push(t);
                }
            }
        }
        plant.advance();
    }
    let wall = start.elapsed().as_secs_f64();
    let ekf_rejected = last_estimate.map(|e| e.rejected as u64).unwrap_or(0);
    let mut rep = metrics.finish((driver_rejections, ekf_rejected, bridge.rejections, arm_rejections), wall);
    rep.collisions = plant.outputs().truth.collisions;
    rep.ekf_nees_mean = if nees_n > 0 { nees_sum / nees_n as f64 } else { f64::NAN };
    if bias_n > 0 {
        rep.gyro_bias_error_rms_radps = (bias_sq.0 / bias_n as f64).sqrt();
        rep.accel_bias_error_rms_mps2 = (bias_sq.1 / bias_n as f64).sqrt();
    }
    rep.in_process = Some(InProcessCounts {
        ft_retares: ekf.est.comp.retare.done,
        ft_retares_refused: ekf.est.comp.retare.refused,
        early_touches: ctrl.ctrl.early_touches(),
        surfaces_not_found: ctrl.ctrl.surfaces_not_found(),
    });
    if let Some(b) = ekf.est.comp.bias {
        // What a compensated reading shows with nothing touching: the sensor's bias, and the
        // arm's share of the accelerometer's (the compensation takes m_a times the reading).
        let t = plant.ft_bias();
        let share = plant.imu_biases().1 * ekf.est.comp.arm_mass_kg();
        rep.ft_bias_error_end_n = (V3::new(b[0] - t[0], b[1] - t[1], b[2] - t[2]) - share).norm();
    }

    if let Some(ev) = &sc.evaluation {
        let (fsteps, tsteps) = virtual_steps(res);
        let stats = ekf.est.ekf.as_ref().map(|e| e.stats).unwrap_or_default();
        let (tt, c) = (&series.t, &series.contact_w);
        let mut er = EstimationReport {
            ekf: eval::figures(tt, &series.ekf_f, &series.eq_fd, &series.phys_fd, c, &fsteps, ev),
            ekf_torque_settle_s: eval::settle(tt, &series.ekf_t, &series.eq_td, &tsteps, ev),
            nees_mean: if nees_n > 0 { nees_sum / nees_n as f64 } else { f64::NAN },
            nis_mean: if stats.updates > 0 { stats.nis_per_dof_sum / stats.updates as f64 } else { f64::NAN },
            ekf_rejected: stats.rejected(),
            truth_equivalent_noise_std_n: eval::noise_std(tt, &series.eq_fd, &vec![V3::zeros(); tt.len()], ev),
            ..Default::default()
        };
        for (i, o) in observers.iter().enumerate() {
            er.momentum.push((*o, eval::figures(tt, &series.obs_f[i], &series.eq_fd, &series.phys_fd, c, &fsteps, ev)));
        }
        er.momentum_torque_settle_s = eval::settle(tt, &series.obs_t[0], &series.eq_td, &tsteps, ev);
        if let (Some(file), false) = (&sc.estimator.compare_ekf, series.cmp_f.is_empty()) {
            er.compare_ekf = Some((file.clone(), eval::figures(tt, &series.cmp_f, &series.eq_fd, &series.phys_fd, c, &fsteps, ev), eval::settle(tt, &series.cmp_t, &series.eq_td, &tsteps, ev)));
        }
        rep.estimation = Some(er);
    }
    Ok(rep)
}
