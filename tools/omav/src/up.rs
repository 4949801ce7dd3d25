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
}

struct Running {
    name: String,
    child: Child,
}

fn wait_all(children: &mut [Running], deadline: Instant) -> Vec<(String, Option<i32>)> {
    let mut out = Vec::new();
    for r in children.iter_mut() {
        let status = loop {
            match r.child.try_wait() {
                Ok(Some(s)) => break s.code(),
                Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(5)),
                _ => {
                    omav_runtime::signal(r.child.id(), omav_runtime::SIGTERM);
                    let t = Instant::now() + GRACE;
                    let s = loop {
                        match r.child.try_wait() {
                            Ok(Some(s)) => break s.code(),
                            Ok(None) if Instant::now() < t => std::thread::sleep(Duration::from_millis(5)),
                            _ => {
                                let _ = r.child.kill();
                                break r.child.wait().ok().and_then(|s| s.code());
                            }
                        }
                    };
                    break s;
                }
            }
        };
        out.push((r.name.clone(), status));
    }
    out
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
        children.push(Running { name: s.name.clone(), child });
    }
    if !o.lockstep {
        return up_realtime(o, &m, &res, &args, children, start);
    }
    // The figures, from the topics, on a thread of this process; this thread watches the
    // children and stops the run when one fails.
    let abort = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let collector = {
        let (res, args, abort) = (res.clone(), args.clone(), abort.clone());
        std::thread::spawn(move || omav_services::collector::collect(&res, &args, &abort))
    };
    while !collector.is_finished() {
        if children.iter_mut().any(|r| matches!(r.child.try_wait(), Ok(Some(s)) if !s.success())) {
            abort.store(true, std::sync::atomic::Ordering::Relaxed);
            for r in &children {
                omav_runtime::signal(r.child.id(), omav_runtime::SIGTERM);
            }
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let collected = collector.join().map_err(|_| anyhow::anyhow!("the collector thread panicked"))?;
    // Every service but the recorder ends with the scenario; the recorder on SIGTERM.
    let (mut rec, mut rest): (Vec<Running>, Vec<Running>) = children.into_iter().partition(|r| r.name == "recorder");
    let mut statuses = wait_all(&mut rest, Instant::now() + GRACE);
    for r in &rec {
        omav_runtime::signal(r.child.id(), omav_runtime::SIGTERM);
    }
    statuses.extend(wait_all(&mut rec, Instant::now() + GRACE));
    let wall = start.elapsed().as_secs_f64();
    let (metrics, end) = collected?;
    let failed: Vec<String> = statuses.iter().filter(|(_, c)| *c != Some(0)).map(|(n, c)| format!("{n} ({c:?})")).collect();
    let leftover = omav_runtime::live_services(&namespace).unwrap_or_default();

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
fn up_realtime(o: &UpOptions, m: &manifest::LoadedManifest, res: &omav_experiment::Resolved, args: &ServiceArgs, mut children: Vec<Running>, start: Instant) -> Result<()> {
    let deadlines: Vec<(String, f64)> = m.manifest.topic.iter().map(|t| (t.name.clone(), t.deadline_ms)).collect();
    let abort = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let live = std::sync::Arc::new(std::sync::Mutex::new(omav_services::collector::LiveStatus::default()));
    let collector = {
        let (res, args, abort, live) = (res.clone(), args.clone(), abort.clone(), live.clone());
        std::thread::spawn(move || omav_services::collector::collect_rt(&res, &args, &deadlines, &abort, &live))
    };
    let tty = !o.json && std::io::IsTerminal::is_terminal(&std::io::stdout());
    let mut shown = Instant::now();
    let plant_idx = children.iter().position(|r| r.name == "plant").context("the manifest has no plant")?;
    let mut failed_early = false;
    loop {
        if matches!(children[plant_idx].child.try_wait(), Ok(Some(_))) {
            break;
        }
        if children.iter_mut().any(|r| matches!(r.child.try_wait(), Ok(Some(s)) if !s.success())) {
            failed_early = true;
            break;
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
        std::thread::sleep(Duration::from_millis(10));
    }
    if tty {
        println!();
    }
    abort.store(true, std::sync::atomic::Ordering::Relaxed);
    for r in &children {
        omav_runtime::signal(r.child.id(), omav_runtime::SIGTERM);
    }
    let statuses = wait_all(&mut children, Instant::now() + GRACE);
    let wall = start.elapsed().as_secs_f64();
    let (metrics, rt, end) = collector.join().map_err(|_| anyhow::anyhow!("the collector thread panicked"))??;
    let failed: Vec<String> = statuses.iter().filter(|(_, c)| *c != Some(0)).map(|(n, c)| format!("{n} ({c:?})")).collect();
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
    v["end"] = format!("{end:?}").into();
    if o.json {
        println!("{v}");
    } else {
        println!("omav up (real time): {} services, {:.1} s", statuses.len(), report.duration_s);
        println!("  latency e2e p50 {} us, p99 {} us, max {} us; deadline misses {misses}", v["latency_e2e_us"]["p50"], v["latency_e2e_us"]["p99"], v["latency_e2e_us"]["max"]);
        println!("  position error rms {:.4} m, collisions {}", report.position_error_rms_m, report.collisions);
        println!("  log: {}", dir.join("run.mcap").display());
    }
    if failed_early || !failed.is_empty() {
        bail!("services failed: {}", failed.join(", "));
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
