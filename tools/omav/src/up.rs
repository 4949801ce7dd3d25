//! `omav up`: the supervisor. Reads and checks the manifest, spawns every service as its own
//! process (`omav service NAME ...`), gathers the figures from the topics while they run,
//! stops them cleanly (SIGTERM, then SIGKILL past a grace time), and checks that no process
//! and no iceoryx2 service is left behind.

use anyhow::{bail, Context, Result};
use omav_kit::{counters, manifest, Service, ServiceArgs, SourceKind};
use omav_supervisor::watch::{self as supervisor, Exit};
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

/// How long a service may take to exit after its work is done, or after SIGTERM.
const GRACE: Duration = Duration::from_secs(10);

pub struct UpOptions {
    pub manifest: PathBuf,
    /// Changes to the manifest's services' args, cpu or priority (`deploy/hil.toml`).
    pub overlay: Option<PathBuf>,
    /// What the set flies: a scenario, or a task alone (the vehicle's).
    pub scenario: Option<PathBuf>,
    pub duration_s: Option<f64>,
    pub seed: u64,
    pub lockstep: bool,
    pub json: bool,
    /// Check the manifest and the scenario, then stop.
    pub check: bool,
    /// Scripted faults, `ACTION:SERVICE@Ts[+Dms]` (kill, term, stop, delay), real time only.
    pub faults: Vec<String>,
    /// The set's namespace (default `up<PID>`).
    pub namespace: Option<String>,
    /// Adopt the running set of this namespace (its supervisor died).
    pub adopt: Option<String>,
    /// Fly by the operator's commands (`omav ctl`), not on its own.
    pub operator: bool,
    /// The lost-operator time (ms; 0: off): no command for this long in the air aborts.
    pub operator_lost_ms: f64,
    /// The figures against another run's truth: the rig's (`omav hil --namespace`), which
    /// plays the devices of this vehicle's set.
    pub truth_from: Option<String>,
    /// The ground link's configuration over the manifest's `run.ground_link`.
    pub ground_link: Option<PathBuf>,
}

/// A set to adopt: its parameters, read from its processes' command lines, and its pids in
/// manifest order.
struct Adoption {
    scenario: PathBuf,
    seed: u64,
    run_dir: PathBuf,
    duration_s: Option<f64>,
    /// The MAVLink signing key the set runs with (its `--mavlink-key`).
    mavlink_key: Option<PathBuf>,
    /// The set is flown by the operator (its `--operator`).
    operator: bool,
    /// The vehicle's sensors the set resolved its task with (its `--sensors`).
    sensors: Option<PathBuf>,
    pids: Vec<Option<u32>>,
}

fn find_adoption(ns: &str, m: &manifest::Manifest) -> Result<Adoption> {
    let found = supervisor::find_services(Some(ns)).context("cannot read /proc")?;
    let Some(first) = found.first() else { bail!("--adopt {ns}: no service of that set is running") };
    let arg = |k: &str| first.args.windows(2).find(|w| w[0] == k).map(|w| w[1].clone());
    anyhow::ensure!(!first.args.iter().any(|a| a == "--lockstep"), "--adopt {ns}: a lockstep set cannot be adopted (its plant waits on the dead supervisor's collector)");
    let scenario = PathBuf::from(arg("--scenario").context("--adopt: the set's command line has no --scenario")?);
    let seed = arg("--seed").and_then(|s| s.parse().ok()).unwrap_or(1);
    let run_dir = PathBuf::from(arg("--run-dir").context("--adopt: the set's command line has no --run-dir")?);
    let duration_s = arg("--duration").and_then(|s| s.parse().ok());
    let mavlink_key = arg("--mavlink-key").map(PathBuf::from);
    let operator = first.args.iter().any(|a| a == "--operator");
    let sensors = arg("--sensors").map(PathBuf::from);
    let pids = m.service.iter().map(|s| found.iter().find(|f| f.service == s.name).map(|f| f.pid)).collect();
    Ok(Adoption { scenario, seed, run_dir, duration_s, mavlink_key, operator, sensors, pids })
}

/// The manifest's sensor topics at the rates of the sensors the task resolved with (the plant
/// samples at those, the EKF times the streams' losses by them, preflight checks the topics'):
/// a vehicle whose Motive runs at another rate than its manifest says is an error naming the
/// topic, before anything starts.
fn sensor_rates_agree(m: &manifest::LoadedManifest, res: &omav_experiment::Resolved) -> Result<()> {
    let s = &res.sensors;
    use omav_messages::topics as t;
    let streams = [([t::HW_MOCAP.name, t::SENSORS_MOCAP.name], s.mocap.rate_hz), ([t::HW_IMU.name, t::SENSORS_IMU.name], s.imu.rate_hz), ([t::HW_FT.name, t::SENSORS_FT.name], s.ft.rate_hz)];
    for (topics, hz) in streams {
        for t in m.manifest.topic.iter().filter(|t| topics.contains(&t.name.as_str()) && t.rate_hz > 0.0) {
            anyhow::ensure!(
                (t.rate_hz - hz).abs() <= 1e-6 * hz,
                "{}: topic {} at {} Hz, but the sensors the task resolves with sample it at {hz} Hz{}",
                m.path.display(),
                t.name,
                t.rate_hz,
                match &m.sensors {
                    Some(f) => format!(" ({} over the task's sensors.toml)", f.display()),
                    None => " (the task's sensors.toml; a vehicle's own go in `run.sensors`)".into(),
                }
            );
        }
    }
    Ok(())
}

/// systemd's notify protocol (`Type=notify`, `WatchdogSec`): READY=1 once the set is up,
/// WATCHDOG=1 at a quarter of the watchdog period, from the supervisor's housekeeping loop
/// (so a hung supervisor is restarted). Nothing without `NOTIFY_SOCKET`.
struct SdNotify {
    sock: Option<(std::os::unix::net::UnixDatagram, std::os::unix::net::SocketAddr)>,
    ready: bool,
    period: Duration,
    last: Instant,
}

impl SdNotify {
    fn from_env() -> Self {
        use std::os::linux::net::SocketAddrExt;
        let sock = std::env::var("NOTIFY_SOCKET").ok().and_then(|p| {
            let addr = match p.strip_prefix('@') {
                Some(name) => std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes()).ok()?,
                None => std::os::unix::net::SocketAddr::from_pathname(&p).ok()?,
            };
            Some((std::os::unix::net::UnixDatagram::unbound().ok()?, addr))
        });
        let usec = std::env::var("WATCHDOG_USEC").ok().and_then(|u| u.parse::<u64>().ok()).unwrap_or(0);
        Self { sock, ready: false, period: Duration::from_micros(usec / 4), last: Instant::now() }
    }

    fn send(&self, msg: &str) {
        if let Some((s, a)) = &self.sock {
            let _ = s.send_to_addr(msg.as_bytes(), a);
        }
    }

    fn tick(&mut self) {
        if self.sock.is_none() {
            return;
        }
        if !self.ready {
            self.ready = true;
            self.send("READY=1");
        }
        if !self.period.is_zero() && self.last.elapsed() >= self.period {
            self.last = Instant::now();
            self.send("WATCHDOG=1");
        }
    }
}

/// A started service (lockstep mode).
struct Running {
    name: String,
    pid: u32,
}

fn watch(name: String, child: Child, tx: std::sync::mpsc::Sender<Exit>) -> Running {
    let pid = omav_supervisor::watch::watch_child(name.clone(), child, tx);
    Running { name, pid }
}

/// Waits for every child in `names` to end: until `deadline`, then SIGTERM, then after
/// [`GRACE`] SIGKILL. Returns their ends, in the order they came.
fn wait_all(children: &[Running], names: &[String], rx: &std::sync::mpsc::Receiver<Exit>, exits: &mut Vec<Exit>, deadline: Instant) {
    let pending = |exits: &Vec<Exit>| names.iter().filter(|n| !exits.iter().any(|e| &e.name == *n)).cloned().collect::<Vec<_>>();
    let mut stage = 0;
    let mut until = deadline;
    while !pending(exits).is_empty() {
        match rx.recv_timeout(until.saturating_duration_since(Instant::now()).max(Duration::from_millis(1))) {
            Ok(e) => exits.push(e),
            Err(_) if Instant::now() >= until => {
                let sig = if stage == 0 { omav_runtime::SIGTERM } else { omav_runtime::SIGKILL };
                for n in pending(exits) {
                    if let Some(r) = children.iter().find(|r| r.name == n) {
                        omav_runtime::signal(r.pid, sig);
                    }
                }
                stage += 1;
                until = Instant::now() + GRACE;
                if stage > 2 {
                    break;
                }
            }
            Err(_) => {}
        }
    }
}

/// Every service's end-of-run counters, read back typed.
struct RunCounters {
    /// The simulator's (none on the vehicle: its clock's instead).
    plant: Option<counters::Plant>,
    clock: Option<counters::Clock>,
    drivers: [counters::Driver; 3],
    /// The arm driver's (a set that has one: the vehicle's).
    arm: Option<counters::Driver>,
    ekf: counters::Ekf,
    trajectory: counters::Trajectory,
    bridge: counters::Bridge,
}

impl RunCounters {
    fn read(dir: &Path, source: SourceKind, arm_driver: bool) -> Result<Self, counters::CounterError> {
        let vehicle = source == SourceKind::Hardware;
        Ok(Self {
            plant: if vehicle { None } else { Some(counters::read(dir, Service::Plant)?) },
            clock: if vehicle { Some(counters::read(dir, Service::Clock)?) } else { None },
            drivers: [counters::read(dir, Service::FtDriver)?, counters::read(dir, Service::ImuDriver)?, counters::read(dir, Service::MocapDriver)?],
            arm: if arm_driver { Some(counters::read(dir, Service::ArmDriver)?) } else { None },
            ekf: counters::read(dir, Service::Ekf)?,
            trajectory: counters::read(dir, Service::Trajectory)?,
            bridge: counters::read(dir, Service::ActuatorBridge)?,
        })
    }

    /// (driver, estimator, bridge, arm) rejections, as the report counts them.
    fn rejections(&self) -> (u64, u64, u64, u64) {
        (self.drivers.iter().chain(self.arm.iter()).map(|d| d.rejections).sum(), self.ekf.rejected, self.bridge.rejections, self.plant.as_ref().map_or(0, |p| p.arm_rejections))
    }
}

/// The counters, or (a service that did not finish its run) the error, kept for the report:
/// the figures are printed, then the run fails.
fn read_counters(dir: &Path, source: SourceKind, arm_driver: bool) -> (Option<RunCounters>, Option<String>) {
    match RunCounters::read(dir, source, arm_driver) {
        Ok(c) => (Some(c), None),
        Err(e) => (None, Some(e.to_string())),
    }
}

pub fn up(o: &UpOptions) -> Result<()> {
    let m = manifest::load_with(&o.manifest, o.overlay.as_deref())?;
    // The rig's faults (a device unplugged) go to the plant; the others are the supervisor's.
    let unplugs = o.faults.iter().filter_map(|f| omav_kit::device::RigFault::parse(f)).collect::<std::result::Result<Vec<_>, _>>().map_err(|e| anyhow::anyhow!(e))?;
    let faults = o.faults.iter().filter(|f| omav_kit::device::RigFault::parse(f).is_none()).map(|f| supervisor::parse_fault(f).map_err(|e| anyhow::anyhow!(e))).collect::<Result<Vec<_>>>()?;
    anyhow::ensure!(faults.is_empty() || !o.lockstep, "--fault runs in real time only (a lockstep plant would wait for the killed service)");
    let adoption = match &o.adopt {
        Some(ns) => {
            anyhow::ensure!(!o.lockstep, "--adopt runs in real time only");
            Some(find_adoption(ns, &m.manifest)?)
        }
        None => None,
    };
    let scenario = adoption.as_ref().map(|a| a.scenario.clone()).or_else(|| o.scenario.clone()).unwrap_or_else(|| m.scenario.clone());
    // A set with a plant simulates the world: it flies a scenario, never a task alone.
    let res = if m.manifest.run.source == "hardware" { omav_experiment::resolve(&scenario)? } else { omav_experiment::scenario::resolve_simulated(&scenario)? };
    // A restarted service must resolve its task as its running peers did.
    let sensors = match &adoption {
        Some(a) => {
            let same = |x: &Option<PathBuf>| x.as_ref().map(|p| p.canonicalize().unwrap_or_else(|_| p.clone()));
            anyhow::ensure!(same(&a.sensors) == same(&m.sensors), "--adopt: the set runs with sensors {:?}, {} names {:?} (`run.sensors`)", a.sensors, o.manifest.display(), m.sensors);
            a.sensors.clone()
        }
        None => m.sensors.clone(),
    };
    let res = res.with_sensors_if(sensors.as_deref())?;
    sensor_rates_agree(&m, &res)?;
    let alone = res.flies_alone();
    let jointless = matches!(omav_models::Arm::new(&res.arm).kind, omav_models::ArmKind::Stick(_));
    check_on_this_machine(&m, jointless)?;
    let run_s = o.duration_s.unwrap_or(res.scenario.duration_s);
    for f in &faults {
        anyhow::ensure!(f.at_s < run_s, "--fault {}: at {} s, past the run's end ({run_s} s): it would never fire", f.spec, f.at_s);
    }
    for u in &unplugs {
        anyhow::ensure!(u.at_s < run_s, "--fault {}: at {} s, past the run's end ({run_s} s): it would never fire", u.to_arg(), u.at_s);
    }
    let operated = adoption.as_ref().map_or(o.operator || m.manifest.run.operator, |a| a.operator);
    anyhow::ensure!(!(operated && o.lockstep), "--operator runs in real time only (a lockstep run has no operator's time)");
    anyhow::ensure!(o.operator_lost_ms.is_finite() && o.operator_lost_ms >= 0.0, "--operator-lost-ms must be a time ≥ 0 (0: off)");
    // The ground link's configuration, checked before anything starts (its file and key named).
    let has_link = m.manifest.service.iter().any(|s| s.name == Service::GroundLink.name());
    let link_config = o.ground_link.clone().or_else(|| m.ground_link.clone());
    match (&link_config, has_link) {
        (Some(l), true) => {
            anyhow::ensure!(!o.lockstep, "{}: the ground link runs in real time only", o.manifest.display());
            let names: Vec<&str> = omav_messages::topics::all().iter().map(|t| t.name).collect();
            let l = std::path::absolute(l).with_context(|| format!("{}", l.display()))?;
            omav_svc_ground_link::config::load(&l, &names)?;
        }
        (None, true) => bail!("{}: the ground-link service needs its configuration: `run.ground_link` or `omav up --ground-link FILE`", o.manifest.display()),
        (Some(l), false) => bail!("--ground-link {}: {} has no ground-link service", l.display(), o.manifest.display()),
        (None, false) => {}
    }
    let link_config = link_config.map(|l| std::path::absolute(&l).unwrap_or(l));
    if o.check {
        println!(
            "{}: valid ({} services, {} topics); {} {} valid",
            o.manifest.display(),
            m.manifest.service.len(),
            m.manifest.topic.len(),
            if alone { "task" } else { "scenario" },
            scenario.display()
        );
        return Ok(());
    }
    let source_name = m.manifest.run.source.clone();
    anyhow::ensure!(!(o.lockstep && source_name != "sim"), "{}: `run.source = \"{source_name}\"` runs in real time only (the wire links are not stepped by the lockstep clock)", o.manifest.display());
    let source = SourceKind::parse(&source_name)?;
    anyhow::ensure!(
        unplugs.is_empty() || (source.wired() && !o.lockstep),
        "--fault unplug: and noise: need the wire protocols in real time (a sim-wire manifest): on the hw/* topics there is no device to act on"
    );
    let namespace = o.adopt.clone().or_else(|| o.namespace.clone()).unwrap_or_else(|| format!("up{}", std::process::id()));
    if adoption.is_none() && !supervisor::find_services(Some(&namespace)).unwrap_or_default().is_empty() {
        bail!("a set `{namespace}` is running already: `omav up --adopt {namespace}` takes it over");
    }
    let run_dir = adoption.as_ref().map(|a| a.run_dir.clone()).unwrap_or_else(|| run_dir_of(&namespace));
    if adoption.is_none() {
        create_run_dir(&run_dir, &namespace)?;
    }
    let log = omav_telemetry::LogOptions {
        service: "supervisor".into(),
        namespace: namespace.clone(),
        pid: std::process::id(),
        restart: 0,
        format: omav_telemetry::Format::Auto,
        file: Some(run_dir.join("supervisor.log")),
    };
    let _log = omav_telemetry::init(&log)?;
    let seed = adoption.as_ref().map(|a| a.seed).unwrap_or(o.seed);
    // A restarted endpoint must sign as its running peers do: the adopter's manifest names
    // the set's key, or none if the set has none.
    let mavlink_key = match &adoption {
        Some(a) => {
            let same = |x: &Option<PathBuf>| x.as_ref().map(|p| p.canonicalize().unwrap_or_else(|_| p.clone()));
            anyhow::ensure!(
                same(&a.mavlink_key) == same(&m.mavlink_key),
                "--adopt {namespace}: the set runs with MAVLink signing key {:?}, {} names {:?} (`run.mavlink_key`): a restarted endpoint would not speak to its peers",
                a.mavlink_key,
                o.manifest.display(),
                m.mavlink_key
            );
            a.mavlink_key.clone()
        }
        None => m.mavlink_key.clone(),
    };
    let duration_s = adoption.as_ref().map(|a| a.duration_s).unwrap_or(o.duration_s);
    let args = ServiceArgs {
        scenario: scenario.clone(),
        seed,
        namespace: namespace.clone(),
        lockstep: o.lockstep,
        run_dir: run_dir.clone(),
        duration_s,
        restart: 0,
        source,
        ethercat_interface: None,
        device: Vec::new(),
        rig_faults: Vec::new(),
        nice: None,
        wait: omav_runtime::WaitStrategy::Event,
        mavlink_key: mavlink_key.clone(),
        operator: operated,
        rig: false,
        sensors: sensors.clone(),
        link_config: link_config.clone(),
    };
    let exe = std::env::current_exe().context("cannot find the omav executable")?;
    eprintln!("omav up: namespace {namespace} (for `omav latency --namespace {namespace}`), run directory {}", run_dir.display());
    let start = Instant::now();
    let mut spawn = |s: &manifest::ServiceEntry, restart: u32| -> std::io::Result<Child> {
        let mut cmd = Command::new(&exe);
        cmd.arg("service").arg(&s.name).arg("--scenario").arg(&scenario).arg("--seed").arg(seed.to_string()).arg("--namespace").arg(&namespace).arg("--run-dir").arg(&run_dir);
        if o.lockstep {
            cmd.arg("--lockstep");
        }
        if let Some(d) = duration_s {
            cmd.arg("--duration").arg(d.to_string());
        }
        if restart > 0 {
            cmd.arg("--restart").arg(restart.to_string());
        }
        if source != SourceKind::Sim {
            cmd.arg("--source").arg(source.name());
        }
        if let Some(k) = &mavlink_key {
            cmd.arg("--mavlink-key").arg(k);
        }
        if operated {
            cmd.arg("--operator");
        }
        if let Some(s) = &sensors {
            cmd.arg("--sensors").arg(s);
        }
        if let (Some(l), true) = (&link_config, s.name == Service::GroundLink.name()) {
            cmd.arg("--link-config").arg(l);
        }
        if let Some(c) = s.cpu {
            cmd.arg("--cpu").arg(c.to_string());
        }
        if s.priority > 0 {
            cmd.arg("--priority").arg(s.priority.to_string());
        }
        if s.nice != 0 {
            cmd.arg("--nice").arg(s.nice.to_string());
        }
        if let Some(us) = s.slice_us {
            cmd.arg("--slice-us").arg(us.to_string());
        }
        if s.wait != "event" {
            cmd.arg("--wait").arg(&s.wait);
        }
        if s.name == "plant" {
            for u in &unplugs {
                cmd.arg("--rig-fault").arg(u.to_arg());
            }
        }
        cmd.args(&s.args);
        cmd.spawn()
    };
    if !o.lockstep {
        // (The manifest check makes a vehicle's set carry the clock, and a simulation's the plant.)
        anyhow::ensure!(m.manifest.service.iter().any(|s| s.name == "plant" || s.name == "clock"), "{}: the manifest has neither a plant nor a clock", o.manifest.display());
        return up_realtime(o, &m, &res, &args, &mut spawn, start, faults, adoption.as_ref().map(|a| a.pids.as_slice()));
    }
    let (tx, rx) = std::sync::mpsc::channel::<Exit>();
    let mut children = Vec::new();
    for s in &m.manifest.service {
        let child = spawn(s, 0).with_context(|| format!("cannot start service {}", s.name))?;
        children.push(watch(s.name.clone(), child, tx.clone()));
    }
    // The figures, from the topics, on a thread of this process; this thread watches the
    // children and stops the run when one fails.
    let abort = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let collector = {
        let (res, args, abort) = (res.clone(), args.clone(), abort.clone());
        std::thread::spawn(move || omav_supervisor::collector::collect(&res, &args, &abort))
    };
    let mut exits: Vec<Exit> = Vec::new();
    let mut failure: Option<Exit> = None;
    while !collector.is_finished() {
        if let Ok(e) = rx.recv_timeout(Duration::from_millis(10)) {
            if !e.success() && failure.is_none() {
                // A service died: stop the run (its failsafe is issue 6).
                abort.store(true, std::sync::atomic::Ordering::Relaxed);
                for r in &children {
                    omav_runtime::signal(r.pid, omav_runtime::SIGTERM);
                }
                failure = Some(e.clone());
            }
            exits.push(e);
        }
    }
    let collected = collector.join().map_err(|_| anyhow::anyhow!("the collector thread panicked"))?;
    // Every service but the recorder ends with the scenario; the recorder on SIGTERM.
    let rest: Vec<String> = children.iter().filter(|r| r.name != "recorder").map(|r| r.name.clone()).collect();
    wait_all(&children, &rest, &rx, &mut exits, Instant::now() + GRACE);
    for r in children.iter().filter(|r| r.name == "recorder") {
        omav_runtime::signal(r.pid, omav_runtime::SIGTERM);
    }
    let all: Vec<String> = children.iter().map(|r| r.name.clone()).collect();
    wait_all(&children, &all, &rx, &mut exits, Instant::now() + GRACE);
    let statuses: Vec<(String, Option<i32>)> = children.iter().map(|r| (r.name.clone(), exits.iter().find(|e| e.name == r.name).and_then(|e| e.code))).collect();
    let wall = start.elapsed().as_secs_f64();
    let (metrics, end) = collected?;
    let failed: Vec<String> = exits.iter().filter(|e| !e.success()).map(|e| e.describe()).collect();
    // A service killed outright leaves its ports in shared memory: clean them.
    let cleaned = omav_runtime::clean_dead_nodes().unwrap_or(0);
    let leftover = omav_runtime::live_services(&namespace).unwrap_or_default();
    if let Some(f) = &failure {
        eprintln!("omav up: {} ended; the set was stopped", f.describe());
    }

    let (counts, counters_error) = read_counters(&run_dir, SourceKind::Sim, false);
    mark_ended(&run_dir);
    let report = metrics.finish(counts.as_ref().map_or((0, 0, 0, 0), |c| c.rejections()), wall);
    let mut v = report.to_json();
    v["mode"] = if o.lockstep { "lockstep" } else { "real time" }.into();
    v["namespace"] = namespace.clone().into();
    v["processes"] = statuses.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>().into();
    v["mcap"] = run_dir.join("run.mcap").display().to_string().into();
    v["mcap_files"] = mcap_files(&run_dir).into();
    v["leftover_services"] = leftover.clone().into();
    v["dead_nodes_cleaned"] = cleaned.into();
    v["failures"] = exits.iter().filter(|e| !e.success()).map(|e| serde_json::json!({"service": e.name, "end": e.describe()})).collect::<Vec<_>>().into();
    let verdict = verdict(&failed, &leftover, counters_error.as_deref());
    v["end"] = verdict.as_ref().map_or_else(|| format!("{end:?}"), |_| "Failed".to_string()).into();
    v["exit_code"] = if verdict.is_some() { 2 } else { 0 }.into();
    if let Some(e) = &counters_error {
        v["counters_error"] = e.clone().into();
    }
    if o.json {
        println!("{v}");
    } else {
        println!("omav up ({}): {} services, {:.1} s simulated in {:.2} s", if o.lockstep { "lockstep" } else { "real time" }, statuses.len(), report.duration_s, wall);
        println!("  position error rms {:.4} m, attitude error max {:.2} deg, collisions {}", report.position_error_rms_m, report.attitude_error_max_deg, report.collisions);
        println!("  log: {}", run_dir.join("run.mcap").display());
    }
    match verdict {
        Some(why) => bail!("{why}"),
        None => Ok(()),
    }
}

/// Every MCAP file of a run, in the order they were started (`run.mcap` and its later
/// segments `run.segK.mcap`, then each restarted recorder's `run.N.mcap` and its segments).
fn mcap_files(dir: &Path) -> Vec<String> {
    let mut files: Vec<((u32, u32), PathBuf)> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().into_string().ok()?;
            Some((omav_svc_recorder::parse_log_file_name(&name)?, e.path()))
        })
        .collect();
    files.sort();
    files.into_iter().map(|(_, p)| p.display().to_string()).collect()
}

/// Why a run fails, if it does: what the exit code says and the JSON's `end` repeats.
fn verdict(failed: &[String], leftover: &[String], counters_error: Option<&str>) -> Option<String> {
    if !failed.is_empty() {
        Some(format!("services failed: {}", failed.join(", ")))
    } else if !leftover.is_empty() {
        Some(format!("iceoryx2 services left behind: {}", leftover.join(", ")))
    } else {
        counters_error.map(str::to_string)
    }
}

/// Real time: the supervisor's watch (`omav_services::supervisor`) runs the set until the
/// plant ends (after `--duration` or the scenario), restarting what fails; the collector
/// gathers the figures beside it. Reports the latencies, the deadline misses, each service's
/// health and each fault's figures beside the experiment's.
#[allow(clippy::too_many_arguments)]
fn up_realtime(
    o: &UpOptions,
    m: &manifest::LoadedManifest,
    res: &omav_experiment::Resolved,
    args: &ServiceArgs,
    spawn: &mut dyn FnMut(&manifest::ServiceEntry, u32) -> std::io::Result<Child>,
    start: Instant,
    faults: Vec<supervisor::Fault>,
    adopt: Option<&[Option<u32>]>,
) -> Result<()> {
    let abort = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let live = std::sync::Arc::new(std::sync::Mutex::new(omav_supervisor::collector::LiveStatus::default()));
    let collector = {
        let (res, args, abort, live) = (res.clone(), args.clone(), abort.clone(), live.clone());
        let truth = o.truth_from.clone();
        std::thread::spawn(move || omav_supervisor::collector::collect_rt(&res, &args, truth.as_deref(), &abort, &live))
    };
    let tty = !o.json && std::io::IsTerminal::is_terminal(&std::io::stdout());
    let mut shown = Instant::now();
    let mut notify = SdNotify::from_env();
    let mut status = |h: &supervisor::Health| {
        notify.tick();
        if tty && shown.elapsed() >= Duration::from_millis(500) {
            shown = Instant::now();
            if let Ok(l) = live.lock() {
                let phase = ["free", "approach", "contact", "slide", "retract"].get(l.phase as usize).copied().unwrap_or("?");
                let mode = omav_messages::mode::name(h.mode());
                print!("\r  t {:7.2} s  phase {phase:<8}  force error {:+6.2} N  loop p99 {:5} us  mode {mode}   ", l.time_s, l.force_error_n, l.loop_p99_us);
                let _ = std::io::Write::flush(&mut std::io::stdout());
            }
        }
    };
    let route_res = res.clone();
    let op_cfg = supervisor::OperatorConfig {
        operated: args.operator,
        lost_after_ns: (o.operator_lost_ms * 1e6) as u64,
        takeoff_end_s: omav_flight::takeoff_end_s(res),
        landing_time: Box::new(move |task_s| omav_flight::trajectory::LandingRoute::plan(&route_res, task_s).map_or(0.0, |r| r.duration_s)),
        task_start: omav_supervisor::preflight::TaskStart::of(res),
    };
    if args.operator {
        eprintln!("omav up: flown by the operator: `omav ctl --namespace {} status|arm|takeoff|start|pause|resume|abort|land`", args.namespace);
    }
    let sup = supervisor::supervise(&m.manifest, &args.namespace, spawn, faults, adopt, op_cfg, &mut status);
    abort.store(true, std::sync::atomic::Ordering::Relaxed);
    if tty {
        println!();
    }
    let wall = start.elapsed().as_secs_f64();
    let collected = collector.join().map_err(|_| anyhow::anyhow!("the collector thread panicked"))?;
    let sup = sup.context("the supervisor")?;
    let (metrics, rt, _) = collected?;
    let cleaned = omav_runtime::clean_dead_nodes().unwrap_or(0);
    let leftover = omav_runtime::live_services(&args.namespace).unwrap_or_default();
    let dir = &args.run_dir;
    let arm_driver = m.manifest.service.iter().any(|s| s.name == Service::ArmDriver.name());
    let (counts, counters_error) = read_counters(dir, args.source, arm_driver);
    mark_ended(dir);
    let mut report = metrics.finish(counts.as_ref().map_or((0, 0, 0, 0), |c| c.rejections()), wall);
    let plant = counts.as_ref().and_then(|c| c.plant.clone()).unwrap_or_default();
    let clock = counts.as_ref().and_then(|c| c.clock);
    report.duration_s = clock.map_or(plant.ticks, |c| c.ticks) as f64 / res.plant.integration.rate_hz;
    report.realtime_factor = report.duration_s / wall.max(1e-9);
    // The plant's own count (the collector may have missed the last truth samples).
    report.collisions = report.collisions.max(plant.collisions);
    let mut v = report.to_json();
    v["mode"] = "real time".into();
    v["namespace"] = args.namespace.clone().into();
    v["adopted"] = adopt.is_some().into();
    v["latency_e2e_us"] = serde_json::to_value(plant.latency_e2e_us).expect("numbers serialise");
    v["late_ticks"] = clock.map_or(plant.late_ticks, |c| c.late_ticks).into();
    if let Some(c) = clock {
        // The vehicle's set: no simulator, so no truth but the rig's (`--truth-from`); its
        // end-to-end latency is the rig's to measure (the actuator frame's arrival at the
        // flight controller), its hops are below.
        v["clock"] = serde_json::to_value(c).expect("numbers serialise");
        v["truth"] = o.truth_from.is_some().into();
        v["latency_e2e_us"] = serde_json::Value::Null;
    }
    if let (true, Some(c)) = (args.source.wired(), &counts) {
        // The wire links' counters, as each end saw them.
        v["wire"] = serde_json::json!({
            "source": args.source.name(),
            "mavlink_fc": plant.mavlink,
            "mavlink_imu_driver": c.drivers[1].mavlink,
            "mavlink_bridge": c.bridge.mavlink,
            "natnet_server": plant.natnet,
            "natnet_client": c.drivers[2].natnet,
            // The task's workpieces motion capture located, as the trajectory took them.
            "workpieces": c.trajectory,
            "ethercat_ft": c.drivers[0].ethercat,
            "ethercat_subdevice": plant.ethercat_subdevice,
            // The delta arm's bus, as the arm driver saw it (None: a stick, or no driver).
            "dynamixel_arm": c.arm.as_ref().and_then(|a| a.dynamixel),
            "wire_rejections": plant.wire_rejections,
            // The flight controller's COMMAND_LONGs: arming, modes, unsupported ones.
            "fc_commands": { "arm": plant.fc_arm_commands, "mode": plant.fc_mode_commands, "unsupported": plant.fc_unsupported_commands },
        });
    }
    v["fc_offboard_losses"] = plant.fc_offboard_losses.into();
    if let Some(e) = &counters_error {
        v["counters_error"] = e.clone().into();
    }
    let mut hops = serde_json::Map::new();
    for (n, h) in &rt.hops {
        hops.insert(n.to_string(), h.json());
    }
    v["latency_hops_us"] = hops.into();
    let misses: u64 = sup.topic_misses.iter().map(|(_, n)| n).sum();
    v["deadline_misses"] = misses.into();
    v["deadline_misses_by_topic"] = sup.topic_misses.iter().filter(|(_, n)| *n > 0).map(|(t, n)| (t.clone(), serde_json::Value::from(*n))).collect::<serde_json::Map<_, _>>().into();
    // Whose each miss is (services/supervisor/src/witness.rs): the machine's when the set's
    // tick source stalled through it, else the stack's.
    let machine: u64 = sup.machine_misses.iter().map(|(_, n)| n).sum();
    v["deadline_misses_machine"] = machine.into();
    v["deadline_misses_stack"] = (misses - machine).into();
    v["deadline_misses_machine_by_topic"] = sup.machine_misses.iter().filter(|(_, n)| *n > 0).map(|(t, n)| (t.clone(), serde_json::Value::from(*n))).collect::<serde_json::Map<_, _>>().into();
    v["machine_stalls"] = match sup.machine_stalls {
        Some(s) => serde_json::json!({"witness": omav_supervisor::poll::WITNESS_TOPIC, "count": s.count, "longest_ms": s.longest_ms, "total_ms": s.total_ms}),
        None => serde_json::Value::Null,
    };
    v["processes"] = m.manifest.service.iter().map(|s| s.name.clone()).collect::<Vec<_>>().into();
    v["mcap"] = dir.join("run.mcap").display().to_string().into();
    v["mcap_files"] = mcap_files(dir).into();
    v["leftover_services"] = leftover.clone().into();
    v["dead_nodes_cleaned"] = cleaned.into();
    let expected_end = |e: &Exit| e.success() || sup.faults.iter().any(|f| f.service == e.name && f.sent_ns.is_some_and(|t| e.at_ns >= t));
    v["failures"] = sup.exits.iter().filter(|e| !e.success()).map(|e| serde_json::json!({"service": e.name, "end": e.describe(), "by_fault": expected_end(e)})).collect::<Vec<_>>().into();
    let start_ns = omav_runtime::monotonic_ns().saturating_sub(start.elapsed().as_nanos() as u64);
    v["exits"] =
        sup.exits.iter().map(|e| serde_json::json!({"service": e.name, "end": e.describe(), "at_s": e.at_ns.saturating_sub(start_ns) as f64 * 1e-9, "at_stop": e.at_stop})).collect::<Vec<_>>().into();
    v["health"] =
        sup.health.services.iter().map(|w| serde_json::json!({"service": w.name, "restarts": w.restarts, "stalls": w.stalls, "deadline_misses": w.deadline_misses})).collect::<Vec<_>>().into();
    // The operator's flight: each phase change (and the command behind it), each command.
    use omav_messages::operator as op;
    v["operator"] = serde_json::json!({
        "operated": args.operator,
        "phases": sup.operator.iter().map(|t| serde_json::json!({
            "at_s": t.at_ns.saturating_sub(start_ns) as f64 * 1e-9,
            "from": op::phase_name(t.from),
            "to": op::phase_name(t.to),
            "command": t.command.map(|c| op::COMMAND_NAMES[c as usize]),
        })).collect::<Vec<_>>(),
        "commands": sup.commands.iter().map(|(c, ok)| serde_json::json!({"command": op::COMMAND_NAMES.get(*c as usize).copied().unwrap_or("?"), "accepted": ok})).collect::<Vec<_>>(),
    });
    // The wire links as the supervisor last published them on system/health.
    v["links"] = sup
        .health
        .links
        .iter()
        .enumerate()
        .filter_map(|(i, l)| l.map(|l| (i, l)))
        .map(|(i, l)| {
            let name = omav_messages::link::NAMES.get(i).copied().unwrap_or("?");
            let state = omav_messages::link::state_name(l.state.min(omav_messages::link::UP));
            serde_json::json!({"link": name, "state": state, "frames": l.frames, "errors": l.errors, "lost": l.lost, "wkc_errors": l.wkc_errors})
        })
        .collect::<Vec<_>>()
        .into();
    v["mode_changes"] = sup
        .timeline
        .modes
        .iter()
        .map(|(t, md, r)| {
            let name = omav_messages::mode::name(*md);
            serde_json::json!({"at_s": t.saturating_sub(start_ns) as f64 * 1e-9, "at_ns": t, "mode": name, "reason": r})
        })
        .collect::<Vec<_>>()
        .into();
    // The bridge's safety state at each change (what the flight controller was told: the
    // failsafe in effect), on CLOCK_MONOTONIC like the mode's.
    v["safety_changes"] = sup
        .timeline
        .safety
        .iter()
        .map(|(t, sf)| {
            let name = omav_messages::safety::name(*sf);
            serde_json::json!({"at_s": t.saturating_sub(start_ns) as f64 * 1e-9, "at_ns": t, "safety": name})
        })
        .collect::<Vec<_>>()
        .into();
    // Each device the rig unplugged: unplugged → the set's mode leaves NOMINAL (detected), put
    // back → NOMINAL again (recovered), on the supervisor's clock. Noise is not a loss: the
    // links skip it (`rig_noise_bytes` against the drivers' `skipped_bytes`), so it has
    // neither.
    v["rig_noise_bytes"] = plant.noise_bytes.into();
    v["rig_faults"] = plant
        .rig_faults
        .iter()
        .map(|u| {
            let modes: &[_] = if u.fault.starts_with("noise:") { &[] } else { &sup.timeline.modes };
            let detected = modes.iter().find(|(t, md, _)| *t >= u.from_ns && *md != 0).map(|(t, md, r)| (((t - u.from_ns) as f64 * 1e-6), *md, *r));
            let recovered = u.to_ns.and_then(|to| modes.iter().find(|(t, md, _)| *t >= to && *md == 0).map(|(t, _, _)| (t - to) as f64 * 1e-6));
            serde_json::json!({
                "fault": u.fault,
                "device": u.device,
                "from_s": u.from_s,
                "to_s": u.to_s,
                "detected_ms": detected.map(|d| d.0),
                "detected_mode": detected.map(|d| omav_messages::mode::name(d.1)),
                "detected_reason": detected.map(|d| d.2),
                "recovered_ms": recovered,
            })
        })
        .collect::<Vec<_>>()
        .into();
    // Each fault: fault → the supervisor knows (a death or a stall), → the policy's failsafe in
    // effect at the bridge (or the flight controller), → NOMINAL again.
    v["faults"] = sup
        .faults
        .iter()
        .map(|f| {
            let i = m.manifest.service.iter().position(|s| s.name == f.service).unwrap_or(usize::MAX);
            let (d, fs, r) = f.sent_ns.map(|t| sup.timeline.outcome(i, &f.service, t)).unwrap_or((None, None, None));
            serde_json::json!({
                "fault": f.spec,
                "sent": f.sent_ns.is_some(),
                "detected_ms": d,
                "failsafe_ms": fs,
                "recovered_ms": r,
                "restarted_ms": f.sent_ns.and_then(|t| sup.timeline.restarted_ms(i, t)),
                "sent_sim_s": f.sent_sim_s,
                "policy": supervisor::policy(&f.service).map(|p| format!("{p:?}")),
            })
        })
        .collect::<Vec<_>>()
        .into();
    let unexpected: Vec<String> = sup.exits.iter().filter(|e| !expected_end(e)).map(|e| e.describe()).collect();
    let verdict = verdict(&unexpected, &leftover, counters_error.as_deref());
    v["end"] = verdict.as_ref().map_or_else(|| format!("{:?}", sup.end), |_| "Failed".to_string()).into();
    v["exit_code"] = if verdict.is_some() { 2 } else { 0 }.into();
    if o.json {
        println!("{v}");
    } else {
        println!("omav up (real time): {} services, {:.1} s", m.manifest.service.len(), report.duration_s);
        println!("  latency e2e p50 {} us, p99 {} us, max {} us; deadline misses {misses}", v["latency_e2e_us"]["p50"], v["latency_e2e_us"]["p99"], v["latency_e2e_us"]["max"]);
        println!("  position error rms {:.4} m, collisions {}", report.position_error_rms_m, report.collisions);
        for f in v["faults"].as_array().into_iter().flatten() {
            println!("  fault {}: detected {} ms, failsafe {} ms, recovered {} ms", f["fault"], f["detected_ms"], f["failsafe_ms"], f["recovered_ms"]);
        }
        println!("  log: {}", dir.join("run.mcap").display());
    }
    match verdict {
        Some(why) => bail!("{why}"),
        None => Ok(()),
    }
}

/// `omav service NAME`: one service in this process (what the supervisor execs).
pub fn service(name: &str, args: &ServiceArgs, knobs: &omav_runtime::RtKnobs) -> Result<()> {
    let service = Service::from_name(name)?;
    let log = omav_telemetry::LogOptions {
        service: name.to_string(),
        namespace: args.namespace.clone(),
        pid: std::process::id(),
        restart: args.restart,
        format: omav_telemetry::Format::Auto,
        file: Some(args.run_dir.join(format!("{name}.log"))),
    };
    let _log = omav_telemetry::init(&log)?;
    tracing::info!(lockstep = args.lockstep, source = args.source.name(), "service starting");
    for line in omav_runtime::apply_rt(knobs) {
        // What was refused is worth a look; what was applied is the manifest's plan.
        if line.contains(": applied") {
            tracing::info!("{line}");
        } else {
            tracing::warn!("{line}");
        }
    }
    let res = omav_experiment::resolve(&args.scenario).with_context(|| format!("service {name}"))?;
    let res = res.with_sensors_if(args.sensors.as_deref()).with_context(|| format!("service {name}"))?;
    match run_service(service, &res, args) {
        Ok(end) => {
            tracing::info!(end = ?end, "service ended");
            // Nobody is left to clean after the dead supervisor: the first orphan to end does
            // (one cleaner: two at once trip over each other's half-removed resources).
            if end == omav_runtime::LoopEnd::Orphaned && omav_kit::files::write_private_new(&args.run_dir.join("orphan-cleanup")).is_ok() {
                match omav_runtime::clean_dead_nodes() {
                    Ok(n) => tracing::info!(cleaned = n, "dead iceoryx2 nodes cleaned"),
                    Err(e) => tracing::warn!(error = %e, "cannot clean the dead iceoryx2 nodes"),
                }
            }
            Ok(())
        }
        Err(e) => {
            tracing::error!(error = %e, "service failed");
            Err(e).with_context(|| format!("service {name}"))
        }
    }
}

/// Runs one service until its work is done or a signal stops it. Every service of the
/// registry is here; the compiler says so when one is added.
fn run_service(s: Service, res: &omav_experiment::Resolved, args: &ServiceArgs) -> Result<omav_runtime::LoopEnd, omav_kit::ServiceError> {
    match s {
        Service::Plant => omav_svc_plant::run(res, args),
        Service::FtDriver => omav_svc_ft_driver::run(res, args),
        Service::ImuDriver => omav_svc_imu_driver::run(res, args),
        Service::MocapDriver => omav_svc_mocap_driver::run(res, args),
        Service::Ekf => omav_svc_ekf::run(res, args),
        Service::Trajectory => omav_svc_trajectory::run(res, args),
        Service::Controller => omav_svc_controller::run(res, args),
        Service::ActuatorBridge => omav_svc_actuator_bridge::run(res, args),
        Service::Recorder => omav_svc_recorder::run(res, args),
        Service::Clock => omav_svc_clock::run(res, args),
        Service::ArmDriver => omav_svc_arm_driver::run(res, args),
        Service::GroundLink => omav_svc_ground_link::run(res, args),
    }
}

/// What `--check` can only know on the machine that runs the set: every `cpu` is one of its
/// CPUs, every service's `args` are arguments `omav service` takes, and every `--device` is
/// one that service talks to and is there (a tty that exists, an interface that is up).
/// Every missing device is named, not only the first. `jointless`: the task's tool is the
/// stick, so the arm driver opens no bus and its device is not looked for.
fn check_on_this_machine(m: &manifest::LoadedManifest, jointless: bool) -> Result<()> {
    let cpus = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let mut missing = Vec::new();
    for (i, s) in m.manifest.service.iter().enumerate() {
        if let Some(c) = s.cpu {
            anyhow::ensure!(c < cpus, "{}: key `service[{i}].cpu` ({}): CPU {c} does not exist here (this machine has CPUs 0-{})", m.path.display(), s.name, cpus - 1);
        }
        if let Err(e) = crate::check_service_args(&s.name, &s.args) {
            bail!("{}: key `service[{i}].args` ({}): {e}", m.path.display(), s.name);
        }
        for spec in s.args.windows(2).filter(|w| w[0] == "--device").map(|w| &w[1]) {
            let d = omav_kit::device::DeviceSpec::parse(spec).map_err(|e| anyhow::anyhow!("{}: key `service[{i}].args` ({}): {e}", m.path.display(), s.name))?;
            let service = Service::from_name(&s.name).map_err(|e| anyhow::anyhow!("{}: key `service[{i}].name`: {e}", m.path.display()))?;
            if let Err(why) = d.fits(service) {
                bail!("{}: key `service[{i}].args` ({}): {why}", m.path.display(), s.name);
            }
            if jointless && matches!(d, omav_kit::device::DeviceSpec::DynamixelSerial { .. }) {
                continue;
            }
            if let Err(e) = d.check() {
                missing.push(format!("{}: key `service[{i}].args` ({}): {e}", m.path.display(), s.name));
            }
        }
    }
    anyhow::ensure!(missing.is_empty(), "{}", missing.join("\n"));
    Ok(())
}

/// Where run directories go: `$OMAV_RUN_ROOT` (`/run/omav` under systemd), else the
/// system's temporary directory.
pub const RUN_ROOT_ENV: &str = "OMAV_RUN_ROOT";

/// The run directory of a namespace's set.
pub fn run_dir_of(namespace: &str) -> PathBuf {
    std::env::var_os(RUN_ROOT_ENV).map(PathBuf::from).unwrap_or_else(std::env::temp_dir).join(format!("omav-{namespace}"))
}

/// The file a supervisor writes into its run directory when the run has ended (its figures
/// reported): the only sign by which a later run moves that directory aside.
pub const ENDED_MARK: &str = "ended";

/// Creates a set's run directory, fresh and private: mode 0700, and refused if anything is
/// at its path already (a file or a symlink planted there, another user's directory, or a
/// run that did not end), so that nothing in it (the peers' address files, the counters)
/// comes from anyone but this set. `mkdir` does not follow a symlink at the last component
/// and fails if anything exists there. The one exception: this user's own 0700 directory of
/// a run that ended ([`ENDED_MARK`]) is moved aside to `omav-NS.ended-UNIXTIME` first (the
/// vehicle runs one namespace flight after flight), never reused.
pub fn create_run_dir(dir: &Path, namespace: &str) -> Result<()> {
    use std::os::unix::fs::{DirBuilderExt, MetadataExt};
    if let Some(root) = dir.parent() {
        std::fs::create_dir_all(root).with_context(|| format!("cannot create the run root {}", root.display()))?;
    }
    if let Ok(md) = std::fs::symlink_metadata(dir) {
        let ours = md.is_dir() && md.uid() == omav_runtime::effective_uid() && md.mode() & 0o777 == 0o700;
        if ours && std::fs::symlink_metadata(dir.join(ENDED_MARK)).is_ok_and(|m| m.is_file()) {
            let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
            let aside = dir.with_file_name(format!("omav-{namespace}.ended-{secs}"));
            std::fs::rename(dir, &aside).with_context(|| format!("cannot move the ended run {} aside", dir.display()))?;
            eprintln!("omav up: the ended run's directory moved to {}", aside.display());
        }
    }
    match std::fs::DirBuilder::new().mode(0o700).create(dir) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => bail!(
            "{} exists and is not an ended run of this user's: a run directory is created fresh for each run, never reused (a run that did not end, or something planted there: inspect it, `omav logs {namespace}` reads a run's logs; move or remove it, or run under another `--namespace`)",
            dir.display()
        ),
        Err(e) => Err(e).with_context(|| format!("cannot create the run directory {}", dir.display())),
    }
}

/// Marks the run directory as an ended run's (see [`create_run_dir`]).
pub(crate) fn mark_ended(dir: &Path) {
    if let Err(e) = omav_kit::files::write_private(&dir.join(ENDED_MARK), b"") {
        tracing::warn!(error = %e, "cannot mark the run directory as ended");
    }
}

/// `omav logs NAMESPACE [--service S]`: the set's logs, merged by time.
pub fn logs(namespace: &str, service: Option<&str>) -> Result<()> {
    if let Some(s) = service {
        anyhow::ensure!(s == "supervisor" || Service::from_name(s).is_ok(), "no service `{s}` (there are: supervisor, {})", Service::names());
    }
    let dir = run_dir_of(namespace);
    anyhow::ensure!(dir.is_dir(), "no run directory {} for the set `{namespace}`", dir.display());
    let mut out = std::io::stdout().lock();
    omav_telemetry::read_logs(&dir, service, &mut out)?;
    Ok(())
}

/// `omav fault kill|term|stop|cont|delay SERVICE`: a signal to one service of a running set
/// (delay: SIGSTOP and SIGCONT in turn, `ms` each, for `for_s`).
pub fn fault(action: &str, service: &str, namespace: Option<&str>, ms: f64, for_s: f64) -> Result<()> {
    let sig = match action {
        "kill" => omav_runtime::SIGKILL,
        "term" => omav_runtime::SIGTERM,
        "stop" | "delay" => omav_runtime::SIGSTOP,
        "cont" => omav_runtime::SIGCONT,
        other => bail!("unknown fault `{other}` (kill, term, stop, cont, delay)"),
    };
    anyhow::ensure!(ms.is_finite() && ms > 0.0 && ms <= 60_000.0, "--ms must be in (0, 60000]");
    anyhow::ensure!(for_s.is_finite() && for_s > 0.0 && for_s <= 3600.0, "--for-s must be in (0, 3600]");
    Service::from_name(service)?;
    let found: Vec<(u32, String)> = supervisor::find_services(namespace).context("cannot read /proc")?.into_iter().filter(|f| f.service == service).map(|f| (f.pid, f.namespace)).collect();
    match found.as_slice() {
        [] => bail!("no running `{service}` service{}", namespace.map(|n| format!(" in {n}")).unwrap_or_default()),
        [(pid, ns)] => {
            anyhow::ensure!(omav_runtime::signal(*pid, sig), "could not signal {service} (pid {pid})");
            if action == "delay" {
                let end = Instant::now() + Duration::from_secs_f64(for_s);
                let d = Duration::from_secs_f64(ms * 1e-3);
                let mut pauses = 1;
                loop {
                    std::thread::sleep(d);
                    omav_runtime::signal(*pid, omav_runtime::SIGCONT);
                    if Instant::now() >= end {
                        break;
                    }
                    std::thread::sleep(d);
                    omav_runtime::signal(*pid, omav_runtime::SIGSTOP);
                    pauses += 1;
                }
                println!("delay {service} (pid {pid}, set {ns}): {pauses} pauses of {ms} ms over {for_s} s");
                return Ok(());
            }
            println!("{action} {service} (pid {pid}, set {ns})");
            Ok(())
        }
        many => bail!("`{service}` runs in several sets ({}): choose one with --namespace", many.iter().map(|(_, n)| n.as_str()).collect::<Vec<_>>().join(", ")),
    }
}
