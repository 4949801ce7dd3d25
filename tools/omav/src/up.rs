//! `omav up`: the supervisor. Reads and checks the manifest, spawns every service as its own
//! process (`omav service NAME ...`), gathers the figures from the topics while they run,
//! stops them cleanly (SIGTERM, then SIGKILL past a grace time), and checks that no process
//! and no iceoryx2 service is left behind.

use anyhow::{bail, Context, Result};
use omav_services::{manifest, ServiceArgs};
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

/// How long a service may take to exit after its work is done, or after SIGTERM.
const GRACE: Duration = Duration::from_secs(10);

pub struct UpOptions {
    pub manifest: PathBuf,
    pub scenario: Option<PathBuf>,
    pub duration_s: Option<f64>,
    pub seed: u64,
    pub lockstep: bool,
    pub json: bool,
    /// Check the manifest and the scenario, then stop.
    pub check: bool,
    /// Scripted faults, `ACTION:SERVICE@Ts` (kill or term), real time only.
    pub faults: Vec<String>,
}

/// A scripted fault and what came of it.
#[derive(Debug, Clone)]
struct Fault {
    spec: String,
    signal: i32,
    service: String,
    at_s: f64,
    sent: Option<Instant>,
}

fn parse_fault(spec: &str) -> Result<Fault> {
    let bad = || anyhow::anyhow!("--fault `{spec}`: expected ACTION:SERVICE@SECONDSs, e.g. kill:ekf@8s (ACTION: kill or term)");
    let (action, rest) = spec.split_once(':').ok_or_else(bad)?;
    let (service, at) = rest.split_once('@').ok_or_else(bad)?;
    let at_s: f64 = at.trim_end_matches('s').parse().map_err(|_| bad())?;
    let signal = match action {
        "kill" => omav_runtime::SIGKILL,
        "term" => omav_runtime::SIGTERM,
        _ => bail!("--fault `{spec}`: `{action}` is not available yet (kill, term; stop and delay need the stall detector of issue 6)"),
    };
    if !omav_services::SERVICES.contains(&service) {
        bail!("--fault `{spec}`: no service named `{service}` (there are: {})", omav_services::SERVICES.join(", "));
    }
    anyhow::ensure!(at_s.is_finite() && at_s >= 0.0, bad());
    Ok(Fault { spec: spec.to_string(), signal, service: service.to_string(), at_s, sent: None })
}

/// A started service. A watcher thread per child blocks in `wait` (waitpid), so a death is
/// known the moment it happens, not at the next poll.
struct Running {
    name: String,
    pid: u32,
}

/// A child's end, as its watcher saw it.
#[derive(Debug, Clone)]
struct Exit {
    name: String,
    code: Option<i32>,
    signal: Option<i32>,
    at: Instant,
}

impl Exit {
    fn success(&self) -> bool {
        self.code == Some(0)
    }
    fn describe(&self) -> String {
        match (self.code, self.signal) {
            (Some(c), _) => format!("{} (exit {c})", self.name),
            (None, Some(sig)) => format!("{} (signal {sig})", self.name),
            _ => format!("{} (unknown end)", self.name),
        }
    }
}

fn watch(name: String, mut child: Child, tx: std::sync::mpsc::Sender<Exit>) -> Running {
    use std::os::unix::process::ExitStatusExt;
    let pid = child.id();
    let n = name.clone();
    std::thread::spawn(move || {
        let st = child.wait();
        let (code, signal) = st.map(|s| (s.code(), s.signal())).unwrap_or((None, None));
        let _ = tx.send(Exit { name: n, code, signal, at: Instant::now() });
    });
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

fn counter(dir: &Path, name: &str, key: &str) -> u64 {
    std::fs::read_to_string(dir.join(format!("{name}.json")))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v.get(key).and_then(|x| x.as_u64()))
        .unwrap_or(0)
}

pub fn up(o: &UpOptions) -> Result<()> {
    let m = manifest::load(&o.manifest)?;
    let faults = o.faults.iter().map(|f| parse_fault(f)).collect::<Result<Vec<_>>>()?;
    anyhow::ensure!(faults.is_empty() || !o.lockstep, "--fault runs in real time only (a lockstep plant would wait for the killed service)");
    let scenario = o.scenario.clone().unwrap_or_else(|| m.scenario.clone());
    let res = omav_experiment::resolve(&scenario)?;
    if o.check {
        println!("{}: valid ({} services, {} topics); scenario {} valid", o.manifest.display(), m.manifest.service.len(), m.manifest.topic.len(), scenario.display());
        return Ok(());
    }
    if m.manifest.run.source != "sim" {
        bail!(
            "{}: key `run.source`: the hardware sources (`{}`) are not written yet (issue 7: Rokubi over EtherCAT, NatNet, MAVLink); `omav up --check --manifest {}` validates it",
            o.manifest.display(),
            m.manifest.run.source,
            o.manifest.display()
        );
    }
    let namespace = format!("up{}", std::process::id());
    let run_dir = std::env::temp_dir().join(format!("omav-{namespace}"));
    std::fs::create_dir_all(&run_dir).with_context(|| format!("cannot create {}", run_dir.display()))?;
    let args = ServiceArgs { scenario: scenario.clone(), seed: o.seed, namespace: namespace.clone(), lockstep: o.lockstep, run_dir: run_dir.clone(), duration_s: o.duration_s };
    let exe = std::env::current_exe().context("cannot find the omav executable")?;
    eprintln!("omav up: namespace {namespace} (for `omav latency --namespace {namespace}`), run directory {}", run_dir.display());
    let start = Instant::now();
    let (tx, rx) = std::sync::mpsc::channel::<Exit>();
    let mut children = Vec::new();
    for s in &m.manifest.service {
        let mut cmd = Command::new(&exe);
        cmd.arg("service").arg(&s.name).arg("--scenario").arg(&scenario).arg("--seed").arg(o.seed.to_string()).arg("--namespace").arg(&namespace).arg("--run-dir").arg(&run_dir);
        if o.lockstep {
            cmd.arg("--lockstep");
        }
        if let Some(d) = o.duration_s {
            cmd.arg("--duration").arg(d.to_string());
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
        cmd.args(&s.args);
        let child = cmd.spawn().with_context(|| format!("cannot start service {}", s.name))?;
        children.push(watch(s.name.clone(), child, tx.clone()));
    }
    if !o.lockstep {
        return up_realtime(o, &m, &res, &args, children, rx, start, faults);
    }
    // The figures, from the topics, on a thread of this process; this thread watches the
    // children and stops the run when one fails.
    let abort = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let collector = {
        let (res, args, abort) = (res.clone(), args.clone(), abort.clone());
        std::thread::spawn(move || omav_services::collector::collect(&res, &args, &abort))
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
        eprintln!("omav up: {} ended at {:.3} s; the set was stopped", f.describe(), f.at.duration_since(start).as_secs_f64());
    }

    let rejections = (
        counter(&run_dir, "ft-driver", "rejections") + counter(&run_dir, "imu-driver", "rejections") + counter(&run_dir, "mocap-driver", "rejections"),
        counter(&run_dir, "ekf", "rejected"),
        counter(&run_dir, "actuator-bridge", "rejections"),
        counter(&run_dir, "plant", "arm_rejections"),
    );
    let report = metrics.finish(rejections, wall);
    let mut v = report.to_json();
    v["mode"] = if o.lockstep { "lockstep" } else { "real time" }.into();
    v["namespace"] = namespace.clone().into();
    v["processes"] = statuses.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>().into();
    v["mcap"] = run_dir.join("run.mcap").display().to_string().into();
    v["leftover_services"] = leftover.clone().into();
    v["dead_nodes_cleaned"] = cleaned.into();
    v["failures"] = exits.iter().filter(|e| !e.success()).map(|e| serde_json::json!({"service": e.name, "end": e.describe(), "at_s": e.at.duration_since(start).as_secs_f64()})).collect::<Vec<_>>().into();
    v["end"] = format!("{end:?}").into();
    if o.json {
        println!("{v}");
    } else {
        println!("omav up ({}): {} services, {:.1} s simulated in {:.2} s", if o.lockstep { "lockstep" } else { "real time" }, statuses.len(), report.duration_s, wall);
        println!("  position error rms {:.4} m, attitude error max {:.2} deg, collisions {}", report.position_error_rms_m, report.attitude_error_max_deg, report.collisions);
        println!("  log: {}", run_dir.join("run.mcap").display());
    }
    if !failed.is_empty() {
        bail!("services failed: {}", failed.join(", "));
    }
    if !leftover.is_empty() {
        bail!("iceoryx2 services left behind: {}", leftover.join(", "));
    }
    Ok(())
}

/// Real time: the plant ends the run (after `--duration` or the scenario); then the rest get
/// SIGTERM. Reports the latencies and deadline misses beside the figures.
#[allow(clippy::too_many_arguments)]
fn up_realtime(o: &UpOptions, m: &manifest::LoadedManifest, res: &omav_experiment::Resolved, args: &ServiceArgs, children: Vec<Running>, rx: std::sync::mpsc::Receiver<Exit>, start: Instant, mut faults: Vec<Fault>) -> Result<()> {
    let deadlines: Vec<(String, f64)> = m.manifest.topic.iter().map(|t| (t.name.clone(), t.deadline_ms)).collect();
    let abort = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let live = std::sync::Arc::new(std::sync::Mutex::new(omav_services::collector::LiveStatus::default()));
    let collector = {
        let (res, args, abort, live) = (res.clone(), args.clone(), abort.clone(), live.clone());
        std::thread::spawn(move || omav_services::collector::collect_rt(&res, &args, &deadlines, &abort, &live))
    };
    let tty = !o.json && std::io::IsTerminal::is_terminal(&std::io::stdout());
    let mut shown = Instant::now();
    anyhow::ensure!(children.iter().any(|r| r.name == "plant"), "the manifest has no plant");
    let mut exits: Vec<Exit> = Vec::new();
    let mut failure: Option<Exit> = None;
    loop {
        for f in faults.iter_mut().filter(|f| f.sent.is_none() && start.elapsed().as_secs_f64() >= f.at_s) {
            if let Some(r) = children.iter().find(|r| r.name == f.service) {
                omav_runtime::signal(r.pid, f.signal);
                f.sent = Some(Instant::now());
            }
        }
        match rx.recv_timeout(Duration::from_millis(1)) {
            Ok(e) => {
                let plant_done = e.name == "plant";
                if !e.success() && failure.is_none() {
                    failure = Some(e.clone());
                }
                exits.push(e);
                if plant_done || failure.is_some() {
                    break;
                }
            }
            Err(_) => {}
        }
        if tty && shown.elapsed() >= Duration::from_millis(500) {
            shown = Instant::now();
            if let Ok(l) = live.lock() {
                let phase = ["free", "approach", "contact", "slide", "retract"].get(l.phase as usize).copied().unwrap_or("?");
                let mode = ["NOMINAL", "DEGRADED", "FAILSAFE"].get(l.mode as usize).copied().unwrap_or("?");
                print!("\r  t {:7.2} s  phase {phase:<8}  force error {:+6.2} N  loop p99 {:5} us  mode {mode}   ", l.time_s, l.force_error_n, l.loop_p99_us);
                let _ = std::io::Write::flush(&mut std::io::stdout());
            }
        }
    }
    if tty {
        println!();
    }
    abort.store(true, std::sync::atomic::Ordering::Relaxed);
    for r in &children {
        omav_runtime::signal(r.pid, omav_runtime::SIGTERM);
    }
    let all: Vec<String> = children.iter().map(|r| r.name.clone()).collect();
    wait_all(&children, &all, &rx, &mut exits, Instant::now() + GRACE);
    let statuses: Vec<(String, Option<i32>)> = children.iter().map(|r| (r.name.clone(), exits.iter().find(|e| e.name == r.name).and_then(|e| e.code))).collect();
    if let Some(f) = &failure {
        eprintln!("omav up: {} ended at {:.3} s; the set was stopped", f.describe(), f.at.duration_since(start).as_secs_f64());
    }
    let wall = start.elapsed().as_secs_f64();
    let (metrics, rt, end) = collector.join().map_err(|_| anyhow::anyhow!("the collector thread panicked"))??;
    let failed: Vec<String> = exits.iter().filter(|e| !e.success()).map(|e| e.describe()).collect();
    let cleaned = omav_runtime::clean_dead_nodes().unwrap_or(0);
    let leftover = omav_runtime::live_services(&args.namespace).unwrap_or_default();
    let dir = &args.run_dir;
    let rejections = (
        counter(dir, "ft-driver", "rejections") + counter(dir, "imu-driver", "rejections") + counter(dir, "mocap-driver", "rejections"),
        counter(dir, "ekf", "rejected"),
        counter(dir, "actuator-bridge", "rejections"),
        counter(dir, "plant", "arm_rejections"),
    );
    let mut report = metrics.finish(rejections, wall);
    let plant: serde_json::Value = std::fs::read_to_string(dir.join("plant.json")).ok().and_then(|t| serde_json::from_str(&t).ok()).unwrap_or_default();
    report.duration_s = plant["ticks"].as_f64().unwrap_or(0.0) / res.plant.integration.rate_hz;
    report.realtime_factor = report.duration_s / wall.max(1e-9);
    let mut v = report.to_json();
    v["mode"] = "real time".into();
    v["namespace"] = args.namespace.clone().into();
    v["latency_e2e_us"] = plant["latency_e2e_us"].clone();
    v["late_ticks"] = plant["late_ticks"].clone();
    let mut hops = serde_json::Map::new();
    for (n, h) in &rt.hops {
        hops.insert(n.to_string(), h.json());
    }
    v["latency_hops_us"] = hops.into();
    let misses: u64 = rt.deadline_misses.iter().map(|(_, n)| n).sum();
    v["deadline_misses"] = misses.into();
    v["deadline_misses_by_topic"] = rt.deadline_misses.iter().map(|(t, n)| (t.clone(), serde_json::Value::from(*n))).collect::<serde_json::Map<_, _>>().into();
    v["processes"] = statuses.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>().into();
    v["mcap"] = dir.join("run.mcap").display().to_string().into();
    v["leftover_services"] = leftover.clone().into();
    v["dead_nodes_cleaned"] = cleaned.into();
    v["failures"] = exits.iter().filter(|e| !e.success()).map(|e| serde_json::json!({"service": e.name, "end": e.describe(), "at_s": e.at.duration_since(start).as_secs_f64()})).collect::<Vec<_>>().into();
    // Each fault: when it was sent and when the supervisor knew (the child's end). With no
    // failsafe or restart yet (issue 6) the set then stops.
    v["faults"] = faults
        .iter()
        .map(|f| {
            let seen = exits.iter().find(|e| e.name == f.service);
            serde_json::json!({
                "fault": f.spec,
                "sent_at_s": f.sent.map(|t| t.duration_since(start).as_secs_f64()),
                "detected_ms": match (f.sent, seen) { (Some(t), Some(e)) => Some(e.at.saturating_duration_since(t).as_secs_f64() * 1e3), _ => None },
                "outcome": "the set was stopped (failsafe and restart: issue 6)",
            })
        })
        .collect::<Vec<_>>()
        .into();
    v["end"] = format!("{end:?}").into();
    if o.json {
        println!("{v}");
    } else {
        println!("omav up (real time): {} services, {:.1} s", statuses.len(), report.duration_s);
        println!("  latency e2e p50 {} us, p99 {} us, max {} us; deadline misses {misses}", v["latency_e2e_us"]["p50"], v["latency_e2e_us"]["p99"], v["latency_e2e_us"]["max"]);
        println!("  position error rms {:.4} m, collisions {}", report.position_error_rms_m, report.collisions);
        println!("  log: {}", dir.join("run.mcap").display());
    }
    let unexpected: Vec<&String> = failed.iter().filter(|d| !faults.iter().any(|f| d.starts_with(&format!("{} (", f.service)))).collect();
    if !unexpected.is_empty() {
        bail!("services failed: {}", unexpected.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", "));
    }
    if !leftover.is_empty() {
        bail!("iceoryx2 services left behind: {}", leftover.join(", "));
    }
    Ok(())
}

/// `omav service NAME`: one service in this process (what the supervisor execs).
pub fn service(name: &str, args: &ServiceArgs, knobs: &omav_runtime::RtKnobs) -> Result<()> {
    for line in omav_runtime::apply_rt(knobs) {
        eprintln!("{name}: {line}");
    }
    omav_services::run(name, args).with_context(|| format!("service {name}"))?;
    Ok(())
}

/// `omav fault kill|stop|cont|term SERVICE`: a signal to one service of a running set.
pub fn fault(action: &str, service: &str, namespace: Option<&str>) -> Result<()> {
    let sig = match action {
        "kill" => omav_runtime::SIGKILL,
        "term" => omav_runtime::SIGTERM,
        "stop" => 19,
        "cont" => 18,
        other => bail!("unknown fault `{other}` (kill, term, stop, cont)"),
    };
    if !omav_services::SERVICES.contains(&service) {
        bail!("no service named `{service}` (there are: {})", omav_services::SERVICES.join(", "));
    }
    let mut found = Vec::new();
    for e in std::fs::read_dir("/proc").context("cannot read /proc")?.flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else { continue };
        let Ok(c) = std::fs::read(e.path().join("cmdline")) else { continue };
        let args: Vec<String> = c.split(|b| *b == 0).map(|a| String::from_utf8_lossy(a).into_owned()).collect();
        let is = args.windows(2).any(|w| w[0] == "service" && w[1] == service);
        let ns = args.windows(2).find(|w| w[0] == "--namespace").map(|w| w[1].clone());
        if is && namespace.is_none_or(|n| ns.as_deref() == Some(n)) {
            found.push((pid, ns.unwrap_or_default()));
        }
    }
    match found.as_slice() {
        [] => bail!("no running `{service}` service{}", namespace.map(|n| format!(" in {n}")).unwrap_or_default()),
        [(pid, ns)] => {
            anyhow::ensure!(omav_runtime::signal(*pid, sig), "could not signal {service} (pid {pid})");
            println!("{action} {service} (pid {pid}, set {ns})");
            Ok(())
        }
        many => bail!("`{service}` runs in several sets ({}): choose one with --namespace", many.iter().map(|(_, n)| n.as_str()).collect::<Vec<_>>().join(", ")),
    }
}
