//! Fault injection end to end (docs/safety.md): for every service of the vehicle's set, a
//! SIGKILL, a 300 ms SIGSTOP and a SIGTERM mid-contact in the `l_slide` scenario (real time,
//! the real binaries), each detected, its failsafe reached, no collision, recovered after the
//! restart (or the resume); then the supervisor itself killed: the bridge reaches the failsafe
//! on its own and a new supervisor adopts the set. After every run: no process, no iceoryx2
//! service and no dead node left behind.
//!
//! The tests assert what happened and in which order, not how many milliseconds it took: a
//! loaded 2-core CI machine stretches every latency. The figures (`detected_ms`, `failsafe_ms`,
//! `recovered_ms`) stay in `omav up --json`; they are printed here (`--nocapture`) and
//! reported in docs/safety.md.

mod common;
use common::*;
use std::sync::Mutex;
use std::time::Duration;

/// The real-time runs share the machine's two cores: one at a time.
static SERIAL: Mutex<()> = Mutex::new(());

/// Contact starts at ≈ 12.5 s and the slide runs to 27 s: the first fault at 13 s, one every
/// [`SPACING_S`], the run ends one spacing after the last.
const FIRST_FAULT_S: f64 = 13.0;
/// Each fault's recovery must come before the next one (so that every figure is the fault's
/// own): the old bound was a recovery within 1 s, this leaves twice that.
const SPACING_S: f64 = 2.0;

/// Two services' faults in one run (it flies the slide once for both): the kill of each, then
/// the stop of each, then the term of each, [`SPACING_S`] apart, all in contact.
fn fault_matrix(services: [&str; 2]) {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let mut faults = Vec::new();
    for (k, action) in ["kill", "stop", "term"].iter().enumerate() {
        for (j, service) in services.iter().enumerate() {
            let at = FIRST_FAULT_S + SPACING_S * (2 * k + j) as f64;
            let extra = if *action == "stop" { "+300ms" } else { "" };
            faults.push(format!("{action}:{service}@{at}s{extra}"));
        }
    }
    let duration = format!("{}", FIRST_FAULT_S + SPACING_S * faults.len() as f64);
    let mut args = vec!["up", "--scenario", "deploy/scenarios/l_slide.toml", "--duration", duration.as_str(), "--json"];
    for f in &faults {
        args.extend(["--fault", f.as_str()]);
    }
    let v = json(&omav(&args));
    let ns = v["namespace"].as_str().unwrap().to_string();
    let what = services.join("+");
    eprintln!("{what}: collisions {} attitude max {:.2} deg force rmse {} faults {}", v["collisions"], v["attitude_error_max_deg"].as_f64().unwrap(), v["force_rmse_n"], v["faults"]);
    assert_eq!(v["collisions"], 0, "{what}: {v}");
    // The vehicle stayed upright and in the air (it starts on its 0.34 m legs).
    assert!(v["attitude_error_max_deg"].as_f64().unwrap() < 20.0, "{what}: {v}");
    let f = v["faults"].as_array().unwrap();
    assert_eq!(f.len(), faults.len(), "{what}: {v}");
    for (i, spec) in faults.iter().enumerate() {
        assert_eq!(f[i]["fault"], spec.as_str(), "{v}");
        assert_eq!(f[i]["sent"], true, "{spec}: not sent: {v}");
        let get = |k: &str| f[i][k].as_f64().filter(|x| x.is_finite() && *x >= 0.0).unwrap_or_else(|| panic!("{spec}: no {k}: {v}"));
        // Detected: a death through waitpid, a term after the service's clean exit, a stop as
        // a stall (no heartbeat past stall_ms); the failsafe the policy asks for reached; then
        // NOMINAL again, after both and before the next fault.
        let (detected, failsafe, recovered) = (get("detected_ms"), get("failsafe_ms"), get("recovered_ms"));
        assert!(recovered >= detected && recovered >= failsafe, "{spec}: NOMINAL before the failsafe: {v}");
        if i + 1 < faults.len() {
            assert!(recovered < SPACING_S * 1e3, "{spec}: not recovered before the next fault: {v}");
        }
    }
    for service in services {
        let h = v["health"].as_array().unwrap().iter().find(|h| h["service"] == service).unwrap();
        assert_eq!(h["restarts"], 2, "{service}: the kill and the term restart it: {v}");
        assert!(h["stalls"].as_u64().unwrap() >= 1, "{service}: the stop is a stall: {v}");
    }
    // Every failure is one a fault caused.
    for e in v["failures"].as_array().unwrap() {
        assert_eq!(e["by_fault"], true, "{what}: {e} was no fault's: {v}");
    }
    assert_eq!(v["leftover_services"], serde_json::json!([]));
    assert_nothing_left(&ns);
    std::fs::remove_dir_all(std::path::Path::new(v["mcap"].as_str().unwrap()).parent().unwrap()).ok();
}

// Each pair puts a service of the control chain beside one whose loss only degrades the
// flight (or that a different consumer's timeout catches), so no two failsafes are alike.

#[test]
fn ekf_and_recorder_faults_mid_contact() {
    // ekf: the controller holds on the last estimate (its 12 ms timeout alone). recorder:
    // nothing flies differently, DEGRADED once the supervisor knows (stall_ms 200).
    fault_matrix(["ekf", "recorder"]);
}

#[test]
fn controller_and_mocap_driver_faults_mid_contact() {
    // controller: the bridge asks the flight controller to hold (its 15 ms timeout alone).
    // mocap-driver: the EKF's 50 ms mocap timeout.
    fault_matrix(["controller", "mocap-driver"]);
}

#[test]
fn actuator_bridge_and_imu_driver_faults_mid_contact() {
    // actuator-bridge: the flight controller's own 20 ms offboard-loss timeout, seen on its
    // IMU heartbeat. imu-driver: DEGRADED.
    fault_matrix(["actuator-bridge", "imu-driver"]);
}

#[test]
fn trajectory_and_ft_driver_faults_mid_contact() {
    // ft-driver: the EKF's 20 ms FT timeout, then the controller's next step.
    fault_matrix(["trajectory", "ft-driver"]);
}

/// The bridge's actuator commands in a recorded run: (stamp s, safety, lost bits).
fn commands(log: &std::path::Path) -> Vec<(f64, u8, u32)> {
    use omav_messages::RosType;
    let bytes = std::fs::read(log).unwrap();
    let mut out = Vec::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let Ok(m) = m else { break };
        if m.channel.topic.trim_start_matches('/') == omav_messages::topics::ACTUATORS_COMMAND.name {
            let c = omav_messages::ActuatorsCommand::decode_cdr(&m.data).unwrap();
            out.push((c.header.stamp_ns as f64 * 1e-9, c.safety, c.lost));
        }
    }
    out
}

/// `omav ARGS` in a process group of its own, output discarded: a supervisor the test will
/// SIGKILL (its set must not share the test's group).
fn spawn_own_group(args: &[&str]) -> std::process::Child {
    use std::os::unix::process::CommandExt;
    std::process::Command::new(env!("CARGO_BIN_EXE_omav")).args(args).current_dir(root()).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).process_group(0).spawn().unwrap()
}

#[test]
fn with_the_supervisor_killed_the_set_flies_to_its_end_then_ends_by_itself_leaving_nothing() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let ns = format!("orphan{}", std::process::id());
    let mut up = spawn_own_group(&["up", "--namespace", &ns, "--duration", "8"]);
    wait_until("the set's nine processes", Duration::from_secs(60), || set_running(&ns));
    // In flight (the recorder has logged 2 s), the supervisor dies.
    wait_for_log(&ns, "2 s of flight", Duration::from_secs(60), |p| p.sim_time_s >= 2.0);
    assert!(omav_runtime::signal(up.id(), omav_runtime::SIGKILL));
    up.wait().unwrap();
    assert_eq!(service_processes(&ns).len(), 9, "the set flies on without its supervisor");
    // The plant ends the run at 8 s; with nobody to stop them, the others end on their own.
    wait_until("the plant's end", Duration::from_secs(60), || !service_processes(&ns).iter().any(|c| c.contains(" service plant ")));
    let plant_gone = std::time::Instant::now();
    wait_until("every service's end", Duration::from_secs(60), || service_processes(&ns).is_empty());
    eprintln!("orphaned set: every service ended {:.2} s after the plant", plant_gone.elapsed().as_secs_f64());
    assert_nothing_left(&ns);
    assert_eq!(omav_runtime::clean_dead_nodes().unwrap(), 0, "the dead supervisor's iceoryx2 node was cleaned by its set");
    // The recorder finished its log (summary and footer written): the whole run is there.
    let log = run_dir(&ns).join("run.mcap");
    let bytes = std::fs::read(&log).unwrap();
    assert!(matches!(mcap::Summary::read(&bytes), Ok(Some(_))), "the recorder ended cleanly: its log has a summary");
    assert!(progress(&log).sim_time_s > 7.0, "{:?}", progress(&log));
    std::fs::remove_dir_all(run_dir(&ns)).ok();
}

/// The sim/truth stamps (s) of a log, first and last.
fn truth_span(log: &std::path::Path) -> Option<(f64, f64)> {
    use omav_messages::RosType;
    let bytes = std::fs::read(log).ok()?;
    let mut span: Option<(f64, f64)> = None;
    for m in mcap::MessageStream::new(&bytes).ok()? {
        let Ok(m) = m else { break };
        if m.channel.topic.trim_start_matches('/') == omav_messages::topics::SIM_TRUTH.name {
            let t = omav_messages::SimTruth::decode_cdr(&m.data).ok()?.header.stamp_ns as f64 * 1e-9;
            span = Some(span.map_or((t, t), |(a, _)| (a, t)));
        }
    }
    span
}

/// Reads a log with the independent Python reader's indexed mode (`mcap.reader.make_reader`,
/// the summary's chunk indexes), if that package is here: its message count.
fn python_indexed_count(log: &std::path::Path) -> Option<u64> {
    let code = "import sys\nfrom mcap.reader import make_reader\nr = make_reader(open(sys.argv[1], 'rb'))\nprint(sum(1 for _ in r.iter_messages()))";
    let o = std::process::Command::new("python3").args(["-c", code]).arg(log).output().ok()?;
    if !o.status.success() {
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("No module named 'mcap'"), "the Python reader refused {}: {err}", log.display());
        return None;
    }
    String::from_utf8_lossy(&o.stdout).trim().parse().ok()
}

#[test]
fn a_recorder_killed_mid_run_loses_only_its_open_chunk_and_its_down_time_and_every_file_opens_indexed() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let v = json(&omav(&["up", "--duration", "14", "--fault", "kill:recorder@8s", "--json"]));
    let files: Vec<std::path::PathBuf> = v["mcap_files"].as_array().unwrap().iter().map(|f| f.as_str().unwrap().into()).collect();
    assert_eq!(files.len(), 2, "the killed recorder's file and its restart's: {v}");
    // The killed one has no summary: indexed readers see nothing until it is recovered.
    let killed = std::fs::read(&files[0]).unwrap();
    assert!(!matches!(mcap::Summary::read(&killed), Ok(Some(_))), "a SIGKILLed writer cannot have written its summary");
    let recovered = files[0].with_extension("recovered.mcap");
    let o = omav(&["log", "recover", files[0].to_str().unwrap()]);
    assert_eq!(o.code, 0, "{}", o.stderr);
    eprintln!("{}", o.stdout.trim());
    for f in [&recovered, &files[1]] {
        let bytes = std::fs::read(f).unwrap();
        let s = mcap::Summary::read(&bytes).unwrap().unwrap_or_else(|| panic!("{} has no summary", f.display()));
        let n = s.stats.as_ref().unwrap().message_count;
        assert!(n > 1000, "{}: {n} messages", f.display());
        // The recorder writes the scene's standard channels too, a new file its static
        // transforms again (issue 17 §1; decoded by rosbags in tests/plot.rs).
        let count = |topic: &str| s.channels.values().find(|c| c.topic == topic).and_then(|c| s.stats.as_ref().unwrap().channel_message_counts.get(&c.id).copied()).unwrap_or(0);
        assert_eq!(count("/tf_static"), 1, "{}: /tf_static", f.display());
        assert!(count("/tf") > 100 && count("/scene/markers") > 10, "{}: /tf {}, markers {}", f.display(), count("/tf"), count("/scene/markers"));
        if let Some(py) = python_indexed_count(f) {
            assert_eq!(py, n, "{}: the Python reader's indexed count", f.display());
        } else {
            eprintln!("python mcap not installed: the independent indexed read skipped");
        }
    }
    // What is lost, in two parts. Before the kill: what the recorder had taken but not yet
    // written, at most its flush period plus how far it may lag the set. After: the time it was
    // down, the supervisor's restart and the new process's start-up, which the machine sets
    // (reported, not asserted).
    let (_, end0) = truth_span(&recovered).unwrap();
    let (start1, _) = truth_span(&files[1]).unwrap();
    let fault = &v["faults"][0];
    let killed_at = fault["sent_sim_s"].as_f64().unwrap_or_else(|| panic!("the kill's time on the log's clock: {v}"));
    let m = omav_kit::manifest::load(&root().join("deploy/sim.toml")).unwrap();
    let rec = v["health"].as_array().unwrap().iter().find(|h| h["service"] == "recorder").unwrap();
    // A recorder never stalled lagged the set by less than its stall limit; one that did
    // (at nice 10 on a loaded machine) by less than the supervisor's stall kill.
    let lag_s = if rec["stalls"] == 0 { m.manifest.service.iter().find(|s| s.name == "recorder").unwrap().stall_ms * 1e-3 } else { omav_supervisor::watch::STALL_KILL_NS as f64 * 1e-9 };
    let unflushed_s = omav_svc_recorder::FLUSH_PERIOD_NS as f64 * 1e-9 + lag_s;
    eprintln!(
        "recorder killed at {killed_at:.3} s: {:.3} s unwritten before it (bound {unflushed_s:.3} s), down {:.3} s after it (restarted {} ms after the kill); {:.3} s of sim/truth missing ({end0:.3} → {start1:.3})",
        killed_at - end0,
        start1 - killed_at,
        fault["restarted_ms"],
        start1 - end0
    );
    assert_eq!(rec["restarts"], 1, "{v}");
    assert!(killed_at - end0 <= unflushed_s, "the killed recorder's file ends {:.3} s before the kill: more than its flush period and stall limit ({unflushed_s:.3} s)", killed_at - end0);
    assert!(end0 < start1 && killed_at < start1, "the restarted recorder's log starts after the kill and the killed one's end ({end0:.3}, {killed_at:.3} → {start1:.3})");
    std::fs::remove_dir_all(files[0].parent().unwrap()).ok();
}

#[test]
fn with_the_supervisor_dead_the_bridge_fails_safe_alone_and_a_new_supervisor_adopts_the_set() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let ns = format!("adopt{}", std::process::id());
    let mut up = spawn_own_group(&["up", "--namespace", &ns, "--scenario", "deploy/scenarios/l_slide.toml", "--duration", "24", "--json"]);
    // Mid-contact (the recorder has logged the tool on the table for half a second), the
    // supervisor dies (SIGKILL: no chance to stop its set), then the controller.
    wait_until("the set's nine processes", Duration::from_secs(60), || set_running(&ns));
    let at_kill = wait_for_log(&ns, "the tool in contact for 0.5 s", Duration::from_secs(90), |p| p.contact_since_s.is_some_and(|t| p.sim_time_s - t >= 0.5));
    assert!(omav_runtime::signal(up.id(), omav_runtime::SIGKILL));
    up.wait().unwrap();
    assert_eq!(service_processes(&ns).len(), 9, "the set flies on without its supervisor");
    let o = omav(&["fault", "kill", "controller", "--namespace", &ns]);
    assert_eq!(o.code, 0, "{}", o.stderr);
    // Until the bridge's own failsafe is on the record: the commands it sends alone.
    let log = run_dir(&ns).join("run.mcap");
    let mut size = 0;
    wait_until("the bridge's FC_HOLD in the log", Duration::from_secs(60), || {
        let s = std::fs::metadata(&log).map(|m| m.len()).unwrap_or(0);
        std::mem::replace(&mut size, s) != s && commands(&log).iter().any(|c| c.0 > at_kill.sim_time_s && c.1 >= omav_messages::safety::FC_HOLD && c.2 & omav_messages::lost::CONTROL != 0)
    });
    assert!(!service_processes(&ns).iter().any(|c| c.contains(" service controller ")), "the controller is dead");
    // A second supervisor on the same namespace is refused; --adopt takes the set over.
    let o = omav(&["up", "--namespace", &ns, "--duration", "2"]);
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("--adopt"), "{}", o.stderr);
    let v = json(&omav(&["up", "--adopt", &ns, "--json"]));
    eprintln!("adopted: collisions {} restarts {} modes {}", v["collisions"], v["health"], v["mode_changes"]);
    assert_eq!(v["adopted"], true);
    assert_eq!(v["collisions"], 0, "{v}");
    let h = v["health"].as_array().unwrap().iter().find(|h| h["service"] == "controller").unwrap();
    assert_eq!(h["restarts"], 1, "the adopter restarts the missing controller: {v}");
    // The adopter finds the controller missing (FAILSAFE), restarts it, NOMINAL again (the
    // set's own end may add a DEGRADED as its services stop: not asserted on).
    let modes = v["mode_changes"].as_array().unwrap();
    let failsafe = modes.iter().position(|m| m["mode"] == "FAILSAFE").unwrap_or_else(|| panic!("the adopter never saw the controller missing: {v}"));
    assert!(modes[failsafe..].iter().any(|m| m["mode"] == "NOMINAL"), "never NOMINAL after the adoption: {v}");
    // With no supervisor alive, the bridge's own timeout asked the flight controller to hold
    // (safety FC_HOLD, lost CONTROL) after the controller's last command, and the set flew on
    // the flight controller until the adopter restarted the controller; no collision at any
    // time (the plant's count covers the whole flight).
    let log = std::path::PathBuf::from(v["mcap"].as_str().unwrap());
    let cmds = commands(&log);
    // (The first hold after the supervisor's death: a controller silent past the bridge's
    // timeout on a loaded machine before it, issue 16's spurious failsafe, is not this one.)
    let first_hold = cmds.iter().position(|c| c.0 > at_kill.sim_time_s && c.1 >= omav_messages::safety::FC_HOLD && c.2 & omav_messages::lost::CONTROL != 0).expect("the bridge failed safe on its own");
    let (t_hold, _, _) = cmds[first_hold];
    let t_last = cmds[..first_hold].iter().rev().find(|c| c.1 < omav_messages::safety::FC_HOLD).map(|c| c.0).expect("controller commands before the hold");
    eprintln!(
        "supervisor killed at ≥ {:.3} s (contact since {:.3} s), last controller command at {t_last:.3} s, bridge FC_HOLD at {t_hold:.3} s ({:.1} ms later)",
        at_kill.sim_time_s,
        at_kill.contact_since_s.unwrap(),
        (t_hold - t_last) * 1e3
    );
    assert!(t_hold > at_kill.sim_time_s && t_hold > t_last, "FC_HOLD at {t_hold:.3} s: before the supervisor's death ({:.3} s) or the last command ({t_last:.3} s)", at_kill.sim_time_s);
    assert!(cmds.iter().any(|c| c.0 > t_hold && c.1 == omav_messages::safety::NOMINAL), "back to NOMINAL after the adoption");
    assert_nothing_left(&ns);
    assert_eq!(omav_runtime::clean_dead_nodes().unwrap(), 0, "stale iceoryx2 nodes left");
    std::fs::remove_dir_all(log.parent().unwrap()).ok();
}

#[test]
fn the_supervisor_speaks_systemds_notify_protocol() {
    // What `Type=notify` and `WatchdogSec` need: READY=1 once the set is up, then WATCHDOG=1
    // at a quarter of the period, on the socket systemd names.
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = TmpDir::new("notify");
    let path = tmp.0.join("notify.sock");
    let sock = std::os::unix::net::UnixDatagram::bind(&path).unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_omav"))
        .args(["up", "--duration", "3", "--json"])
        .env("NOTIFY_SOCKET", &path)
        .env("WATCHDOG_USEC", "400000")
        .current_dir(root())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let reader = std::thread::spawn(move || {
        let mut got = Vec::new();
        let mut buf = [0u8; 256];
        while let Ok(n) = sock.recv(&mut buf) {
            got.push(String::from_utf8_lossy(&buf[..n]).into_owned());
            if got.len() >= 6 {
                break;
            }
        }
        got
    });
    let v = json(&finish(child, "omav up with NOTIFY_SOCKET"));
    let got = reader.join().unwrap();
    assert_eq!(got.first().map(String::as_str), Some("READY=1"), "{got:?}");
    // 3 s at one ping per 100 ms: the reader stops at five.
    assert!(got.iter().filter(|m| *m == "WATCHDOG=1").count() >= 5, "{got:?}");
    assert_nothing_left(v["namespace"].as_str().unwrap());
}

#[test]
fn the_install_script_stages_the_set_and_the_unit_verifies() {
    let tmp = TmpDir::new("install");
    let install = || {
        let o = std::process::Command::new("bash")
            .arg(root().join("deploy/install.sh"))
            .args(["--prefix", tmp.0.to_str().unwrap(), "--no-systemd"])
            .env("OMAV_BIN", env!("CARGO_BIN_EXE_omav"))
            .current_dir(root())
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    install();
    for f in [
        "usr/local/bin/omav",
        "etc/omav/nuc.toml",
        "etc/omav/sim.toml",
        "etc/omav/params/vehicle.toml",
        "etc/omav/scenarios/hover.toml",
        "etc/systemd/system/omav-supervisor.service",
        "usr/local/share/doc/omav/deploy.md",
    ] {
        assert!(tmp.0.join(f).exists(), "{f} not installed");
    }
    // The signing key, made once, owner-only, and kept by a second install.
    use std::os::unix::fs::PermissionsExt;
    let key = tmp.0.join("etc/omav/mavlink.key");
    assert_eq!(std::fs::metadata(&key).unwrap().permissions().mode() & 0o777, 0o600);
    let before = std::fs::read(&key).unwrap();
    // The ground link's dictionary and the operator's credentials, owner-only, kept too.
    let (users, cred) = (tmp.0.join("etc/omav/link/users"), tmp.0.join("etc/omav/link/operator.cred"));
    for f in [&users, &cred] {
        assert_eq!(std::fs::metadata(f).unwrap().permissions().mode() & 0o777, 0o600, "{}", f.display());
    }
    let users_before = std::fs::read(&users).unwrap();
    assert!(String::from_utf8_lossy(&users_before).starts_with("operator:"), "the operator is the dictionary's user");
    install();
    assert_eq!(std::fs::read(&key).unwrap(), before, "a second install keeps the key");
    assert_eq!(std::fs::read(&users).unwrap(), users_before, "and the link's dictionary");
    // The staged manifest validates where the unit runs it from: on this machine, which has
    // not the vehicle's devices, everything but them.
    let o = std::process::Command::new(tmp.0.join("usr/local/bin/omav")).args(["up", "--check", "--manifest", "nuc.toml"]).current_dir(tmp.0.join("etc/omav")).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success() || err.lines().all(|l| l.contains("/dev/ttyACM0") || l.contains("enp2s0") || l.contains("enp3s0")), "{err}");
    let o = std::process::Command::new("bash").arg(root().join("deploy/install.sh")).arg("--bogus").current_dir(root()).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("unknown option --bogus"));
    // The unit, with ExecStart pointing at the staged binary, passes systemd's own check
    // (where systemd-analyze exists).
    let unit = std::fs::read_to_string(tmp.0.join("etc/systemd/system/omav-supervisor.service")).unwrap();
    let unit = unit.replace("/usr/local/bin/omav", tmp.0.join("usr/local/bin/omav").to_str().unwrap());
    let check = tmp.0.join("omav-supervisor.service");
    std::fs::write(&check, unit).unwrap();
    match std::process::Command::new("systemd-analyze").arg("verify").arg(&check).output() {
        Ok(o) => {
            let err = String::from_utf8_lossy(&o.stderr).to_string();
            // Only what concerns our unit: a container's systemd also complains about its own.
            let ours: Vec<&str> = err.lines().filter(|l| l.contains("omav-supervisor")).collect();
            assert!(ours.is_empty(), "systemd-analyze verify: {ours:?}");
        }
        Err(e) => eprintln!("systemd-analyze not available ({e}): the unit's syntax is not checked here"),
    }
}

/// Whose deadline miss (services/supervisor/src/witness.rs): every service of the set stopped
/// at once for 30 ms from outside the supervisor, as a hypervisor that takes the machine stops
/// them (the tick source too), makes misses on the chain's topics that are the machine's; the
/// controller alone stopped for 30 ms makes its own topic's miss, which is the stack's (the
/// tick source ran on time through it).
#[test]
fn a_stall_of_the_whole_set_is_the_machines_miss_and_a_stopped_controller_the_stacks() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let ns = format!("whose{}", std::process::id());
    let up = spawn_omav(&["up", "--namespace", &ns, "--duration", "8", "--json"]);
    wait_until("every service running as its own process", Duration::from_secs(60), || set_running(&ns));
    let at = wait_for_log(&ns, "2 s of simulated flight in the log", Duration::from_secs(60), |p| p.sim_time_s >= 2.0).sim_time_s;
    let stop_for_30_ms = |pids: &[u32]| {
        for &p in pids {
            assert!(omav_runtime::signal(p, omav_runtime::SIGSTOP));
        }
        std::thread::sleep(Duration::from_millis(30)); // the stall's length
        for &p in pids {
            assert!(omav_runtime::signal(p, omav_runtime::SIGCONT));
        }
    };
    let all = service_pids(&ns);
    assert!(all.len() >= 9, "{all:?}");
    stop_for_30_ms(&all.iter().map(|(p, _)| *p).collect::<Vec<_>>());
    wait_for_log(&ns, "a second more of flight", Duration::from_secs(30), |p| p.sim_time_s >= at + 1.0);
    let controller: Vec<u32> = all.iter().filter(|(_, c)| c.contains(" service controller ")).map(|(p, _)| *p).collect();
    assert_eq!(controller.len(), 1, "{all:?}");
    stop_for_30_ms(&controller);
    let v = json(&finish(up, "the set"));
    eprintln!(
        "deadline misses {} ({}; the machine's {}: {}; the stack's {}), the machine's stalls {}",
        v["deadline_misses"], v["deadline_misses_by_topic"], v["deadline_misses_machine"], v["deadline_misses_machine_by_topic"], v["deadline_misses_stack"], v["machine_stalls"]
    );
    let stalls = &v["machine_stalls"];
    assert_eq!(stalls["witness"], "sim/clock", "{v}");
    assert!(stalls["count"].as_u64().unwrap() >= 1 && stalls["longest_ms"].as_f64().unwrap() >= 25.0, "the whole set's stop seen: {v}");
    let (all_by, machine_by) = (&v["deadline_misses_by_topic"], &v["deadline_misses_machine_by_topic"]);
    let n = |m: &serde_json::Value, t: &str| m[t].as_u64().unwrap_or(0);
    // The whole set's stop: the tick source's own gap and the chain's after it, the machine's.
    for t in ["sim/clock", "sensors/ft", "estimate/state", "control/wrench"] {
        assert!(n(machine_by, t) >= 1, "{t}: the machine's stall: {v}");
    }
    // The controller's stop: one more miss on its topic, the stack's.
    assert!(n(all_by, "control/wrench") > n(machine_by, "control/wrench"), "the stopped controller's miss is the stack's: {v}");
    assert_eq!(v["deadline_misses_stack"].as_u64().unwrap() + v["deadline_misses_machine"].as_u64().unwrap(), v["deadline_misses"].as_u64().unwrap(), "{v}");
    assert_nothing_left(&ns);
}
