//! The manifest (`deploy/sim.toml`, `deploy/nuc.toml`): which services run, with which
//! arguments, CPU and priority, what each publishes and subscribes, each topic's type, size,
//! rate and deadline, and what happens when a service fails. Checked once at launch; every
//! error names the file and the key.

use omav_models::params::{load_toml, within, Check, KeyError, ParamError, ParamErrorKind};
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// Services a manifest may list.
pub const MAX_MANIFEST_SERVICES: usize = 16;
/// The longest restart backoff (ms).
pub const MAX_BACKOFF_MS: f64 = 2000.0;
/// Topics the supervisor (`omav up`) publishes: a service may subscribe to them.
pub const SUPERVISOR_PUBLISHES: [&str; 2] = ["system/mode", "system/health"];

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub run: RunSection,
    pub service: Vec<ServiceEntry>,
    pub topic: Vec<TopicEntry>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSection {
    /// Scenario run when `omav up` is given none (relative to the manifest): a task in a
    /// simulated world. One of `scenario` and `task`.
    #[serde(default)]
    pub scenario: Option<String>,
    /// Task flown when `omav up` is given none (relative to the manifest): the vehicle's
    /// (source = "hardware"), where the world is the real one. One of `scenario` and `task`.
    #[serde(default)]
    pub task: Option<String>,
    /// Where the drivers' frames come from: "sim" (the plant's `hw/*` topics), "sim-wire"
    /// (the plant's emulated devices on the wire protocols) or "hardware" (the devices each
    /// driver's `--device` names; no plant: the clock service keeps the set's time).
    pub source: String,
    /// MAVLink 2 message signing: a key file (64 hex digits, mode 0600; relative to the
    /// manifest) with which every MAVLink endpoint signs what it sends and without which
    /// nothing it receives is taken. None: unsigned (a link that never leaves the machine).
    #[serde(default)]
    pub mavlink_key: Option<String>,
    /// The set is flown by the operator's commands (`omav ctl`): it never arms or starts its
    /// task by itself (the vehicle). False: the task flies on its own (simulation; `omav up
    /// --operator` sets it).
    #[serde(default)]
    pub operator: bool,
    /// The vehicle's own sensors where they differ from the task's `sensors.toml` (relative
    /// to the manifest; `omav_flight::Resolved::with_sensors`): Motive's camera rate is the
    /// vehicle's, not the task's. The sensor topics' rates must agree with the result.
    #[serde(default)]
    pub sensors: Option<String>,
    /// The ground link's configuration (relative to the manifest; services/ground-link's
    /// `config`), for a set with a `ground-link` service.
    #[serde(default)]
    pub ground_link: Option<String>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Criticality {
    /// Its loss is a failsafe (system/mode FAILSAFE).
    Critical,
    /// Its loss leaves the set flying with less (a driver: DEGRADED).
    Degraded,
    /// Its loss costs no flight function (the recorder: DEGRADED).
    Optional,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Restart {
    Never,
    OnFailure,
}

fn event_wait() -> String {
    "event".into()
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServiceEntry {
    pub name: String,
    /// Extra arguments to `omav service NAME`.
    #[serde(default)]
    pub args: Vec<String>,
    /// Its loop rate (Hz), for the record and the deadline check.
    pub rate_hz: f64,
    pub criticality: Criticality,
    pub restart: Restart,
    /// First restart after this long (ms), doubled for each further restart (at most
    /// [`MAX_BACKOFF_MS`]).
    pub restart_backoff_ms: f64,
    /// Restarts allowed in a run; past them the service stays down.
    pub max_restarts: u32,
    /// Silent (no heartbeat) this long, alive: stalled (ms). Its loop beats every 10 ms.
    pub stall_ms: f64,
    /// CPU to pin it to (None: any).
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority 1–99 (0: the normal scheduler).
    pub priority: u8,
    /// Nice value under the normal scheduler (−20..19; 0 = default): the recorder yields to
    /// the flight chain with a positive one.
    #[serde(default)]
    pub nice: i8,
    /// The normal scheduler's slice for its threads (µs, 100–100000; absent: the kernel's,
    /// ≈ 3 ms here): a short one lets its wake-ups preempt a longer-sliced task at once
    /// (docs/runtime.md "Slices"). Ignored under SCHED_FIFO (`priority` > 0: an overlay
    /// that schedules the set as the vehicle's), which has no slice.
    #[serde(default)]
    pub slice_us: Option<u32>,
    /// How its loop waits between inputs: "event" (the default: it sleeps until woken),
    /// "spin" (never sleeps: for a loop alone on an isolated core) or "spin-then-event:US"
    /// (spins that long after each wake-up). docs/runtime.md "Wait strategies".
    #[serde(default = "event_wait")]
    pub wait: String,
    pub publishes: Vec<String>,
    pub subscribes: Vec<String>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TopicEntry {
    pub name: String,
    /// The payload's type name and size: checked against the code's.
    #[serde(rename = "type")]
    pub type_name: String,
    pub size_bytes: usize,
    pub rate_hz: f64,
    /// A gap longer than this between two samples is a deadline miss (ms).
    pub deadline_ms: f64,
    /// The most samples a second `omav view` sends a viewer of this topic (Hz; its
    /// `DEFAULT_VIEW_HZ` where absent): a viewer of the 1 kHz chain needs a fraction of it.
    #[serde(default)]
    pub view_hz: Option<f64>,
}

impl ServiceEntry {
    /// Its `slice_us` in ns, as the scheduler takes it.
    pub fn slice_ns(&self) -> Option<u64> {
        self.slice_us.map(|us| us as u64 * 1000)
    }
}

impl Check for Manifest {
    fn check(&self) -> Result<(), KeyError> {
        if self.service.is_empty() || self.service.len() > MAX_MANIFEST_SERVICES {
            return Err(KeyError { key: "service".into(), msg: format!("between 1 and {MAX_MANIFEST_SERVICES} services") });
        }
        for (i, s) in self.service.iter().enumerate() {
            let k = |key: &str| format!("service[{i}].{key}");
            if crate::Service::from_name(&s.name).is_err() {
                return Err(KeyError { key: k("name"), msg: format!("no service `{}` (there are: {})", s.name, crate::Service::names()) });
            }
            if self.service[..i].iter().any(|o| o.name == s.name) {
                return Err(KeyError { key: k("name"), msg: format!("`{}` is listed twice", s.name) });
            }
            within(&k("rate_hz"), s.rate_hz, 0.1, 10_000.0)?;
            within(&k("restart_backoff_ms"), s.restart_backoff_ms, 0.0, MAX_BACKOFF_MS)?;
            within(&k("stall_ms"), s.stall_ms, 20.0, 10_000.0)?;
            omav_runtime::WaitStrategy::parse(&s.wait).map_err(|msg| KeyError { key: k("wait"), msg })?;
            if !(-20..=19).contains(&s.nice) {
                return Err(KeyError { key: k("nice"), msg: format!("nice values are -20..19 (got {})", s.nice) });
            }
            if let (Some(us), Some(ns)) = (s.slice_us, s.slice_ns()) {
                if !(omav_runtime::SLICE_NS_MIN..=omav_runtime::SLICE_NS_MAX).contains(&ns) {
                    return Err(KeyError { key: k("slice_us"), msg: format!("a slice is 100-100000 us, the kernel's bounds (got {us})") });
                }
            }
            if s.priority > 99 {
                return Err(KeyError { key: k("priority"), msg: format!("SCHED_FIFO priorities are 1-99, 0 = normal (got {})", s.priority) });
            }
            for (j, t) in s.publishes.iter().chain(&s.subscribes).enumerate() {
                if !self.topic.iter().any(|e| &e.name == t) {
                    return Err(KeyError { key: k(&format!("publishes/subscribes[{j}]")), msg: format!("topic `{t}` is not declared in [[topic]]") });
                }
            }
            for (j, t) in s.subscribes.iter().enumerate() {
                if !SUPERVISOR_PUBLISHES.contains(&t.as_str()) && !self.service.iter().any(|o| o.name != s.name && o.publishes.contains(t)) {
                    return Err(KeyError { key: k(&format!("subscribes[{j}]")), msg: format!("nothing in the manifest publishes `{t}`") });
                }
            }
        }
        // Who keeps the set's time: the plant in simulation, the clock service on the vehicle.
        let source = crate::SourceKind::parse(&self.run.source).map_err(|e| KeyError { key: "run.source".into(), msg: e.to_string() })?;
        let has = |n: crate::Service| self.service.iter().any(|s| s.name == n.name());
        match (source, has(crate::Service::Plant), has(crate::Service::Clock)) {
            (crate::SourceKind::Hardware, true, _) => {
                return Err(KeyError { key: "run.source".into(), msg: "`hardware` is the vehicle's set: no plant runs in it (the plant is the rig's, `omav hil`)".into() })
            }
            (crate::SourceKind::Hardware, false, false) => {
                return Err(KeyError { key: "run.source".into(), msg: "`hardware` needs the `clock` service: without the plant nothing else keeps the set's time".into() })
            }
            (crate::SourceKind::Sim | crate::SourceKind::SimWire, _, true) => {
                return Err(KeyError { key: "run.source".into(), msg: format!("`{}`: the plant keeps the set's time; the `clock` service is the vehicle's (`hardware`)", self.run.source) })
            }
            _ => {}
        }
        for (i, t) in self.topic.iter().enumerate() {
            let k = |key: &str| format!("topic[{i}].{key}");
            let Some(info) = omav_messages::topics::find(&t.name) else {
                return Err(KeyError { key: k("name"), msg: format!("no topic `{}` in the message set", t.name) });
            };
            if info.type_name != t.type_name {
                return Err(KeyError { key: k("type"), msg: format!("`{}` carries {}, not {}", t.name, info.type_name, t.type_name) });
            }
            if info.size_bytes != t.size_bytes {
                return Err(KeyError { key: k("size_bytes"), msg: format!("{} is {} bytes, not {}", info.type_name, info.size_bytes, t.size_bytes) });
            }
            within(&k("rate_hz"), t.rate_hz, 0.0, 10_000.0)?;
            within(&k("deadline_ms"), t.deadline_ms, 0.1, 60_000.0)?;
            if let Some(v) = t.view_hz {
                within(&k("view_hz"), v, 0.1, 1_000.0)?;
            }
        }
        Ok(())
    }
}

/// A manifest read and checked, with the scenario's path resolved.
#[derive(Debug, Clone)]
pub struct LoadedManifest {
    pub path: PathBuf,
    pub manifest: Manifest,
    /// What the set flies when `omav up` names nothing: `run.scenario` or `run.task`.
    pub scenario: PathBuf,
    /// `run.mavlink_key`, relative to the manifest, read and checked.
    pub mavlink_key: Option<PathBuf>,
    /// `run.sensors`, relative to the manifest (it exists; its keys are checked against the
    /// task's sensors when the set resolves its task).
    pub sensors: Option<PathBuf>,
    /// `run.ground_link`, relative to the manifest (checked by `omav up`, which knows the
    /// link's format).
    pub ground_link: Option<PathBuf>,
}

/// An overlay of a manifest (`omav up --overlay`): what one place changes of a set that is
/// otherwise unchanged, the vehicle's manifest on the rig (`deploy/hil.toml`: the rig's tty
/// and interfaces in place of the vehicle's devices). Per service, by name: its `args`, `cpu`
/// or `priority`; nothing else (a set's topics, policies and deadlines are the manifest's).
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Overlay {
    #[serde(default)]
    pub service: std::collections::BTreeMap<String, ServiceOverlay>,
}

#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServiceOverlay {
    pub args: Option<Vec<String>>,
    pub cpu: Option<usize>,
    pub priority: Option<u8>,
}

impl Check for Overlay {
    fn check(&self) -> Result<(), KeyError> {
        for name in self.service.keys() {
            if crate::Service::from_name(name).is_err() {
                return Err(KeyError { key: format!("service.{name}"), msg: format!("no service `{name}` (there are: {})", crate::Service::names()) });
            }
        }
        Ok(())
    }
}

/// Reads a manifest and applies an overlay to it; the result is checked as a whole (an
/// error from the overlay's change names the overlay's file and key).
pub fn load_with(path: &Path, overlay: Option<&Path>) -> Result<LoadedManifest, ParamError> {
    let mut m = load(path)?;
    let Some(op) = overlay else { return Ok(m) };
    let o: Overlay = load_toml(op)?;
    let err = |key: String, msg: String| ParamError { file: op.to_path_buf(), key, kind: ParamErrorKind::OutOfRange(msg) };
    for (name, so) in &o.service {
        let Some(s) = m.manifest.service.iter_mut().find(|s| &s.name == name) else {
            return Err(err(format!("service.{name}"), format!("{} has no service `{name}`", path.display())));
        };
        if let Some(a) = &so.args {
            s.args = a.clone();
        }
        if so.cpu.is_some() {
            s.cpu = so.cpu;
        }
        if let Some(p) = so.priority {
            s.priority = p;
        }
    }
    m.manifest.check().map_err(|k| err(k.key, format!("{} with this overlay: {}", path.display(), k.msg)))?;
    Ok(m)
}

pub fn load(path: &Path) -> Result<LoadedManifest, ParamError> {
    let manifest: Manifest = load_toml(path)?;
    let (key, file) = match (&manifest.run.scenario, &manifest.run.task) {
        (Some(s), None) => ("run.scenario", s),
        (None, Some(t)) => ("run.task", t),
        _ => {
            return Err(ParamError {
                file: path.to_path_buf(),
                key: "run".into(),
                kind: ParamErrorKind::OutOfRange("one of `scenario` (a task in a simulated world) and `task` (the vehicle's)".into()),
            })
        }
    };
    let scenario = path.parent().unwrap_or(Path::new(".")).join(file);
    if !scenario.exists() {
        return Err(ParamError { file: path.to_path_buf(), key: key.into(), kind: ParamErrorKind::OutOfRange(format!("{} does not exist", scenario.display())) });
    }
    let mavlink_key = manifest.run.mavlink_key.as_ref().map(|k| path.parent().unwrap_or(Path::new(".")).join(k));
    if let Some(k) = &mavlink_key {
        crate::wire::read_signing_key(k).map_err(|e| ParamError { file: path.to_path_buf(), key: "run.mavlink_key".into(), kind: ParamErrorKind::OutOfRange(e.to_string()) })?;
    }
    let sensors = manifest.run.sensors.as_ref().map(|f| path.parent().unwrap_or(Path::new(".")).join(f));
    if let Some(f) = sensors.as_ref().filter(|f| !f.is_file()) {
        return Err(ParamError { file: path.to_path_buf(), key: "run.sensors".into(), kind: ParamErrorKind::OutOfRange(format!("{} does not exist", f.display())) });
    }
    let ground_link = manifest.run.ground_link.as_ref().map(|f| path.parent().unwrap_or(Path::new(".")).join(f));
    Ok(LoadedManifest { path: path.to_path_buf(), manifest, scenario, mavlink_key, sensors, ground_link })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn deploy(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy").join(name)
    }

    /// deploy/sim-rt.toml schedules the simulated set as the vehicle's computer does: the
    /// flight chain on CPU 1 under SCHED_FIFO, the plant alone at the top of CPU 0 with the
    /// trajectory below it, the recorder at its normal priority; nothing else of sim.toml
    /// changes (services, topics, deadlines, policies).
    #[test]
    fn the_real_time_overlay_changes_only_where_and_how_the_services_run() {
        let base = load(&deploy("sim.toml")).unwrap_or_else(|e| panic!("{e}")).manifest;
        let rt = load_with(&deploy("sim.toml"), Some(&deploy("sim-rt.toml"))).unwrap_or_else(|e| panic!("{e}")).manifest;
        let chain = ["ft-driver", "imu-driver", "mocap-driver", "ekf", "controller", "actuator-bridge"];
        let top = rt.service.iter().map(|s| s.priority).max().unwrap();
        for (a, b) in base.service.iter().zip(&rt.service) {
            assert_eq!((a.cpu, a.priority), (None, 0), "sim.toml: {} on the normal scheduler", a.name);
            match b.name.as_str() {
                n if chain.contains(&n) => assert!(b.cpu == Some(1) && b.priority > 0, "{n}: {:?} {}", b.cpu, b.priority),
                "plant" => assert!(b.cpu == Some(0) && b.priority == top, "the plant: {:?} {}", b.cpu, b.priority),
                "recorder" => assert_eq!((b.cpu, b.priority), (None, 0)),
                _ => assert!(b.priority < rt.service.iter().filter(|s| chain.contains(&s.name.as_str())).map(|s| s.priority).min().unwrap(), "{}", b.name),
            }
            let (mut a2, mut b2) = (a.clone(), b.clone());
            (a2.cpu, a2.priority, b2.cpu, b2.priority) = (None, 0, None, 0);
            assert_eq!(a2, b2, "only cpu and priority differ");
        }
        assert_eq!((base.run, base.topic), (rt.run, rt.topic));
    }

    /// A slice outside the kernel's 100 µs–100 ms is refused with its key; sim.toml gives the
    /// plant and the flight chain the shortest, the recorder the kernel's.
    #[test]
    fn a_slice_outside_the_kernels_bounds_is_refused_by_its_key() {
        let base = load(&deploy("sim.toml")).unwrap_or_else(|e| panic!("{e}")).manifest;
        for s in &base.service {
            assert_eq!(s.slice_us, (s.name != "recorder").then_some(100), "{}", s.name);
        }
        let text = std::fs::read_to_string(deploy("sim.toml")).unwrap();
        let bad = text.replacen("slice_us = 100", "slice_us = 50", 1);
        let dir = std::env::temp_dir().join(format!("omav-slice-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // The scenario path is the manifest's own relative one: beside the copy, the same file.
        std::fs::write(dir.join("sim.toml"), bad.replace("scenarios/hover.toml", deploy("scenarios/hover.toml").to_str().unwrap())).unwrap();
        let e = load(&dir.join("sim.toml")).err().map(|e| e.to_string()).unwrap_or_default();
        std::fs::remove_dir_all(&dir).ok();
        assert!(e.contains("service[0].slice_us") && e.contains("100-100000"), "{e}");
    }
}
