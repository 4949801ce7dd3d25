//! What a run flies and what it flies in, kept apart as on a vehicle:
//!
//! - a **task** file (`deploy/tasks/*.toml`): what the vehicle must do, the waypoints, the
//!   forces, the tool targets, the workpieces by name with their nominal frames, and which
//!   vehicle, arm and estimator parameters it flies with. The vehicle's set reads only this
//!   (`omav up --manifest deploy/nuc.toml --task TASK.toml`);
//! - a **world** file (`deploy/worlds/*.toml`): what the simulator simulates, the workpieces'
//!   bodies (where they really are, how hard they are), the wind and whether the plant's
//!   parameters are perturbed. The plant reads it;
//! - a **scenario** file (`deploy/scenarios/*.toml`): an experiment, one task in one world, with
//!   what the experiment measures (the estimator comparisons and evaluation windows).
//!
//! [`resolve`] takes a scenario or a task alone (the vehicle's view: an empty world, nothing
//! simulated) and reads every parameter file, checked once before a run starts; any error names
//! the file and the key.

use omav_control::MotionGains;
use omav_models::arm::{Arm, ArmKind};
use omav_models::math::{quat_from_wxyz, Quat, V3};
use omav_models::params::{all_within, parse_toml, within, Check, KeyError, ParamError, ParamErrorKind};
use omav_models::{mass_properties, Airframe, ArmParams, SensorParams, VehicleParams, Wrench};
use omav_plant::contact::Surface;
use omav_plant::params::{PlantParams, WindParams, WorkpieceSpec};
use omav_trajectory::task::{SegmentTimes, TaskReference};
use serde::Deserialize;
use std::path::{Path, PathBuf};

pub use omav_trajectory::task::MAX_WAYPOINTS;

/// A run's task, world and experiment options, merged from the files that say them (see the
/// module's text): what every core reads.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    /// The scenario's name (the task's when a task is flown alone).
    pub name: String,
    pub description: String,
    pub duration_s: f64,
    /// Directory of the parameter files, relative to the task file.
    pub params_dir: String,
    /// The vehicle's parameter file in `params_dir` (the delta-arm vehicle stands on longer
    /// legs).
    pub vehicle: String,
    /// The arm's parameter file in `params_dir`.
    pub arm: String,
    /// The estimator's parameter file in `params_dir`.
    pub ekf: String,
    /// Rate of the control loop (the paper's: 200 Hz).
    pub control_rate_hz: f64,
    /// Whether the plant perturbs its parameters per seed (DESIGN.md §5; the world's).
    pub mismatch: bool,
    /// What the controller flies on: the EKF's estimate, or the plant's true state (for
    /// comparison only; the scenario's).
    pub state_source: StateSource,
    /// Whether the motion controller's integrators run (controller.toml gains). Off in the
    /// contact benches: against a stiff wall an integrator winds the contact force up.
    pub motion_integral: bool,
    /// Whether the controller feeds the EKF's disturbance estimate back (eq. 37; also needs
    /// `reject_disturbance` in controller.toml). Off in the estimator benches, so that the
    /// disturbance steps stay in the data both estimators see.
    pub disturbance_rejection: bool,
    pub initial: Initial,
    pub waypoint: Vec<Waypoint>,
    /// How the pass-through waypoints' times are chosen: "file" (as given) or "optimised"
    /// (least snap, each stretch's stops keeping their times; omav_trajectory::optimise_times).
    pub segment_times: SegmentTimes,
    /// The world's wind.
    pub wind: WindParams,
    /// The task's workpieces, by the index its waypoints name, at their nominal frames: what
    /// the controller pushes on (eq. 30).
    pub workpiece: Vec<WorkpieceSpec>,
    /// The world's bodies: what the plant's tool really touches (each task workpiece is one of
    /// them, by name).
    pub bodies: Vec<WorkpieceSpec>,
    /// The virtual disturbance of eq. 75–76 (and a virtual torque), as steps on and off: the
    /// task's (the paper adds it in the vehicle's software).
    pub virtual_disturbance: Vec<VirtualDisturbance>,
    pub estimator: EstimatorOptions,
    /// Estimator evaluation windows; present in the estimator scenarios.
    pub evaluation: Option<Evaluation>,
}

impl Scenario {
    /// Where a task workpiece is: the world's body of its name, in simulation (what motion
    /// capture would measure of it on its stand); the task's own frame where there is no world.
    pub fn body_of<'a>(&'a self, w: &'a WorkpieceSpec) -> &'a WorkpieceSpec {
        self.bodies.iter().find(|b| b.name == w.name).unwrap_or(w)
    }
}

/// A task file: what the vehicle flies.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskFile {
    pub name: String,
    #[serde(default)]
    pub description: String,
    pub duration_s: f64,
    /// Directory of the parameter files, relative to the task file.
    pub params_dir: String,
    #[serde(default = "default_vehicle")]
    pub vehicle: String,
    pub arm: String,
    #[serde(default = "default_ekf")]
    pub ekf: String,
    pub control_rate_hz: f64,
    #[serde(default = "yes")]
    pub motion_integral: bool,
    #[serde(default = "yes")]
    pub disturbance_rejection: bool,
    /// Where the vehicle stands when the task begins (its takeoff is planned from there, and
    /// the preflight checks the vehicle is there).
    pub initial: Initial,
    pub waypoint: Vec<Waypoint>,
    #[serde(default)]
    pub segment_times: SegmentTimes,
    #[serde(default)]
    pub workpiece: Vec<TaskWorkpiece>,
    #[serde(default)]
    pub virtual_disturbance: Vec<VirtualDisturbance>,
}

/// A workpiece as the task knows it: its name (the motion-capture rigid body's, on the
/// vehicle; the world's body, in simulation) and its nominal frame.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskWorkpiece {
    pub name: String,
    pub position_w_m: [f64; 3],
    /// Orientation q_WP, w first.
    pub q_wp: [f64; 4],
    pub half_size_m: [f64; 2],
}

/// A world file: what the simulator simulates.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorldFile {
    #[serde(default)]
    pub description: String,
    /// Whether the plant perturbs its parameters per seed (DESIGN.md §5). Results with false
    /// are for debugging only.
    pub mismatch: bool,
    #[serde(default)]
    pub wind: WindParams,
    /// The bodies the tool can touch, each with its name.
    #[serde(default)]
    pub workpiece: Vec<WorkpieceSpec>,
}

/// A scenario file: one task in one world, and what the experiment measures.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioFile {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// The task file, relative to the scenario file.
    pub task: String,
    /// The world file, relative to the scenario file.
    pub world: String,
    /// What the controller flies on: the EKF's estimate, or the plant's true state (for
    /// comparison only).
    #[serde(default)]
    pub state_source: StateSource,
    #[serde(default)]
    pub estimator: EstimatorOptions,
    #[serde(default)]
    pub evaluation: Option<Evaluation>,
}

fn default_vehicle() -> String {
    "vehicle.toml".into()
}

fn default_ekf() -> String {
    "ekf.toml".into()
}

fn yes() -> bool {
    true
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum StateSource {
    #[default]
    Ekf,
    Truth,
}

/// d_v (world, N) and τ_v (body, N m) from `start_s` to `end_s`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VirtualDisturbance {
    pub start_s: f64,
    pub end_s: f64,
    pub force_w_n: [f64; 3],
    pub torque_b_nm: [f64; 3],
}

/// Virtual disturbance intervals a scenario may list.
pub const MAX_VIRTUAL: usize = 16;

#[derive(Debug, Clone, PartialEq, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct EstimatorOptions {
    /// Extra momentum-observer gains (1/s) run on the same data, for the sweep, on the
    /// velocity the parameter file's `[momentum] velocity` names.
    #[serde(default)]
    pub momentum_sweep_per_s: Vec<f64>,
    /// Momentum observers (1/s) on the mocap-differentiated velocity and the raw gyro, the
    /// paper's input, run beside the others for the comparison of inputs.
    #[serde(default)]
    pub momentum_mocap_per_s: Vec<f64>,
    /// A second EKF parameter file (in the params directory) run on the same data beside
    /// the flying filter, out of the loop, for the comparison of measurement sets (§5.5).
    #[serde(default)]
    pub compare_ekf: Option<String>,
}

/// Where the estimator figures are measured.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Evaluation {
    /// Times at which the contact force reference steps (the leak ratio is measured after
    /// each).
    pub contact_steps_s: Vec<f64>,
    /// A steady window (no steps) for the noise of the disturbance estimate.
    pub quiet_window_s: [f64; 2],
    /// Baseline averaged over this long before each step (s).
    pub baseline_s: f64,
    /// Responses are searched this long after each step (s).
    pub response_s: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Initial {
    pub position_w_m: [f64; 3],
    pub yaw_deg: f64,
}

pub use omav_trajectory::task::Waypoint;

/// How far a workpiece may be from the task's nominal frame (m) and still be the one the task
/// was planned for: a world's body, or what motion capture locates on the vehicle.
pub const MAX_WORKPIECE_OFFSET_M: f64 = 0.05;
/// How far it may be turned from it (degrees).
pub const MAX_WORKPIECE_TILT_DEG: f64 = 5.0;

/// Whether a frame (`p`, `q`) is within the tolerances of the nominal one.
pub fn within_tolerance(p0: &V3, q0: &Quat, p: &V3, q: &Quat) -> bool {
    (p - p0).norm() <= MAX_WORKPIECE_OFFSET_M && q0.angle_to(q).to_degrees() <= MAX_WORKPIECE_TILT_DEG
}

/// Names: not empty, printable, unique within their list (the motion-capture rigid bodies'
/// names, and what a task's workpiece finds its world body by).
fn check_names<'a>(what: &str, names: impl Iterator<Item = &'a str>) -> Result<(), KeyError> {
    let mut seen: Vec<&str> = Vec::new();
    for (i, n) in names.enumerate() {
        if n.is_empty() || n.len() > MAX_NAME_LEN || n.chars().any(|c| c.is_control()) {
            return Err(KeyError { key: format!("{what}[{i}].name"), msg: format!("a name of 1 to {MAX_NAME_LEN} printable characters") });
        }
        if seen.contains(&n) {
            return Err(KeyError { key: format!("{what}[{i}].name"), msg: format!("{n:?} is named twice") });
        }
        seen.push(n);
    }
    Ok(())
}

/// The longest workpiece name (bytes): NatNet's rigid-body names are at most 256, and what an
/// operator reads in a log stays short.
pub const MAX_NAME_LEN: usize = 64;

impl Check for TaskFile {
    fn check(&self) -> Result<(), KeyError> {
        within("duration_s", self.duration_s, 0.01, 86_400.0)?;
        within("control_rate_hz", self.control_rate_hz, 10.0, 1000.0)?;
        all_within("position_w_m", &self.initial.position_w_m, -1e3, 1e3).map_err(|e| e.within("initial"))?;
        within("yaw_deg", self.initial.yaw_deg, -360.0, 360.0).map_err(|e| e.within("initial"))?;
        if self.waypoint.is_empty() || self.waypoint.len() > MAX_WAYPOINTS {
            return Err(KeyError { key: "waypoint".into(), msg: format!("between 1 and {MAX_WAYPOINTS} waypoints") });
        }
        let mut t_prev = -1.0;
        for (i, w) in self.waypoint.iter().enumerate() {
            let k = |e: KeyError| e.within(&format!("waypoint[{i}]"));
            within("time_s", w.time_s, 0.0, 86_400.0).map_err(k)?;
            if w.time_s <= t_prev {
                return Err(KeyError { key: format!("waypoint[{i}].time_s"), msg: "waypoint times must increase".into() });
            }
            t_prev = w.time_s;
            all_within("position_w_m", &w.position_w_m, -1e3, 1e3).map_err(k)?;
            all_within("rpy_deg", &w.rpy_deg, -360.0, 360.0).map_err(k)?;
            within("force_n", w.force_n, 0.0, 1000.0).map_err(k)?;
            if let Some(j) = w.workpiece {
                if j >= self.workpiece.len() {
                    return Err(KeyError { key: format!("waypoint[{i}].workpiece"), msg: format!("no workpiece {j} (there are {})", self.workpiece.len()) });
                }
            } else if w.force_n > 0.0 {
                return Err(KeyError { key: format!("waypoint[{i}].workpiece"), msg: "a force needs the workpiece it pushes on".into() });
            }
        }
        check_names("workpiece", self.workpiece.iter().map(|w| w.name.as_str()))?;
        for (i, w) in self.workpiece.iter().enumerate() {
            w.nominal().check().map_err(|e| e.within(&format!("workpiece[{i}]")))?;
        }
        if self.virtual_disturbance.len() > MAX_VIRTUAL {
            return Err(KeyError { key: "virtual_disturbance".into(), msg: format!("at most {MAX_VIRTUAL} entries") });
        }
        for (i, v) in self.virtual_disturbance.iter().enumerate() {
            let k = |e: KeyError| e.within(&format!("virtual_disturbance[{i}]"));
            within("start_s", v.start_s, 0.0, self.duration_s).map_err(k)?;
            within("end_s", v.end_s, v.start_s, 1e6).map_err(k)?;
            all_within("force_w_n", &v.force_w_n, -50.0, 50.0).map_err(k)?;
            all_within("torque_b_nm", &v.torque_b_nm, -5.0, 5.0).map_err(k)?;
        }
        Ok(())
    }
}

impl TaskWorkpiece {
    /// As a body at its nominal frame, with the plant's default contact.
    pub fn nominal(&self) -> WorkpieceSpec {
        WorkpieceSpec { name: self.name.clone(), position_w_m: self.position_w_m, q_wp: self.q_wp, half_size_m: self.half_size_m, stiffness_n_per_m: None, damping_ns_per_m: None }
    }
}

impl Check for WorldFile {
    fn check(&self) -> Result<(), KeyError> {
        self.wind.check().map_err(|e| e.within("wind"))?;
        check_names("workpiece", self.workpiece.iter().map(|w| w.name.as_str()))?;
        for (i, w) in self.workpiece.iter().enumerate() {
            w.check().map_err(|e| e.within(&format!("workpiece[{i}]")))?;
        }
        Ok(())
    }
}

impl Check for ScenarioFile {
    fn check(&self) -> Result<(), KeyError> {
        let n_obs = self.estimator.momentum_sweep_per_s.len() + self.estimator.momentum_mocap_per_s.len();
        if n_obs + 1 > omav_estimation::service::MAX_OBSERVERS {
            return Err(KeyError { key: "estimator.momentum_sweep_per_s".into(), msg: format!("at most {} gains with momentum_mocap_per_s", omav_estimation::service::MAX_OBSERVERS - 1) });
        }
        for (i, g) in self.estimator.momentum_sweep_per_s.iter().enumerate() {
            within(&format!("momentum_sweep_per_s[{i}]"), *g, 0.01, 1000.0).map_err(|e| e.within("estimator"))?;
        }
        for (i, g) in self.estimator.momentum_mocap_per_s.iter().enumerate() {
            within(&format!("momentum_mocap_per_s[{i}]"), *g, 0.01, 1000.0).map_err(|e| e.within("estimator"))?;
        }
        Ok(())
    }
}

impl Evaluation {
    /// Its windows inside a run of `duration_s`.
    fn check(&self, duration_s: f64) -> Result<(), KeyError> {
        let k = |e: KeyError| e.within("evaluation");
        for (i, t) in self.contact_steps_s.iter().enumerate() {
            within(&format!("contact_steps_s[{i}]"), *t, 0.0, duration_s).map_err(k)?;
        }
        all_within("quiet_window_s", &self.quiet_window_s, 0.0, duration_s).map_err(k)?;
        if self.quiet_window_s[1] <= self.quiet_window_s[0] {
            return Err(KeyError { key: "evaluation.quiet_window_s".into(), msg: "end must follow start".into() });
        }
        within("baseline_s", self.baseline_s, 0.01, 10.0).map_err(k)?;
        within("response_s", self.response_s, 0.01, 60.0).map_err(k)
    }
}

/// The controller's parameter file.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerParams {
    pub motion: MotionGains,
    pub force: omav_control::ForceGains,
}

impl Check for ControllerParams {
    fn check(&self) -> Result<(), KeyError> {
        self.motion.check().map_err(|e| e.within("motion"))?;
        self.force.check().map_err(|e| e.within("force"))
    }
}

/// A scenario (or a task alone) with every file read and checked.
#[derive(Debug, Clone)]
pub struct Resolved {
    /// The file resolved: a scenario, or a task flown alone.
    pub path: PathBuf,
    /// (file name, text) of the scenario's own files (scenario, task, world), for the log.
    pub files: Vec<(String, String)>,
    pub scenario: Scenario,
    pub vehicle: VehicleParams,
    pub arm: ArmParams,
    pub sensors: SensorParams,
    pub plant: PlantParams,
    pub controller: ControllerParams,
    pub estimation: omav_estimation::EstimationParams,
    /// `[estimator] compare_ekf`: the second filter's parameters, when the scenario names one.
    pub compare_estimation: Option<omav_estimation::EstimationParams>,
    /// (file name, text) of every parameter file used, for the log's metadata.
    pub param_files: Vec<(String, String)>,
    /// The task's reference, planned and checked for feasibility.
    pub reference: TaskReference,
}

impl Resolved {
    /// A task resolved alone (the vehicle's: no world file, nothing simulated), not a
    /// scenario (a task in a world).
    pub fn flies_alone(&self) -> bool {
        self.files.len() == 1
    }

    /// The vehicle's own sensors where they differ from the task's `sensors.toml` (a
    /// manifest's `[run] sensors`, `omav hil --sensors`: Motive's camera rate is set in Motive,
    /// not in the task). Every key of `path` replaces the same key of the task's file and must
    /// be one of its keys (a misspelt key is an error naming the file and key, never a silent
    /// default); the merged sensors are checked as sensors.toml is.
    pub fn with_sensors(mut self, path: &Path) -> Result<Resolved, ParamError> {
        let text = read(path)?;
        let over: toml::Table =
            text.parse().map_err(|e: toml::de::Error| ParamError { file: path.to_path_buf(), key: String::new(), kind: ParamErrorKind::Parse(e.to_string().trim().to_string()) })?;
        let base = self.param_files.iter().find(|(n, _)| n == "sensors.toml").map(|(_, t)| t.clone()).unwrap_or_default();
        let mut merged: toml::Table = base.parse().unwrap_or_default();
        overlay_table(&mut merged, &over, "").map_err(|key| error(path, &key, "no such key in sensors.toml (deploy/params/sensors.toml lists them)".into()))?;
        self.sensors = parse_toml(&toml::to_string(&merged).unwrap_or_default(), path)?;
        self.param_files.push((file_name(path), text));
        Ok(self)
    }

    /// [`Self::with_sensors`] when a file is named (`run.sensors`, `--sensors`), else the task's.
    pub fn with_sensors_if(self, path: Option<&Path>) -> Result<Resolved, ParamError> {
        match path {
            Some(p) => self.with_sensors(p),
            None => Ok(self),
        }
    }
}

/// Puts every key of `over` into `base`, tables key by key; Err(the dotted key) for one that
/// `base` does not have.
fn overlay_table(base: &mut toml::Table, over: &toml::Table, prefix: &str) -> Result<(), String> {
    for (k, v) in over {
        let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
        match (base.get_mut(k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => overlay_table(b, o, &key)?,
            (Some(slot), _) if !slot.is_table() && !v.is_table() => *slot = v.clone(),
            _ => return Err(key),
        }
    }
    Ok(())
}

fn load_with_text<T: serde::de::DeserializeOwned + Check>(p: &Path, files: &mut Vec<(String, String)>) -> Result<T, ParamError> {
    let text = read(p)?;
    let v = parse_toml(&text, p)?;
    files.push((p.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default(), text));
    Ok(v)
}

fn read(p: &Path) -> Result<String, ParamError> {
    std::fs::read_to_string(p).map_err(|e| ParamError { file: p.to_path_buf(), key: String::new(), kind: ParamErrorKind::Io(e.to_string()) })
}

fn error(file: &Path, key: &str, msg: String) -> ParamError {
    ParamError { file: file.to_path_buf(), key: key.into(), kind: ParamErrorKind::OutOfRange(msg) }
}

/// What a file is, by the keys it has: a scenario names a `task`; a task has `waypoint`s; a
/// world has neither.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FileKind {
    Scenario,
    Task,
    World,
}

/// Which kind of file `text` is (a TOML error is left to the typed parse that follows).
pub fn file_kind(text: &str) -> FileKind {
    let t: toml::Table = text.parse().unwrap_or_default();
    if t.contains_key("task") || t.contains_key("world") {
        FileKind::Scenario
    } else if t.contains_key("waypoint") || t.contains_key("initial") {
        FileKind::Task
    } else {
        FileKind::World
    }
}

/// Reads a scenario (a task in a world), or a task alone (as the vehicle's set flies it: an
/// empty world, nothing simulated), and every parameter file they name.
pub fn resolve(path: &Path) -> Result<Resolved, ParamError> {
    let text = read(path)?;
    match file_kind(&text) {
        FileKind::Scenario => {
            let sc: ScenarioFile = parse_toml(&text, path)?;
            let dir = path.parent().unwrap_or(Path::new("."));
            let mut files = vec![(file_name(path), text)];
            let (task_path, world_path) = (dir.join(&sc.task), dir.join(&sc.world));
            let task_text = read(&task_path)?;
            if file_kind(&task_text) != FileKind::Task {
                return Err(error(path, "task", format!("{} is not a task file (no waypoints)", task_path.display())));
            }
            let world_text = read(&world_path)?;
            if file_kind(&world_text) != FileKind::World {
                return Err(error(path, "world", format!("{} is not a world file", world_path.display())));
            }
            let task: TaskFile = parse_toml(&task_text, &task_path)?;
            let world: WorldFile = parse_toml(&world_text, &world_path)?;
            files.push((file_name(&task_path), task_text));
            files.push((file_name(&world_path), world_text));
            for w in &task.workpiece {
                let Some((j, b)) = world.workpiece.iter().enumerate().find(|(_, b)| b.name == w.name) else {
                    let names: Vec<&str> = world.workpiece.iter().map(|b| b.name.as_str()).collect();
                    return Err(error(&world_path, "workpiece", format!("no body named {:?}, which task {} pushes on (the world has {names:?})", w.name, task_path.display())));
                };
                let (p0, q0) = (V3::from(w.position_w_m), quat_from_wxyz(&w.q_wp));
                if !within_tolerance(&p0, &q0, &V3::from(b.position_w_m), &quat_from_wxyz(&b.q_wp)) {
                    return Err(error(
                        &world_path,
                        &format!("workpiece[{j}]"),
                        format!("{:?} stands more than {MAX_WORKPIECE_OFFSET_M} m or {MAX_WORKPIECE_TILT_DEG}° from where task {} was planned for it", w.name, task_path.display()),
                    ));
                }
            }
            if let Some(ev) = &sc.evaluation {
                ev.check(task.duration_s).map_err(|k| error(path, &k.key, k.msg))?;
            }
            let merged = merge(&task, Some(&world), Some(&sc));
            resolve_merged(path, &task_path, files, merged)
        }
        FileKind::Task => {
            let task: TaskFile = parse_toml(&text, path)?;
            let merged = merge(&task, None, None);
            resolve_merged(path, path, vec![(file_name(path), text)], merged)
        }
        FileKind::World => Err(error(path, "", "a world file: a run flies a task (deploy/tasks) or a scenario that names a task and a world (deploy/scenarios)".into())),
    }
}

/// [`resolve`], for a run that simulates the world (`omav experiment`, a set with a plant): a
/// task alone is refused, as it would fly in an empty world on a perfect model (DESIGN.md §5).
pub fn resolve_simulated(path: &Path) -> Result<Resolved, ParamError> {
    let res = resolve(path)?;
    if res.flies_alone() {
        return Err(error(
            path,
            "",
            "a task alone is the vehicle's (`omav up --task` with a manifest whose source is \"hardware\"); a simulation flies a scenario (deploy/scenarios): a task in a world".into(),
        ));
    }
    Ok(res)
}

/// The task file a scenario names (a task: itself), resolved against the scenario's
/// directory; None when `path` cannot be read or is neither.
pub fn task_path(path: &Path) -> Option<PathBuf> {
    let text = std::fs::read_to_string(path).ok()?;
    match file_kind(&text) {
        FileKind::Task => Some(path.to_path_buf()),
        FileKind::Scenario => {
            let t: toml::Table = text.parse().ok()?;
            Some(path.parent().unwrap_or(Path::new(".")).join(t.get("task")?.as_str()?))
        }
        FileKind::World => None,
    }
}

/// The text of a scenario file that flies `task` in `world` (what `omav hil --world --task`
/// runs): both paths absolute, so it reads the same from wherever it is written.
pub fn scenario_text(task: &Path, world: &Path) -> Result<String, ParamError> {
    let abs = |p: &Path| std::fs::canonicalize(p).map_err(|e| ParamError { file: p.to_path_buf(), key: String::new(), kind: ParamErrorKind::Io(e.to_string()) });
    let (t, w) = (abs(task)?, abs(world)?);
    let stem = |p: &Path| p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let q = |s: &str| toml::Value::String(s.to_string()).to_string();
    Ok(format!(
        "# Written by omav hil: task {} in world {}.\nname = {}\ntask = {}\nworld = {}\n",
        t.display(),
        w.display(),
        q(&format!("{} in {}", stem(&t), stem(&w))),
        q(&t.to_string_lossy()),
        q(&w.to_string_lossy())
    ))
}

fn file_name(p: &Path) -> String {
    p.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default()
}

/// The task, in its world (none: the vehicle's, where nothing is simulated), with the
/// scenario's experiment options (none: the defaults, flying on the EKF).
fn merge(task: &TaskFile, world: Option<&WorldFile>, sc: Option<&ScenarioFile>) -> Scenario {
    Scenario {
        name: sc.map_or(task.name.clone(), |s| s.name.clone()),
        description: sc.map_or(task.description.clone(), |s| s.description.clone()),
        duration_s: task.duration_s,
        params_dir: task.params_dir.clone(),
        vehicle: task.vehicle.clone(),
        arm: task.arm.clone(),
        ekf: task.ekf.clone(),
        control_rate_hz: task.control_rate_hz,
        mismatch: world.is_some_and(|w| w.mismatch),
        state_source: sc.map_or(StateSource::Ekf, |s| s.state_source),
        motion_integral: task.motion_integral,
        disturbance_rejection: task.disturbance_rejection,
        initial: task.initial.clone(),
        waypoint: task.waypoint.clone(),
        segment_times: task.segment_times,
        wind: world.map_or(WindParams::default(), |w| w.wind.clone()),
        workpiece: task.workpiece.iter().map(TaskWorkpiece::nominal).collect(),
        bodies: world.map_or(Vec::new(), |w| w.workpiece.clone()),
        virtual_disturbance: task.virtual_disturbance.clone(),
        estimator: sc.map_or(EstimatorOptions::default(), |s| s.estimator.clone()),
        evaluation: sc.and_then(|s| s.evaluation.clone()),
    }
}

fn resolve_merged(path: &Path, task_path: &Path, files: Vec<(String, String)>, scenario: Scenario) -> Result<Resolved, ParamError> {
    let dir = task_path.parent().unwrap_or(Path::new(".")).join(&scenario.params_dir);
    let mut params = Vec::new();
    let vehicle = load_with_text(&dir.join(&scenario.vehicle), &mut params)?;
    let arm = load_with_text(&dir.join(&scenario.arm), &mut params)?;
    let sensors = load_with_text(&dir.join("sensors.toml"), &mut params)?;
    let plant: PlantParams = load_with_text(&dir.join("plant.toml"), &mut params)?;
    let controller = load_with_text(&dir.join("controller.toml"), &mut params)?;
    let estimation = load_with_text(&dir.join(&scenario.ekf), &mut params)?;
    let compare_estimation = match &scenario.estimator.compare_ekf {
        Some(f) => Some(load_with_text(&dir.join(f), &mut params)?),
        None => None,
    };
    let ratio = plant.integration.rate_hz / scenario.control_rate_hz;
    if (ratio - ratio.round()).abs() > 1e-9 {
        return Err(error(task_path, "control_rate_hz", format!("must divide the plant rate ({} Hz)", plant.integration.rate_hz)));
    }
    let reference = check_task(&scenario, &vehicle, &arm, &plant).map_err(|e| error(task_path, &e.key, e.msg))?;
    Ok(Resolved { path: path.to_path_buf(), files, scenario, vehicle, arm, sensors, plant, controller, estimation, compare_estimation, param_files: params, reference })
}

/// How far below the ground (z = 0) a foot may be at the start or at a waypoint (m): the
/// landing waypoints put the feet at 0 within the scenario files' rounding.
const GROUND_TOLERANCE_M: f64 = 0.01;

/// How finely the arm's path is checked against its workspace (s).
const TOOL_CHECK_STEP_S: f64 = 0.01;

/// Plans the task and refuses what the vehicle cannot do: a tool target the arm cannot reach
/// (anywhere along the way, not only at the waypoints), a tool target for the stick, a push the
/// rotors cannot make at the waypoint's attitude, a waypoint that puts the body or a rotor
/// inside a workpiece, and a start or a waypoint with a foot of the legs below the ground.
fn check_task(sc: &Scenario, vehicle: &VehicleParams, arm_p: &ArmParams, plant: &PlantParams) -> Result<TaskReference, KeyError> {
    let arm = Arm::new(arm_p);
    let home = arm.home();
    let normals: Vec<V3> = sc.workpiece.iter().map(|w| quat_from_wxyz(&w.q_wp) * V3::z()).collect();
    let reference = TaskReference::new(&sc.waypoint, home.tip_b, &normals, sc.segment_times).map_err(|e| KeyError { key: "waypoint".into(), msg: e.to_string() })?;
    let is_stick = matches!(arm.kind, ArmKind::Stick(_));
    for (i, w) in sc.waypoint.iter().enumerate() {
        if is_stick && w.tool_b_m.is_some() {
            return Err(KeyError { key: format!("waypoint[{i}].tool_b_m"), msg: "the stick arm has no joints: its tool cannot be moved".into() });
        }
        if w.pass_through && (i == 0 || i + 1 == sc.waypoint.len()) {
            return Err(KeyError { key: format!("waypoint[{i}].pass_through"), msg: "the first and last waypoints are always stops".into() });
        }
    }
    if !is_stick {
        let (t0, t1) = reference.span_s();
        let n = ((t1 - t0) / TOOL_CHECK_STEP_S).ceil() as usize;
        for k in 0..=n {
            let t = (t0 + k as f64 * TOOL_CHECK_STEP_S).min(t1);
            let sp = reference.sample(t);
            if let Err(e) = arm.joints_for_tip(&sp.tool_b) {
                let i = (sp.segment + 1).min(sc.waypoint.len() - 1);
                let tb = sp.tool_b;
                return Err(KeyError { key: format!("waypoint[{i}].tool_b_m"), msg: format!("at t = {t:.2} s the tool target [{:.3}, {:.3}, {:.3}] m is out of reach: {e}", tb.x, tb.y, tb.z) });
            }
        }
    }
    let airframe = Airframe::new(vehicle);
    let mp = mass_properties(vehicle, &omav_models::vehicle::airframe_inertia(vehicle), &arm, &home);
    let g = vehicle.geometry.clone();
    let surfaces: Vec<Surface> = sc.workpiece.iter().map(|w| Surface::from_spec(w, &plant.contact)).collect();
    // The lowest foot's height at a pose: below the ground (z = 0) by more than
    // GROUND_TOLERANCE_M is refused (the vehicle would start, or be sent, into the floor).
    let lowest_foot = |p: &V3, q: &Quat| g.leg_feet_b_m.iter().map(|f| (p + q * V3::from(*f)).z).fold(f64::INFINITY, f64::min);
    let q0 = Quat::from_euler_angles(0.0, 0.0, sc.initial.yaw_deg.to_radians());
    let z0 = lowest_foot(&V3::from(sc.initial.position_w_m), &q0);
    if z0 < -GROUND_TOLERANCE_M {
        return Err(KeyError { key: "initial.position_w_m".into(), msg: format!("puts the legs' feet {:.3} m below the ground (resting on them: z = {:.3} m)", -z0, sc.initial.position_w_m[2] - z0) });
    }
    for (i, w) in sc.waypoint.iter().enumerate() {
        let q = Quat::from_euler_angles(w.rpy_deg[0].to_radians(), w.rpy_deg[1].to_radians(), w.rpy_deg[2].to_radians());
        let p = V3::from(w.position_w_m);
        let z = lowest_foot(&p, &q);
        if z < -GROUND_TOLERANCE_M {
            return Err(KeyError { key: format!("waypoint[{i}].position_w_m"), msg: format!("puts a foot of the legs {:.3} m below the ground", -z) });
        }
        for (j, s) in surfaces.iter().enumerate() {
            let mut part = s.sphere_touches(&p, g.body_radius_m).then_some("body".to_string());
            for a in 0..6 {
                let c = p + q * airframe.arm_pos_b[a];
                if part.is_none() && s.sphere_touches(&c, g.rotor_radius_m) {
                    part = Some(format!("rotor pair {a}"));
                }
            }
            if let Some(part) = part {
                return Err(KeyError { key: format!("waypoint[{i}].position_w_m"), msg: format!("puts the vehicle's {part} inside workpiece {j}") });
            }
        }
        if let (Some(j), true) = (w.workpiece, w.force_n > 0.0) {
            let tip_b = if is_stick { home.tip_b } else { reference.sample(w.time_s).tool_b };
            check_torque_push(i, j, &sc.workpiece[j], &p, &q, &tip_b, &mp.cog_b, w.force_n)?;
            // Static balance at the waypoint's attitude: the rotors hold the weight and the
            // surface's push back (+z_P f at the tool tip), force and torque about the COG.
            let n_w = quat_from_wxyz(&sc.workpiece[j].q_wp) * V3::z();
            let f_contact_b = q.inverse() * (n_w * w.force_n);
            let weight_b = q.inverse() * V3::new(0.0, 0.0, -mp.mass_kg * omav_models::math::GRAVITY_MPS2);
            let f = -(f_contact_b + weight_b);
            let tau = -(home.tip_b - mp.cog_b).cross(&f_contact_b);
            let al = airframe.allocate(&Wrench::new(f.x, f.y, f.z, tau.x, tau.y, tau.z), &[0.0; 6]);
            if al.saturated_mask != 0 {
                return Err(KeyError {
                    key: format!("waypoint[{i}].force_n"),
                    msg: format!("pushing {} N on workpiece {j} at this attitude needs more than the rotors give (arms clipped: mask {:#08b})", w.force_n, al.saturated_mask),
                });
            }
        }
    }
    // The whole reference within what the rotors give: at every sample the force for the
    // reference's acceleration against gravity and the surface's push back, with the push's
    // torque about the COG, at the reference attitude (the angular acceleration is left out:
    // the attitude profiles are slow next to the rotors' torque).
    let (t0, t1) = reference.span_s();
    let n = ((t1 - t0) / LIMIT_CHECK_STEP_S).ceil() as usize;
    for k in 0..=n {
        let t = (t0 + k as f64 * LIMIT_CHECK_STEP_S).min(t1);
        let sp = reference.sample(t);
        let q_inv = sp.q_wr.inverse();
        let f_contact_b = q_inv * (-sp.push_w);
        let f = q_inv * ((sp.accel_w - V3::new(0.0, 0.0, -omav_models::math::GRAVITY_MPS2)) * mp.mass_kg) - f_contact_b;
        let tau = -(sp.tool_b - mp.cog_b).cross(&f_contact_b);
        let al = airframe.allocate(&Wrench::new(f.x, f.y, f.z, tau.x, tau.y, tau.z), &[0.0; 6]);
        if al.saturated_mask != 0 {
            let i = (sp.segment + 1).min(sc.waypoint.len() - 1);
            let a = sp.accel_w.norm();
            return Err(KeyError {
                key: format!("waypoint[{i}].time_s"),
                msg: format!("at t = {t:.2} s the reference needs {a:.2} m/s² with a {:.1} N push, more than the rotors give (arms clipped: mask {:#08b})", sp.push_w.norm(), al.saturated_mask),
            });
        }
    }
    Ok(reference)
}

/// How finely the reference is checked against the rotors' limits (s).
const LIMIT_CHECK_STEP_S: f64 = 0.02;

/// How far a push made through the attitude may plan the tool tip into its surface (m): the
/// reference attitude is the contact's geometry (the tip on the surface), and the guarded
/// turn (omav_control::hybrid) makes the contact; a reference that overshoots it is a push
/// made by the attitude loop's error, not by the force loop.
pub const TORQUE_PUSH_OVERSHOOT_M: f64 = 0.003;

/// A push that is not along the tool's axis χ (ζ ≠ χ, eq. 31–33) is made through the
/// attitude alone, which §3.1.3 allows only inside the safety region: the circle about the
/// COG whose radius is the tool tip's distance (Fig. 3). There the tool meets the surface
/// before any other part of the vehicle can; farther, the vehicle must turn the tool along
/// the surface's normal and push along χ. And the waypoint's attitude must be the contact's
/// geometry (the tip on the surface, within [`TORQUE_PUSH_OVERSHOOT_M`]), not one that
/// overshoots it: the error names the attitude that touches.
#[allow(clippy::too_many_arguments)]
fn check_torque_push(i: usize, j: usize, wp: &WorkpieceSpec, p: &V3, q: &Quat, tip_b: &V3, cog_b: &V3, force_n: f64) -> Result<(), KeyError> {
    let n_w = quat_from_wxyz(&wp.q_wp) * V3::z();
    let push_b = q.inverse() * (-n_w * force_n);
    if omav_control::dominant_axis(&push_b) == omav_control::dominant_axis(tip_b) {
        return Ok(());
    }
    let surface = V3::from(wp.position_w_m);
    let radius = (tip_b - cog_b).norm();
    let height = n_w.dot(&(p + q * cog_b - surface));
    if height > radius {
        return Err(KeyError {
            key: format!("waypoint[{i}].rpy_deg"),
            msg: format!(
                "pushes workpiece {j} off the tool's axis (through the attitude) with its surface {height:.3} m from the COG, outside the safety region (§3.1.3: the tool tip's {radius:.3} m): turn the tool along the surface's normal there"
            ),
        });
    }
    let depth = -n_w.dot(&(p + q * tip_b - surface));
    if depth > TORQUE_PUSH_OVERSHOOT_M {
        // The turn about a = χ × p that puts the tip on the surface, for the message.
        let a = (q * tip_b.cross(&push_b)).normalize();
        // Back along the turn in 0.01° steps (an error path, not a loop of the flight).
        let touch = (0..=9000).map(|k| (k as f64 * 0.01).to_radians()).map(|t| (t, Quat::from_scaled_axis(a * -t) * q)).find(|(_, qt)| -n_w.dot(&(p + qt * tip_b - surface)) <= 0.0);
        let hint = touch.map_or(String::new(), |(t, qt)| {
            let (r, pi, y) = qt.euler_angles();
            format!(" ({:.2}° less: rpy_deg = [{:.2}, {:.2}, {:.2}] puts it on the surface)", t.to_degrees(), r.to_degrees(), pi.to_degrees(), y.to_degrees())
        });
        return Err(KeyError {
            key: format!("waypoint[{i}].rpy_deg"),
            msg: format!("plans the tool tip {:.1} mm into workpiece {j}: a push through the attitude has the contact's geometry as its reference{hint}", depth * 1e3),
        });
    }
    Ok(())
}

/// Plant ticks per control step.
pub fn control_period(res: &Resolved) -> u64 {
    (res.plant.integration.rate_hz / res.scenario.control_rate_hz).round() as u64
}

/// The task's time at the end of its takeoff: a task's first segment is its takeoff (from
/// where the vehicle stands to its first waypoint in the air), which `omav ctl takeoff`
/// flies and holds at the end of before `start`.
pub fn takeoff_end_s(res: &Resolved) -> f64 {
    let w = &res.scenario.waypoint;
    w.get(1).or(w.first()).map_or(0.0, |w| w.time_s)
}

/// Plant ticks in the scenario.
pub fn n_ticks(res: &Resolved) -> u64 {
    (res.scenario.duration_s * res.plant.integration.rate_hz).round() as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    fn deploy() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy")
    }

    fn files(dir: &str) -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(deploy().join(dir)).unwrap().map(|e| e.unwrap().path()).filter(|p| p.extension().is_some_and(|e| e == "toml")).collect();
        v.sort();
        v
    }

    /// The vehicle's sensors lay their keys over the task's sensors.toml and nothing else; a
    /// key sensors.toml does not have, or a value out of its range, is an error naming the
    /// file and the key.
    #[test]
    fn the_vehicles_sensors_replace_the_tasks_key_by_key() {
        let task = deploy().join("tasks/static_push.toml");
        let base = resolve(&task).unwrap();
        let nuc = resolve(&task).and_then(|r| r.with_sensors(&deploy().join("params/sensors_nuc.toml"))).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!((base.sensors.mocap.rate_hz, nuc.sensors.mocap.rate_hz), (100.0, 200.0));
        let mut same = nuc.sensors.clone();
        same.mocap.rate_hz = base.sensors.mocap.rate_hz;
        assert_eq!(same, base.sensors, "only the rate changed");
        assert!(nuc.param_files.iter().any(|(n, _)| n == "sensors_nuc.toml"), "the log's metadata has the file");
        let dir = std::env::temp_dir().join(format!("omav-sensors-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for (text, key) in [("[mocap]\nrate_hs = 200.0\n", "mocap.rate_hs"), ("[mocap]\nrate_hz = 0.0\n", "mocap.rate_hz"), ("[sonar]\nrate_hz = 10.0\n", "sonar")] {
            let f = dir.join("sensors.toml");
            std::fs::write(&f, text).unwrap();
            let e = resolve(&task).unwrap().with_sensors(&f).unwrap_err();
            assert_eq!((e.file.as_path(), e.key.as_str()), (f.as_path(), key), "{e}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn every_shipped_scenario_is_a_task_in_a_world_and_every_task_flies_alone() {
        let scenarios = files("scenarios");
        assert!(scenarios.len() >= 10);
        for p in &scenarios {
            let r = resolve_simulated(p).unwrap_or_else(|e| panic!("{e}"));
            // The log carries all three files.
            assert_eq!(r.files.len(), 3, "{}", p.display());
            // Each task workpiece is a world body of its name.
            for w in &r.scenario.workpiece {
                assert!(r.scenario.bodies.iter().any(|b| b.name == w.name), "{}: {}", p.display(), w.name);
            }
            // The task alone (the vehicle's view) plans the same reference, in an empty world.
            let alone = resolve(&task_path(p).unwrap()).unwrap();
            assert_eq!(alone.scenario.waypoint, r.scenario.waypoint);
            assert_eq!(alone.scenario.workpiece, r.scenario.workpiece);
            assert!(alone.scenario.bodies.is_empty() && !alone.scenario.mismatch && alone.scenario.wind == WindParams::default());
            assert!(resolve_simulated(&task_path(p).unwrap()).is_err(), "a task alone is not a simulation");
        }
        for p in files("tasks") {
            assert_eq!(file_kind(&std::fs::read_to_string(&p).unwrap()), FileKind::Task, "{}", p.display());
            resolve(&p).unwrap_or_else(|e| panic!("{e}"));
        }
        for p in files("worlds") {
            assert_eq!(file_kind(&std::fs::read_to_string(&p).unwrap()), FileKind::World, "{}", p.display());
            let e = resolve(&p).unwrap_err();
            assert!(e.to_string().contains("a world file"), "{e}");
        }
    }

    #[test]
    fn the_plant_touches_the_worlds_body_where_the_controller_pushes_on_the_tasks_frame() {
        // A world whose wall stands 2 cm behind the task's nominal wall: the bodies are the
        // world's, the workpiece the controller's reference names is the task's.
        let dir = std::env::temp_dir().join(format!("omav-scenario-offset-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let world = std::fs::read_to_string(deploy().join("worlds/wall.toml")).unwrap().replace("position_w_m = [1.56, 0.0, 1.0]", "position_w_m = [1.58, 0.0, 1.0]");
        let w = dir.join("offset.toml");
        std::fs::write(&w, world).unwrap();
        let s = dir.join("scenario.toml");
        std::fs::write(&s, scenario_text(&deploy().join("tasks/static_push.toml"), &w).unwrap()).unwrap();
        let r = resolve_simulated(&s).unwrap_or_else(|e| panic!("{e}"));
        // A wall 10 cm off is not the one the task was planned for: refused, naming it.
        let far = dir.join("far.toml");
        std::fs::write(&far, std::fs::read_to_string(&w).unwrap().replace("[1.58, 0.0, 1.0]", "[1.66, 0.0, 1.0]")).unwrap();
        std::fs::write(&s, scenario_text(&deploy().join("tasks/static_push.toml"), &far).unwrap()).unwrap();
        let e = resolve_simulated(&s).unwrap_err().to_string();
        std::fs::remove_dir_all(&dir).ok();
        assert!(e.contains("far.toml") && e.contains("workpiece[0]") && e.contains("\"wall\" stands more than"), "{e}");
        assert_eq!(r.scenario.name, "static_push in offset");
        assert_eq!(r.scenario.workpiece[0].position_w_m, [1.56, 0.0, 1.0]);
        assert_eq!(r.scenario.bodies[0].position_w_m, [1.58, 0.0, 1.0]);
        assert!(r.scenario.mismatch);
    }
}
