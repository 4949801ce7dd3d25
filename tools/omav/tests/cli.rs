//! End-to-end tests of the `omav` command: the real binary, spawned, with a watchdog.

mod common;
use common::*;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The real-time tests fly in real time: they run alone (write), everything else that
/// spawns a set or a lockstep run beside the others (read), so that no real-time run shares
/// the two cores with a lockstep run going as fast as it can.
static MACHINE: std::sync::RwLock<()> = std::sync::RwLock::new(());

fn alone() -> std::sync::RwLockWriteGuard<'static, ()> {
    MACHINE.write().unwrap_or_else(|e| e.into_inner())
}

fn shared() -> std::sync::RwLockReadGuard<'static, ()> {
    MACHINE.read().unwrap_or_else(|e| e.into_inner())
}

fn without_timing(mut v: serde_json::Value) -> serde_json::Value {
    let m = v.as_object_mut().unwrap();
    m.remove("wall_time_s");
    m.remove("realtime_factor");
    v
}

#[test]
fn hover_json_has_the_fields_and_the_same_seed_gives_the_same_figures() {
    let _g = shared();
    let a = json(&omav(&["experiment", "deploy/scenarios/hover.toml", "--json", "--seed", "1"]));
    for k in ["duration_s", "realtime_factor", "position_error_rms_m", "attitude_error_max_deg", "collisions"] {
        assert!(a.get(k).is_some(), "missing {k}");
    }
    assert_eq!(a["duration_s"], 25.0);
    assert_eq!(a["collisions"], 0);
    let b = json(&omav(&["experiment", "deploy/scenarios/hover.toml", "--json", "--seed", "1"]));
    assert_eq!(without_timing(a.clone()), without_timing(b));
    let c = json(&omav(&["experiment", "deploy/scenarios/hover.toml", "--json", "--seed", "2"]));
    assert_ne!(without_timing(a)["position_error_rms_m"], without_timing(c)["position_error_rms_m"]);
}

#[test]
fn force_loop_reports_the_margins_and_the_montecarlo_sweep_runs_each_stiffness() {
    let _g = shared();
    // The shipped design keeps both margins on every contact; the gains before issue 19
    // (k_p 0.5, k_i 4, damping 8) lose them from 10 kN/m on, as the simulator showed.
    let v = json(&omav(&["force-loop", "deploy/scenarios/l_slide.toml", "--json"]));
    let loops = v["loops"].as_array().unwrap();
    assert_eq!(loops.len(), 8, "{v}");
    assert!(loops.iter().all(|l| l["stable"] == true), "{v}");
    let old = json(&omav(&["force-loop", "deploy/scenarios/l_slide.toml", "--json", "--k-p", "0.5", "--k-i", "4", "--damping", "8"]));
    let unstable: Vec<f64> = old["loops"].as_array().unwrap().iter().filter(|l| l["stable"] == false).map(|l| l["contact_stiffness_n_per_m"].as_f64().unwrap()).collect();
    assert!(!unstable.is_empty() && unstable.iter().all(|k| *k >= 10_000.0), "{old}");
    let dir = TmpDir::new("force_loop");
    omav(&["force-loop", "deploy/scenarios/l_slide.toml", "--out", dir.0.to_str().unwrap()]);
    let svg = std::fs::read_to_string(dir.0.join("force_loop_bode.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("100 kN/m"));
    // A sweep: one block of figures per stiffness, each with its own stiffness.
    let s = json(&omav(&["montecarlo", "deploy/scenarios/static_push.toml", "--seeds", "1", "--json", "--contact-stiffness", "3000,10000"]));
    let sweep = s["sweep"].as_array().unwrap();
    assert_eq!(sweep.len(), 2, "{s}");
    assert_eq!(sweep[1]["contact_stiffness_n_per_m"], 10000.0);
    assert!(sweep.iter().all(|x| x["force_rmse_n"]["mean"].as_f64().is_some_and(|r| r > 0.0)), "{s}");
    // A stiffness out of range is refused before anything runs.
    let out = Command::new(env!("CARGO_BIN_EXE_omav")).args(["montecarlo", "deploy/scenarios/static_push.toml", "--contact-stiffness", "-5"]).current_dir(root()).output().unwrap();
    assert_eq!(out.status.code(), Some(2), "{out:?}");
}

/// A variant of a shipped task in `dir` (a temp dir: never the source tree), its
/// `params_dir` pointing at the shipped parameters, and a scenario `scenario_NAME` that flies
/// it in the shipped `world`: returns the scenario's path.
fn write_tmp(dir: &TmpDir, name: &str, text: &str, world: &str) -> PathBuf {
    let p = dir.0.join(name);
    let params = root().join("deploy/params");
    let t = text.replace("params_dir = \"../params\"", &format!("params_dir = {:?}", params.to_str().unwrap()));
    assert_ne!(t, text, "the task's params_dir is not ../params");
    std::fs::write(&p, t).unwrap();
    let sc = dir.0.join(format!("scenario_{name}"));
    let w = root().join("deploy/worlds").join(world);
    std::fs::write(&sc, format!("name = \"variant\"\ntask = {:?}\nworld = {:?}\n", p.to_str().unwrap(), w.to_str().unwrap())).unwrap();
    sc
}

#[test]
fn a_bad_scenario_is_an_error_naming_file_and_key() {
    let _g = shared();
    let tmp = TmpDir::new("scenario");
    let hover = std::fs::read_to_string(root().join("deploy/tasks/hover.toml")).unwrap();
    let p = write_tmp(&tmp, "unknown_key.toml", &hover.replace("duration_s = 25.0", "duration_s = 25.0\nduraton = 3"), "hover.toml");
    let o = omav(&["experiment", p.to_str().unwrap(), "--json"]);
    assert_ne!(o.code, 0);
    assert!(o.stderr.contains("unknown_key.toml") && o.stderr.contains("duraton"), "{}", o.stderr);
    assert!(!o.stderr.contains("panicked"), "{}", o.stderr);

    let p = write_tmp(&tmp, "bad_range.toml", &hover.replace("control_rate_hz = 200.0", "control_rate_hz = -5.0"), "hover.toml");
    let o = omav(&["experiment", p.to_str().unwrap(), "--json"]);
    assert_ne!(o.code, 0);
    assert!(o.stderr.contains("bad_range.toml") && o.stderr.contains("control_rate_hz"), "{}", o.stderr);

    let p = write_tmp(&tmp, "bad_rate.toml", &hover.replace("control_rate_hz = 200.0", "control_rate_hz = 300.0"), "hover.toml");
    let o = omav(&["experiment", p.to_str().unwrap()]);
    assert_ne!(o.code, 0);
    assert!(o.stderr.contains("bad_rate.toml") && o.stderr.contains("control_rate_hz") && o.stderr.contains("divide"), "{}", o.stderr);

    let o = omav(&["experiment", "deploy/scenarios/does_not_exist.toml"]);
    assert_ne!(o.code, 0);
    assert!(o.stderr.contains("does_not_exist.toml"), "{}", o.stderr);

    // Geometry below the ground: the start, and a waypoint.
    let p = write_tmp(&tmp, "underground.toml", &hover.replacen("position_w_m = [0.0, 0.0, 0.2]", "position_w_m = [0.0, 0.0, -0.3]", 1), "hover.toml");
    let o = omav(&["experiment", p.to_str().unwrap()]);
    assert_ne!(o.code, 0);
    assert!(o.stderr.contains("underground.toml") && o.stderr.contains("initial.position_w_m") && o.stderr.contains("below the ground"), "{}", o.stderr);
    // A wrong workpiece index is reported at the waypoint that names it (the fourth).
    let push = std::fs::read_to_string(root().join("deploy/tasks/static_push.toml")).unwrap();
    let p = write_tmp(&tmp, "bad_workpiece.toml", &push.replacen("workpiece = 0", "workpiece = 7", 1), "wall.toml");
    let o = omav(&["experiment", p.to_str().unwrap()]);
    assert_ne!(o.code, 0);
    assert!(o.stderr.contains("waypoint[3].workpiece") && o.stderr.contains("no workpiece 7"), "{}", o.stderr);
    // A task's workpiece the world has no body for: named, with the world's file.
    let p = write_tmp(&tmp, "no_body.toml", &push.replacen("name = \"wall\"", "name = \"door\"", 1), "wall.toml");
    let o = omav(&["experiment", p.to_str().unwrap()]);
    assert_ne!(o.code, 0);
    assert!(o.stderr.contains("wall.toml") && o.stderr.contains("\"door\""), "{}", o.stderr);
    // Two workpieces of one name.
    let twice = push.clone() + "\n[[workpiece]]\nname = \"wall\"\nposition_w_m = [3.0, 0.0, 1.0]\nq_wp = [1.0, 0.0, 0.0, 0.0]\nhalf_size_m = [0.5, 0.5]\n";
    let p = write_tmp(&tmp, "twice.toml", &twice, "wall.toml");
    let o = omav(&["experiment", p.to_str().unwrap()]);
    assert_ne!(o.code, 0);
    assert!(o.stderr.contains("twice.toml") && o.stderr.contains("workpiece[1].name") && o.stderr.contains("twice"), "{}", o.stderr);
    // A world where a run wants a task or a scenario; a task alone where a plant would fly it
    // in an empty world.
    let o = omav(&["experiment", "deploy/worlds/wall.toml"]);
    assert_ne!(o.code, 0);
    assert!(o.stderr.contains("wall.toml") && o.stderr.contains("a world file"), "{}", o.stderr);
    let o = omav(&["up", "--task", "deploy/tasks/hover.toml", "--check"]);
    assert_ne!(o.code, 0);
    assert!(o.stderr.contains("a task alone is the vehicle's"), "{}", o.stderr);
}

#[test]
fn command_line_numbers_are_checked_before_anything_starts() {
    for d in ["-1", "0", "nan", "inf", "ten"] {
        let o = omav(&["up", &format!("--duration={d}")]);
        assert_eq!(o.code, 2, "--duration {d}: {}", o.stderr);
        assert!(o.stderr.contains("--duration") && o.stderr.contains(d), "--duration {d}: {}", o.stderr);
    }
    // A fault past the run's end would never fire: refused.
    let o = omav(&["up", "--duration", "5", "--fault", "kill:ekf@8s"]);
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("past the run's end"), "{}", o.stderr);
}

#[test]
fn a_service_that_cannot_start_fails_the_set_naming_its_error() {
    let _g = alone();
    let tmp = TmpDir::new("nostart");
    let text = std::fs::read_to_string(root().join("deploy/sim.toml")).unwrap();
    let scenario = format!("scenario = {:?}", root().join("deploy/scenarios/hover.toml").to_str().unwrap());
    // The controller's source is not one there is: clap takes the string, the service refuses it.
    let bad = text.replacen("scenario = \"scenarios/hover.toml\"", &scenario, 1);
    let bad = bad.replacen("name = \"controller\"", "name = \"controller\"\nargs = [\"--source\", \"bogus\"]", 1);
    assert!(bad.contains("bogus"));
    let p = tmp.0.join("nostart.toml");
    std::fs::write(&p, bad).unwrap();
    let ns = format!("nostart{}", std::process::id());
    let o = omav(&["up", "--manifest", p.to_str().unwrap(), "--namespace", &ns, "--duration", "30", "--json"]);
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(o.stderr.contains("controller") && o.stderr.contains("bogus"), "the service and its error are named: {}", o.stderr);
    let v: serde_json::Value = serde_json::from_str(o.stdout.lines().last().unwrap_or("{}")).unwrap_or_default();
    if v.is_object() {
        assert_eq!(v["end"], "Failed", "the JSON's end agrees with the exit code: {v}");
        assert!(v["duration_s"].as_f64().unwrap_or(0.0) < 30.0, "the set did not fly on to --duration: {v}");
    }
    assert_nothing_left(&ns);
    // The others were stopped only once they had started: no half-made iceoryx2 node is left.
    assert_eq!(omav_runtime::clean_dead_nodes().unwrap(), 0, "dead iceoryx2 nodes left");
    std::fs::remove_dir_all(run_dir(&ns)).ok();
}

#[test]
fn the_log_reads_back_with_schemas_statistics_and_no_gaps() {
    let _g = shared();
    let tmp = TmpDir::new("log");
    let log = tmp.0.join("hover_log.mcap");
    let o = omav(&["experiment", "deploy/scenarios/hover.toml", "--seed", "3", "--log", log.to_str().unwrap()]);
    assert_eq!(o.code, 0, "{}", o.stderr);
    let stats = check_log(&log);
    assert!(stats > 100_000, "{stats}");
}

/// Reads an MCAP back: a schema (ros2msg, CDR) on every channel, a Statistics record, every
/// message decodes, no sequence gap per channel (MCAP's nor the header's), the run metadata.
/// Returns the message count.
fn check_log(log: &Path) -> u64 {
    let bytes = std::fs::read(log).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().expect("summary section");
    let stats = summary.stats.as_ref().expect("a Statistics record");
    for ch in summary.channels.values() {
        let s = ch.schema.as_ref().unwrap_or_else(|| panic!("channel {} has no schema", ch.topic));
        assert_eq!(s.encoding, "ros2msg");
        assert_eq!(ch.message_encoding, "cdr");
    }
    let names: Vec<String> = summary.channels.values().map(|c| c.topic.clone()).collect();
    for t in ["/sim/truth", "/sensors/ft", "/hw/mocap", "/control/wrench", "/actuators/command"] {
        assert!(names.iter().any(|n| n == t), "no channel {t}");
    }
    // Every message of ours decodes; per channel, the MCAP sequence and the header seq have no
    // gaps. The scene's standard ROS 2 channels (/tf, /scene/...) have their own types: their
    // MCAP sequence is checked here, their decoding by rosbags (tests/plot.rs).
    let mut last: std::collections::HashMap<u16, (u32, u64)> = Default::default();
    let mut n = 0u64;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let schema = m.channel.schema.as_ref().unwrap();
        n += 1;
        if !schema.name.starts_with("omav_msgs/") {
            assert!(omav_log::scene::CHANNELS.iter().any(|(t, s)| *t == m.channel.topic && *s == schema.name), "{} ({}) is neither ours nor the scene's", m.channel.topic, schema.name);
            if let Some((s, _)) = last.get(&m.channel.id) {
                assert_eq!(m.sequence, s + 1, "{}", m.channel.topic);
            }
            last.insert(m.channel.id, (m.sequence, 0));
            continue;
        }
        omav_log::decode_by_schema(&schema.name, &m.data).unwrap_or_else(|e| panic!("{}: {e}", m.channel.topic));
        // The header is the first field: seq is the first uint64 after the 4-byte encapsulation.
        let seq = u64::from_le_bytes(m.data[4..12].try_into().unwrap());
        if let Some((s, h)) = last.get(&m.channel.id) {
            assert_eq!(m.sequence, s + 1, "{}", m.channel.topic);
            assert_eq!(seq, h + 1, "header seq gap on {}", m.channel.topic);
        }
        last.insert(m.channel.id, (m.sequence, seq));
    }
    assert_eq!(n, stats.message_count);
    let meta: Vec<&str> = summary.metadata_indexes.iter().map(|m| m.name.as_str()).collect();
    for k in ["run", "scenario", "params"] {
        assert!(meta.contains(&k), "metadata {k} missing: {meta:?}");
    }
    n
}

#[test]
fn the_process_set_in_lockstep_equals_the_in_process_run_and_leaves_nothing_behind() {
    let _g = shared();
    for seed in ["1", "2"] {
        let a = json(&omav(&["experiment", "deploy/scenarios/hover.toml", "--json", "--seed", seed]));
        let o = omav(&["up", "--lockstep", "--scenario", "deploy/scenarios/hover.toml", "--json", "--seed", seed]);
        let mut b = json(&o);
        // Every service ran as its own process and none is left, nor any iceoryx2 service.
        let procs: Vec<String> = b["processes"].as_array().unwrap().iter().map(|p| p.as_str().unwrap().to_string()).collect();
        for s in ["plant", "ft-driver", "imu-driver", "mocap-driver", "ekf", "trajectory", "controller", "actuator-bridge", "recorder"] {
            assert!(procs.iter().any(|p| p == s), "{s} did not run: {procs:?}");
        }
        assert_eq!(b["leftover_services"], serde_json::json!([]), "{}", o.stdout);
        let log = PathBuf::from(b["mcap"].as_str().unwrap());
        assert!(check_log(&log) > 100_000);
        std::fs::remove_dir_all(log.parent().unwrap()).ok();
        let m = b.as_object_mut().unwrap();
        for k in ["mode", "namespace", "processes", "mcap", "mcap_files", "leftover_services", "dead_nodes_cleaned", "failures", "end", "exit_code"] {
            m.remove(k);
        }
        // The in-process run's own figures: the estimator's bias errors and re-tares need its
        // state beside the plant's true biases, which the set keeps in two processes, and the
        // force guard's touches and the surfaces not found are the controller's own counts.
        let mut a = a;
        for k in ["gyro_bias_error_rms_radps", "accel_bias_error_rms_mps2", "ft_bias_error_end_n", "ft_retares", "ft_retares_refused", "early_touches", "surfaces_not_found"] {
            assert!(a.as_object_mut().unwrap().remove(k).is_some(), "the in-process run reports {k}");
        }
        assert_eq!(without_timing(a), without_timing(b), "seed {seed}");
    }
}

#[test]
fn a_bad_manifest_is_an_error_naming_file_and_key() {
    let _g = shared();
    let text = std::fs::read_to_string(root().join("deploy/sim.toml")).unwrap();
    let cases = [
        ("unknown key", text.replacen("rate_hz = 1000.0", "rate_hz = 1000.0\nrat_hz = 3", 1), "rat_hz"),
        ("no publisher", text.replacen("publishes = [\"sensors/ft\", \"sim/ack\"]", "publishes = [\"sim/ack\"]", 1), "publishes `sensors/ft`"),
        ("wrong size", text.replacen("size_bytes = 88", "size_bytes = 87", 1), "size_bytes"),
        ("wrong type", text.replacen("type = \"SimClock\"", "type = \"SimTruth\"", 1), "type"),
        ("unknown service", text.replacen("name = \"ekf\"", "name = \"ekff\"", 1), "ekff"),
        ("a flag omav service does not take", text.replacen("stall_ms = 50.0", "stall_ms = 50.0\nargs = [\"--bogus\"]", 1), "service[0].args"),
        ("a CPU this machine does not have", text.replacen("stall_ms = 50.0", "stall_ms = 50.0\ncpu = 999", 1), "service[0].cpu"),
        ("an unknown wait", text.replacen("stall_ms = 50.0", "stall_ms = 50.0\nwait = \"poll\"", 1), "service[0].wait"),
        ("a viewer rate out of range", text.replacen("deadline_ms = ", "view_hz = 0.0\ndeadline_ms = ", 1), "topic[0].view_hz"),
    ];
    // In a temp dir (never the source tree), its scenario pointing at the shipped one.
    let tmp = TmpDir::new("manifest");
    let scenario = format!("scenario = {:?}", root().join("deploy/scenarios/hover.toml").to_str().unwrap());
    for (what, t, key) in cases {
        assert_ne!(t, text, "{what}: the edit did not apply");
        let p = tmp.0.join(format!(".test_manifest_{}.toml", std::process::id()));
        std::fs::write(&p, t.replacen("scenario = \"scenarios/hover.toml\"", &scenario, 1)).unwrap();
        let o = omav(&["up", "--lockstep", "--manifest", p.to_str().unwrap(), "--json"]);
        assert_eq!(o.code, 2, "{what}: {}", o.stderr);
        assert!(o.stderr.contains(".test_manifest_") && o.stderr.contains(key), "{what}: {}", o.stderr);
        assert!(!o.stderr.contains("panicked"), "{}", o.stderr);
    }
}

#[test]
fn the_run_directory_is_fresh_and_private_and_nothing_planted_is_trusted() {
    let _g = shared();
    use std::os::unix::fs::PermissionsExt;
    let ns = format!("planted{}", std::process::id());
    let dir = run_dir(&ns);
    let run = || omav(&["up", "--lockstep", "--namespace", &ns, "--duration", "1", "--json"]);
    // A directory planted at the path, with an address file that points elsewhere.
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("natnet.addr"), "127.0.0.1:9").unwrap();
    let o = run();
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(o.stderr.contains("exists") && o.stderr.contains(dir.to_str().unwrap()), "{}", o.stderr);
    std::fs::remove_dir_all(&dir).unwrap();
    // A symlink planted at the path (to a directory the attacker reads).
    let elsewhere = TmpDir::new("planted-target");
    std::os::unix::fs::symlink(&elsewhere.0, &dir).unwrap();
    let o = run();
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(o.stderr.contains("exists"), "{}", o.stderr);
    assert_eq!(std::fs::read_dir(&elsewhere.0).unwrap().count(), 0, "nothing was written through the link");
    std::fs::remove_file(&dir).unwrap();
    // A run creates it 0700; the next run of the namespace moves the ended one aside.
    let v = json(&run());
    assert_eq!(std::fs::metadata(&dir).unwrap().permissions().mode() & 0o777, 0o700);
    assert_eq!(v["mcap_files"].as_array().unwrap().len(), 1, "{v}");
    let v2 = json(&run());
    assert_eq!(v2["end"], "Done");
    let aside: Vec<_> = std::fs::read_dir(dir.parent().unwrap()).unwrap().flatten().filter(|e| e.file_name().to_string_lossy().starts_with(&format!("omav-{ns}.ended-"))).map(|e| e.path()).collect();
    assert_eq!(aside.len(), 1, "the first run's directory, moved aside whole: {aside:?}");
    assert!(aside[0].join("run.mcap").is_file());
    for d in aside.iter().chain([&dir]) {
        std::fs::remove_dir_all(d).ok();
    }
}

/// Payloads per channel, in order.
/// Every channel's payloads, in order. The scene's standard channels (derived from ours as
/// they are logged, omav_log::scene) are kept as their count only: their markers and the arrow
/// take the newest estimate and tool tip, which the recorder's drain order and the in-process
/// log's interleaving give at different moments; their rate limits, by each source's own log
/// time, are the same.
fn payloads(log: &Path) -> std::collections::BTreeMap<String, Vec<Vec<u8>>> {
    let bytes = std::fs::read(log).unwrap();
    let mut out: std::collections::BTreeMap<String, Vec<Vec<u8>>> = Default::default();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let ours = m.channel.schema.as_ref().is_some_and(|s| s.name.starts_with("omav_msgs/"));
        out.entry(m.channel.topic.clone()).or_default().push(if ours { m.data.to_vec() } else { Vec::new() });
    }
    out
}

#[test]
fn the_lockstep_recorder_writes_the_same_payloads_as_the_in_process_log() {
    let _g = shared();
    let tmp = TmpDir::new("lockstep");
    let a_log = tmp.0.join("lockstep_ref.mcap");
    let o = omav(&["experiment", "deploy/scenarios/hover.toml", "--seed", "4", "--log", a_log.to_str().unwrap()]);
    assert_eq!(o.code, 0, "{}", o.stderr);
    let b = json(&omav(&["up", "--lockstep", "--scenario", "deploy/scenarios/hover.toml", "--json", "--seed", "4"]));
    let b_log = PathBuf::from(b["mcap"].as_str().unwrap());
    let (pa, pb) = (payloads(&a_log), payloads(&b_log));
    std::fs::remove_dir_all(b_log.parent().unwrap()).ok();
    assert_eq!(pa.keys().collect::<Vec<_>>(), pb.keys().collect::<Vec<_>>());
    for (topic, a) in &pa {
        let b = &pb[topic];
        assert_eq!(a.len(), b.len(), "{topic}: message count");
        let first_diff = a.iter().zip(b).position(|(x, y)| x != y);
        assert_eq!(first_diff, None, "{topic}: payload {first_diff:?} differs");
    }
}

#[test]
fn real_time_runs_every_service_as_a_process_and_ctrl_c_leaves_nothing_behind() {
    let _g = alone();
    use std::os::unix::process::CommandExt;
    // A real-time run of 30 s, interrupted once it flies (every service up, the recorder's
    // log past 2 s of simulated time) as a terminal's Ctrl-C would: SIGINT to the whole
    // process group.
    let mut child =
        Command::new(env!("CARGO_BIN_EXE_omav")).args(["up", "--duration", "30", "--json"]).current_dir(root()).stdout(Stdio::piped()).stderr(Stdio::piped()).process_group(0).spawn().unwrap();
    let ns = format!("up{}", child.id());
    wait_until("every service running as its own process", Duration::from_secs(60), || set_running(&ns));
    wait_for_log(&ns, "2 s of simulated flight in the log", Duration::from_secs(60), |p| p.sim_time_s >= 2.0);
    assert!(omav_runtime::signal_group(child.id(), omav_runtime::SIGINT), "the process group is gone");
    let start = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(start.elapsed() < Duration::from_secs(60), "omav up did not stop after Ctrl-C");
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut stdout = String::new();
    child.stdout.take().unwrap().read_to_string(&mut stdout).unwrap();
    let mut stderr = String::new();
    child.stderr.take().unwrap().read_to_string(&mut stderr).unwrap();
    assert!(status.success(), "{stderr}");
    eprintln!("stopped {:?} after Ctrl-C", start.elapsed());
    let v: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap_or("{}")).unwrap_or_else(|e| panic!("{e}: {stdout} {stderr}"));
    assert_eq!(v["leftover_services"], serde_json::json!([]));
    // It stopped when interrupted, not at the end of its 30 s.
    assert!(v["duration_s"].as_f64().unwrap() < 15.0, "{v}");
    assert!(v["latency_e2e_us"]["samples"].as_u64().unwrap() > 100, "{v}");
    assert!(service_processes(&ns).is_empty(), "left running: {:?}", service_processes(&ns));
    assert!(omav_runtime::live_services(&ns).unwrap().is_empty());
    let log = PathBuf::from(v["mcap"].as_str().unwrap());
    assert!(check_log(&log) > 1000);
    // The log's own timing (`omav log timing`): every topic's period from its publish times,
    // the 1 kHz clock's 1 ms, the 200 Hz controller's 5 ms.
    let t = json(&omav(&["log", "timing", log.to_str().unwrap(), "--json"]));
    eprintln!("omav log timing: {t}");
    for (topic, period_ms) in [("sim/clock", 1.0), ("control/wrench", 5.0)] {
        let x = &t["topics"][topic];
        assert!(x["samples"].as_u64().unwrap() > 100 && (x["period_ms"].as_f64().unwrap() - period_ms).abs() < 0.1, "{topic}: {x}");
        assert!(x["max_gap_ms"].as_f64().unwrap() >= x["p99_gap_ms"].as_f64().unwrap(), "{topic}: {x}");
    }
    assert_eq!(omav(&["log", "timing", "/nonexistent.mcap"]).code, 2, "a missing file is an error");
    std::fs::remove_dir_all(log.parent().unwrap()).ok();
}

#[test]
fn both_shipped_manifests_validate_and_the_vehicle_one_says_what_is_missing() {
    let o = omav(&["up", "--check", "--manifest", "deploy/sim.toml"]);
    assert_eq!(o.code, 0, "{}", o.stderr);
    assert!(o.stdout.contains("valid"), "{}", o.stdout);
    // The vehicle's devices are checked on the machine: here (no flight controller, no
    // EtherCAT NIC) each missing one is named with its manifest key, and nothing else is wrong.
    if !std::path::Path::new("/dev/ttyACM0").exists() && !std::path::Path::new("/sys/class/net/enp2s0").exists() && !std::path::Path::new("/sys/class/net/enp3s0").exists() {
        let o = omav(&["up", "--check", "--manifest", "deploy/nuc.toml"]);
        assert_eq!(o.code, 2, "{}", o.stdout);
        for (key, what) in [
            ("service[1].args` (ft-driver)", "enp2s0"),
            ("service[2].args` (imu-driver)", "/dev/ttyACM0"),
            ("service[3].args` (mocap-driver)", "enp3s0"),
            ("service[8].args` (actuator-bridge)", "/dev/ttyACM0"),
        ] {
            assert!(o.stderr.lines().any(|l| l.contains("nuc.toml") && l.contains(key) && l.contains(what)), "{key}: {}", o.stderr);
        }
        // The task (hover) carries the stick: the arm driver opens no bus, so its tty is not
        // looked for; with a delta task (l_slide) it is.
        assert_eq!(o.stderr.lines().count(), 4, "only the devices: {}", o.stderr);
        if !std::path::Path::new("/dev/ttyUSB0").exists() {
            let o = omav(&["up", "--check", "--manifest", "deploy/nuc.toml", "--task", "deploy/tasks/l_slide.toml"]);
            assert_eq!(o.code, 2, "{}", o.stdout);
            assert!(o.stderr.lines().any(|l| l.contains("service[4].args` (arm-driver)") && l.contains("/dev/ttyUSB0")), "{}", o.stderr);
            assert_eq!(o.stderr.lines().count(), 5, "the devices and the arm's bus: {}", o.stderr);
        }
    }
    // With devices that are here (a character device, the loopback), the same manifest is
    // valid; and a device string that does not parse, or that its service does not talk to,
    // is refused by name.
    let tmp = TmpDir::new("nuc-devices");
    // The ground link with a dictionary of its own (the vehicle's is made at install).
    let users = tmp.0.join("users");
    assert_eq!(omav(&["link-user", users.to_str().unwrap(), "operator", "--credentials", tmp.0.join("op.cred").to_str().unwrap()]).code, 0);
    let link = tmp.0.join("link.toml");
    std::fs::write(&link, std::fs::read_to_string(root().join("deploy/link/vehicle.toml")).unwrap().replace("users = \"users\"", &format!("users = \"{}\"", users.display()))).unwrap();
    let text = std::fs::read_to_string(root().join("deploy/nuc.toml"))
        .unwrap()
        .replace("link/vehicle.toml", link.to_str().unwrap())
        .replace("tasks/hover.toml", root().join("deploy/tasks/hover.toml").to_str().unwrap())
        .replace("params/sensors_nuc.toml", root().join("deploy/params/sensors_nuc.toml").to_str().unwrap());
    let here = text.replace("/dev/ttyACM0", "/dev/null").replace("rokubi-ethercat:enp2s0", "rokubi-ethercat:lo").replace("interface=enp3s0", "interface=lo");
    let write = |name: &str, t: &str| {
        let p = tmp.0.join(name);
        std::fs::write(&p, t).unwrap();
        p.to_str().unwrap().to_string()
    };
    let m = write("nuc-here.toml", &here);
    let o = omav(&["up", "--check", "--manifest", &m]);
    assert_eq!(o.code, 0, "{}", o.stderr);
    // Its Motive runs at 200 Hz (`run.sensors`); without them the task's sensors.toml says
    // 100 Hz, and the set refuses to start on topics at rates its sensors do not sample at.
    let m100 = write("nuc-100.toml", &here.lines().filter(|l| !l.starts_with("sensors = ")).collect::<Vec<_>>().join("\n"));
    let o100 = omav(&["up", "--check", "--manifest", &m100]);
    assert!(o100.code == 2 && o100.stderr.contains("nuc-100.toml") && o100.stderr.contains("topic hw/mocap at 200 Hz") && o100.stderr.contains("100 Hz"), "{}", o100.stderr);
    // It flies a task alone (its world is the real one); a manifest naming a scenario and a
    // task is refused.
    assert!(o.stdout.contains("task") && o.stdout.contains("tasks/hover.toml"), "{}", o.stdout);
    let both = here.replacen("\ntask = ", "\nscenario = \"x.toml\"\ntask = ", 1);
    assert_ne!(both, here);
    let o = omav(&["up", "--check", "--manifest", &write("nuc-both.toml", &both)]);
    assert_eq!(o.code, 2, "{}", o.stdout);
    assert!(o.stderr.contains("nuc-both.toml") && o.stderr.contains("one of `scenario`"), "{}", o.stderr);
    // The vehicle's set keeps its time with the clock service: a plant in it, or the clock
    // in a simulation's set, is refused naming `run.source`.
    let clock = "[[service]]\n# the set's time without the plant: sim/clock on CLOCK_MONOTONIC from the set's epoch\nname = \"clock\"";
    assert!(here.contains(clock), "the clock's entry as written in deploy/nuc.toml");
    for (bad, what) in
        [(here.replace(clock, "[[service]]\nname = \"plant\""), "no plant runs in it"), (here.replace("source = \"hardware\"", "source = \"sim-wire\""), "the plant keeps the set's time")]
    {
        let o = omav(&["up", "--check", "--manifest", &write("nuc-clock.toml", &bad)]);
        assert_eq!(o.code, 2, "{}", o.stdout);
        assert!(o.stderr.contains("nuc-clock.toml") && o.stderr.contains(what), "{what}: {}", o.stderr);
    }
    for (bad, what) in [
        (here.replace("mavlink:serial:/dev/null:921600", "mavlink:serial:/dev/null:fast"), "is not a number"),
        (here.replace("rokubi-ethercat:lo", "mavlink:udp:127.0.0.1:14540"), "ft-driver talks to no such device"),
    ] {
        let o = omav(&["up", "--check", "--manifest", &write("nuc-bad.toml", &bad)]);
        assert_eq!(o.code, 2);
        assert!(o.stderr.contains("nuc-bad.toml") && o.stderr.contains("service[") && o.stderr.contains(what), "{what}: {}", o.stderr);
    }
}

/// `omav preflight` on a set in hover: every check passes (the wire links do not apply on the
/// hw/* topics); with the mocap driver stopped, the mocap rate and the services checks fail by
/// name and the exit code says not ready; continued, ready again.
#[test]
fn omav_preflight_passes_a_healthy_set_and_names_what_fails() {
    let _g = alone();
    let up = Command::new(env!("CARGO_BIN_EXE_omav")).args(["up", "--duration", "14", "--json"]).current_dir(root()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let ns = format!("up{}", up.id());
    wait_until("the set's nine processes", Duration::from_secs(60), || set_running(&ns));
    wait_for_log(&ns, "1 s of simulated flight in the log", Duration::from_secs(60), |p| p.sim_time_s >= 1.0);
    let pf = || omav(&["preflight", "--namespace", &ns, "--duration", "1", "--json"]);
    let verdicts =
        |v: &serde_json::Value| -> Vec<(String, serde_json::Value)> { v["checks"].as_array().unwrap().iter().map(|c| (c["check"].as_str().unwrap().to_string(), c["pass"].clone())).collect() };
    let mut ok = None;
    wait_until("a preflight that passes", Duration::from_secs(30), || {
        let o = pf();
        let pass = o.code == 0;
        ok = Some(o);
        pass
    });
    let v = json(&ok.unwrap());
    assert_eq!(v["ready"], true, "{v}");
    for (c, pass) in verdicts(&v) {
        let expect = if c.starts_with("link ") || c == "task feasible" || c == "workpieces located" { serde_json::Value::Null } else { serde_json::Value::Bool(true) };
        assert_eq!(pass, expect, "{c}: {v}");
    }
    assert_eq!(omav(&["fault", "stop", "mocap-driver", "--namespace", &ns]).code, 0);
    let o = pf();
    assert_eq!(o.code, 1, "not ready: {}", o.stdout);
    let v: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    let failed: Vec<String> = verdicts(&v).into_iter().filter(|(_, p)| *p == serde_json::Value::Bool(false)).map(|(c, _)| c).collect();
    assert!(failed.contains(&"rate sensors/mocap".to_string()) && failed.contains(&"services".to_string()), "{v}");
    assert!(v["checks"].as_array().unwrap().iter().any(|c| c["value"].as_str().unwrap().contains("mocap-driver stalled")), "{v}");
    assert_eq!(omav(&["fault", "cont", "mocap-driver", "--namespace", &ns]).code, 0);
    wait_until("a preflight that passes again", Duration::from_secs(30), || pf().code == 0);
    let o = up.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(omav(&["preflight", "--namespace", &ns]).stderr.contains("no service of set"), "a set that is gone is an error");
}

/// `omav up --operator` on `scenario` for `duration_s` (with `more` arguments), its
/// namespace, once its supervisor answers `omav ctl`.
fn operated_set(scenario: &str, duration_s: &str, more: &[&str]) -> (std::process::Child, String) {
    let up = Command::new(env!("CARGO_BIN_EXE_omav"))
        .args(["up", "--scenario", scenario, "--operator", "--duration", duration_s, "--json"])
        .args(more)
        .current_dir(root())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let ns = format!("up{}", up.id());
    wait_until("the set's nine processes", Duration::from_secs(60), || set_running(&ns));
    wait_until("the supervisor answering", Duration::from_secs(30), || omav(&["ctl", "status", "--namespace", &ns]).code == 0);
    (up, ns)
}

/// `omav ctl COMMAND --json` to set `ns`: its exit code and answer. The answer is waited for
/// up to 10 s, not the operator's 2 s: on a starved machine (CI saw a hypervisor take 40 % of
/// the time) the ctl process's own start can take that long, and these tests are about what
/// the answer says, not how soon it comes.
fn ctl_json(ns: &str, c: &str) -> (i32, serde_json::Value) {
    let o = omav(&["ctl", c, "--namespace", ns, "--timeout", "10", "--json"]);
    let v: serde_json::Value = serde_json::from_str(&o.stdout).unwrap_or_else(|e| panic!("ctl {c}: {e}: {} {}", o.stdout, o.stderr));
    (o.code, v)
}

/// The operator's command path on the ground (`omav up --operator`, `omav ctl`): commands
/// out of order are refused and say why; `arm` is refused, naming the failing check, while
/// the mocap driver is stopped, and accepted once the checks pass again; `abort` on the
/// ground disarms; each phase change is in the run's JSON. (A whole operated flight is the
/// next test.)
#[test]
fn omav_ctl_gates_arming_on_the_preflight_checks_and_refuses_commands_out_of_order() {
    let _g = alone();
    let (up, ns) = operated_set("deploy/scenarios/hover.toml", "14", &[]);
    let ctl = |c: &str| ctl_json(&ns, c);
    let (code, v) = ctl("status");
    assert_eq!((code, v["phase"].as_str()), (0, Some("DISARMED")), "an operated set waits on the ground: {v}");
    for (c, why) in [("takeoff", "arm first"), ("start", "take off first"), ("resume", "nothing to resume")] {
        let (code, v) = ctl(c);
        assert_eq!(code, 1, "{c}: {v}");
        assert!(v["text"].as_str().unwrap().contains(why) && v["phase"] == "DISARMED", "{c}: {v}");
    }
    assert_eq!(omav(&["fault", "stop", "mocap-driver", "--namespace", &ns]).code, 0);
    // The gate's window is a second: the one after the stop has no mocap frame in it.
    let mut refused = None;
    wait_until("arm refused for the stopped mocap driver", Duration::from_secs(10), || {
        let (code, v) = ctl("arm");
        let t = v["text"].as_str().unwrap_or("").to_string();
        assert_eq!(v["phase"], "DISARMED", "never armed while a check fails: {v}");
        let hit = code == 1 && t.contains("sensors/mocap");
        if hit {
            refused = Some(t);
        }
        hit
    });
    assert!(refused.unwrap().contains("mocap-driver stalled"), "every failing check is named");
    assert_eq!(omav(&["fault", "cont", "mocap-driver", "--namespace", &ns]).code, 0);
    wait_until("arm accepted once the checks pass", Duration::from_secs(30), || ctl("arm").0 == 0);
    // The vehicle stands on the task's start: the task is feasible from where it is.
    let o = omav(&["preflight", "--namespace", &ns, "--duration", "1", "--json"]);
    let v: serde_json::Value = serde_json::from_str(&o.stdout).unwrap_or_else(|e| panic!("{e}: {}", o.stderr));
    let feasible = v["checks"].as_array().unwrap().iter().find(|c| c["check"] == "task feasible").cloned().unwrap();
    assert_eq!(feasible["pass"], true, "{feasible}");
    assert_eq!(ctl("status").1["phase"], "ARMED");
    let (code, v) = ctl("abort");
    assert_eq!((code, v["phase"].as_str()), (0, Some("DISARMED")), "abort on the ground disarms: {v}");
    let o = omav(&["ctl", "bogus", "--namespace", &ns]);
    assert!(o.code != 0 && o.stderr.contains("unknown command"), "{}", o.stderr);
    // The bridge killed on the ground, disarmed: its successor sends nothing until the next
    // system/mode says DISARMED, then keeps the rotors stopped.
    let killed_ns = omav_runtime::monotonic_ns();
    assert_eq!(omav(&["fault", "kill", "actuator-bridge", "--namespace", &ns]).code, 0);
    let o = up.wait_with_output().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&o.stderr)));
    let failed: Vec<&str> = v["failures"].as_array().unwrap().iter().map(|f| f["service"].as_str().unwrap()).collect();
    assert_eq!((o.status.success(), failed), (false, vec!["actuator-bridge"]), "the kill is the run's one failure: {}", String::from_utf8_lossy(&o.stderr));
    let restarts: u64 = v["health"].as_array().unwrap().iter().filter(|h| h["service"] == "actuator-bridge").map(|h| h["restarts"].as_u64().unwrap()).sum();
    assert_eq!(restarts, 1, "{v}");
    let phases: Vec<(String, String)> = v["operator"]["phases"].as_array().unwrap().iter().map(|p| (p["from"].as_str().unwrap().into(), p["to"].as_str().unwrap().into())).collect();
    assert_eq!(phases, [("DISARMED".to_string(), "ARMED".to_string()), ("ARMED".into(), "DISARMED".into())], "{v}");
    assert_eq!(v["collisions"], 0, "{v}");
    use omav_messages::RosType;
    let bytes = std::fs::read(v["mcap"].as_str().unwrap()).unwrap();
    let (mut after, mut armed) = (0, 0);
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let Ok(m) = m else { break };
        if m.channel.topic.trim_start_matches('/') == omav_messages::topics::HW_ACTUATORS.name {
            let a = omav_messages::HwActuators::decode_cdr(&m.data).unwrap();
            if a.header.publish_ns > killed_ns {
                after += 1;
                armed += (a.armed != 0 || a.rotor_speed_radps.iter().any(|w| *w > 0.0)) as u32;
            }
        }
    }
    assert!(after > 100, "the successor sends again: {after} frames");
    assert_eq!(armed, 0, "no frame after the kill arms or spins a rotor");
}

/// An operated flight of l_slide's task (`omav up --operator`, `omav ctl`): armed once the
/// checks pass, the takeoff held at its end until `start`, a `pause` that stops the task's
/// clock, a fault (the mocap driver stopped) that holds the task until the operator resumes
/// it on a NOMINAL set, the trajectory killed mid-slide (held; its successor takes up the
/// task where it stood), then `abort` (held backed off) and `land`: the landing route back to
/// the start, around the table, and disarmed once down. No collision.
#[test]
fn an_operated_flight_takes_off_pauses_is_held_by_a_fault_resumes_aborts_and_lands() {
    let _g = alone();
    let (up, ns) = operated_set("deploy/scenarios/l_slide.toml", "70", &[]);
    let ctl = |c: &str| {
        let (code, v) = ctl_json(&ns, c);
        (code == 0, v)
    };
    let task = |v: &serde_json::Value| v["task_s"].as_f64().unwrap();
    // Runs the task to `t` s. A stall of this shared machine (a deadline missed: the
    // controller holds on a stale estimate) holds the task too, by the rule under test; the
    // operator here resumes it, as one would, and the count is kept.
    let stalls = std::cell::Cell::new(0u32);
    let run_to = |t: f64| {
        wait_until(&format!("the task at {t} s"), Duration::from_secs(40), || {
            let (_, v) = ctl("status");
            if v["phase"] == "HELD" && ctl("resume").0 {
                stalls.set(stalls.get() + 1);
            }
            task(&v) >= t
        })
    };
    wait_until("arm accepted", Duration::from_secs(30), || ctl("arm").0);
    assert!(ctl("takeoff").0);
    // l_slide's takeoff: its first segment, to 4.0 s of the task.
    wait_until("the takeoff's end", Duration::from_secs(20), || task(&ctl("status").1) >= 4.0);
    std::thread::sleep(Duration::from_millis(300));
    let (_, v) = ctl("status");
    assert_eq!((v["phase"].as_str(), task(&v)), (Some("TAKEOFF"), 4.0), "held at the takeoff's end: {v}");
    wait_until("start accepted (refused only while a stall holds)", Duration::from_secs(10), || ctl("start").0);
    run_to(9.0);
    wait_until("pause accepted", Duration::from_secs(10), || {
        if ctl("status").1["phase"] == "HELD" && ctl("resume").0 {
            stalls.set(stalls.get() + 1);
        }
        ctl("pause").0
    });
    let t0 = task(&ctl("status").1);
    std::thread::sleep(Duration::from_millis(500));
    let (_, v) = ctl("status");
    assert_eq!((v["phase"].as_str(), task(&v)), (Some("PAUSED"), t0), "paused: the task's clock stands: {v}");
    wait_until("resume accepted", Duration::from_secs(10), || ctl("resume").0);
    run_to(15.0);
    assert_eq!(omav(&["fault", "stop", "mocap-driver", "--namespace", &ns]).code, 0);
    wait_until("the task held by the fault", Duration::from_secs(5), || ctl("status").1["phase"] == "HELD");
    let (ok, v) = ctl("resume");
    assert!(!ok && v["text"].as_str().unwrap().contains("not resuming"), "not while the set is not NOMINAL: {v}");
    assert_eq!(omav(&["fault", "cont", "mocap-driver", "--namespace", &ns]).code, 0);
    wait_until("the set NOMINAL again", Duration::from_secs(10), || ctl("status").1["mode"] == "NOMINAL");
    let (_, v) = ctl("status");
    assert_eq!(v["phase"], "HELD", "the set's recovery alone does not resume the task: {v}");
    wait_until("resume accepted", Duration::from_secs(10), || ctl("resume").0);
    // The trajectory killed mid-slide: the task held; its successor takes up the task's
    // clock where it stood (from system/mode), and the slide goes on from there on resume.
    run_to(17.0);
    assert_eq!(omav(&["fault", "kill", "trajectory", "--namespace", &ns]).code, 0);
    wait_until("the task held by the trajectory's death", Duration::from_secs(5), || ctl("status").1["phase"] == "HELD");
    let held_at = task(&ctl("status").1);
    wait_until("the trajectory back, the set NOMINAL", Duration::from_secs(20), || ctl("status").1["mode"] == "NOMINAL");
    assert_eq!(task(&ctl("status").1), held_at, "the task's clock stood while the trajectory was gone");
    wait_until("resume accepted", Duration::from_secs(10), || ctl("resume").0);
    run_to(20.0);
    let (ok, v) = ctl("abort");
    assert!(ok && v["phase"] == "ABORTED", "{v}");
    std::thread::sleep(Duration::from_secs(1));
    let (ok, v) = ctl("land");
    assert!(ok && v["phase"] == "LANDING", "{v}");
    wait_until("down and disarmed", Duration::from_secs(30), || ctl("status").1["phase"] == "DISARMED");
    // The flight is over: the set stopped as the operator's Ctrl-C stops it (its 70 s bound
    // a run that goes wrong).
    assert!(omav_runtime::signal(up.id(), omav_runtime::SIGINT), "the set is gone");
    let o = up.wait_with_output().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&o.stderr)));
    // The trajectory's death (from outside the supervisor's script) is the run's one failure.
    let failed: Vec<&str> = v["failures"].as_array().unwrap().iter().map(|f| f["service"].as_str().unwrap()).collect();
    assert_eq!((o.status.success(), failed), (false, vec!["trajectory"]), "{}", String::from_utf8_lossy(&o.stderr));
    eprintln!("operated: collisions {} attitude max {} min altitude {} operator {}", v["collisions"], v["attitude_error_max_deg"], v["min_altitude_m"], v["operator"]);
    assert_eq!(v["collisions"], 0, "{v}");
    let to: Vec<&str> = v["operator"]["phases"].as_array().unwrap().iter().map(|p| p["to"].as_str().unwrap()).collect();
    // Each hold (the two faults', and any stall's the operator resumed) and its resume.
    let holds = to.iter().filter(|p| **p == "HELD").count();
    assert_eq!(holds as u32, 2 + stalls.get(), "{to:?}");
    let mut flown: Vec<&str> = Vec::new();
    for p in &to {
        match (*p, flown.last()) {
            ("HELD", _) => flown.push("HELD"),
            ("RUNNING", Some(&"HELD")) => {
                flown.pop();
            }
            (p, _) => flown.push(p),
        }
    }
    assert_eq!(flown, ["ARMED", "TAKEOFF", "RUNNING", "PAUSED", "RUNNING", "ABORTED", "LANDING", "DISARMED"], "{to:?}");
    eprintln!("operated flight: {} stall holds resumed", stalls.get());
    let restarts: u64 = v["health"].as_array().unwrap().iter().filter(|h| h["service"] == "trajectory").map(|h| h["restarts"].as_u64().unwrap()).sum();
    assert_eq!(restarts, 1, "{v}");
}

/// A lost operator (`--operator-lost-ms 1000`): armed and taking off, then no command: the
/// flight is aborted (held backed off) a second after the last, by the supervisor alone.
#[test]
fn a_lost_operator_aborts_the_flight() {
    let _g = alone();
    let (up, ns) = operated_set("deploy/scenarios/hover.toml", "14", &["--operator-lost-ms", "1000"]);
    wait_until("arm accepted", Duration::from_secs(30), || ctl_json(&ns, "arm").0 == 0);
    assert_eq!(ctl_json(&ns, "takeoff").0, 0);
    let o = up.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let phases = v["operator"]["phases"].as_array().unwrap();
    let at = |to: &str| phases.iter().find(|p| p["to"] == to).and_then(|p| p["at_s"].as_f64()).unwrap_or_else(|| panic!("no {to}: {v}"));
    let last = phases.last().unwrap();
    assert_eq!((last["to"].as_str(), last["command"].as_str()), (Some("ABORTED"), None), "aborted by no command: {v}");
    let silent = at("ABORTED") - at("TAKEOFF");
    assert!(silent >= 1.0, "not before a second without a command (since the takeoff): {silent} s");
    assert_eq!(v["collisions"], 0, "{v}");
}

#[test]
fn omav_latency_attaches_to_a_running_set_and_reports_what_it_measures() {
    let _g = alone();
    let up = Command::new(env!("CARGO_BIN_EXE_omav")).args(["up", "--duration", "12", "--json"]).current_dir(root()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let ns = format!("up{}", up.id());
    // Attach once the set is up and flying (its recorder has logged a second of it).
    wait_until("the set's nine processes", Duration::from_secs(60), || set_running(&ns));
    wait_for_log(&ns, "1 s of simulated flight in the log", Duration::from_secs(60), |p| p.sim_time_s >= 1.0);
    let tmp = TmpDir::new("latency");
    let out = tmp.0.join("latency");
    let l = json(&omav(&["latency", "--namespace", &ns, "--duration", "6", "--json", "--out", out.to_str().unwrap()]));
    let o = up.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let u: serde_json::Value = serde_json::from_str(String::from_utf8_lossy(&o.stdout).lines().last().unwrap()).unwrap();
    for k in ["p50", "p90", "p99", "p999", "max"] {
        assert!(l["latency_e2e_us"][k].as_u64().is_some(), "{k}: {l}");
    }
    // 6 s of a 200 Hz loop: every hop's message is matched by stamp. An actuator frame is
    // timed end to end only when a new sensor sample is behind it (as the plant counts), which
    // a starved machine thins: CI's 2-core VM once timed 449 of the 1200 (the EKF's hop at
    // 5 ms p50 that run), so a quarter is what the tool must see, not a rate to meet.
    assert!(l["latency_e2e_us"]["samples"].as_u64().unwrap() >= 300, "{l}");
    for h in ["ekf", "controller", "actuator-bridge"] {
        assert!(l["latency_hops_us"][h]["samples"].as_u64().unwrap() > 600, "{h}: {l}");
    }
    // Whose each miss is, as the set says it: the tick source as the witness, the machine's
    // misses a part of all.
    assert_eq!(l["machine_stalls"]["witness"], "sim/clock", "{l}");
    assert!(l["deadline_misses_machine"].as_u64().unwrap() <= l["deadline_misses"].as_u64().unwrap(), "{l}");
    // The same quantity as the set's own: same order of magnitude (the figures themselves are
    // reported by the tools, not asserted by a timed test).
    let (a, b) = (l["latency_e2e_us"]["p50"].as_f64().unwrap(), u["latency_e2e_us"]["p50"].as_f64().unwrap());
    assert!(a > 0.3 * b && a < 3.0 * b, "omav latency p50 {a} us against omav up's {b} us");
    let svg = std::fs::read_to_string(out.join("latency.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("<polyline"));
    assert!(out.join("latency.json").exists());
    std::fs::remove_dir_all(&out).ok();
    assert!(omav_runtime::live_services(&ns).unwrap().is_empty());
}

#[test]
fn bad_faults_and_a_missing_set_are_clear_errors() {
    // Refused before anything starts. (The faults themselves: tests/faults.rs.)
    let o = omav(&["up", "--fault", "kill:ekff@3s"]);
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("ekff"), "{}", o.stderr);
    let o = omav(&["up", "--fault", "explode:ekf@3s"]);
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("unknown action"), "{}", o.stderr);
    let o = omav(&["up", "--lockstep", "--fault", "kill:ekf@3s"]);
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("real time only"), "{}", o.stderr);
    // A device the rig unplugs: only on the wire protocols, only a device it has.
    let o = omav(&["up", "--fault", "unplug:fc@3s+200ms"]);
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("need the wire protocols"), "{}", o.stderr);
    let o = omav(&["up", "--manifest", "deploy/sim-wire-vehicle.toml", "--fault", "unplug:gps@3s+200ms"]);
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("DEVICE: fc, mocap, ft"), "{}", o.stderr);
    let o = omav(&["fault", "kill", "ekf", "--namespace", "no-such-set"]);
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("no running `ekf`"), "{}", o.stderr);
    let o = omav(&["up", "--adopt", "no-such-set"]);
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("no service of that set is running"), "{}", o.stderr);
}

/// `omav bench chain` runs a bare chain and the set in one invocation and reports both
/// distributions and their ratio (the figures themselves are the benchmark's, not asserted).
#[test]
fn bench_chain_reports_the_bare_chain_the_set_and_their_ratio() {
    let _g = alone();
    let v = json(&omav(&["bench", "chain", "--hops", "3", "--duration", "2", "--json"]));
    for side in ["bare", "set"] {
        for k in ["p50", "p90", "p99", "p999", "max"] {
            assert!(v[side][k].as_u64().is_some_and(|x| x > 0), "{side}.{k}: {v}");
        }
        assert!(v[side]["p50"].as_u64() <= v[side]["p99"].as_u64() && v[side]["p99"].as_u64() <= v[side]["max"].as_u64(), "{v}");
    }
    for k in ["p50", "p90", "p99", "p999", "max"] {
        assert!(v["ratio"][k].as_f64().is_some_and(|r| r.is_finite() && r > 0.0), "ratio.{k}: {v}");
    }
    // Two seconds at 1 kHz after the warm-up, and the end frame went round after the last:
    // every frame sent came back.
    assert!(v["bare"]["samples"].as_u64().unwrap() > 1000, "{v}");
    assert_eq!(v["bare"]["lost"], 0, "{v}");
    assert!(v["set"]["samples"].as_u64().unwrap() > 100, "{v}");
    assert_eq!(v["set"]["leftover_services"], serde_json::json!([]), "{v}");
    assert_nothing_left(v["bare"]["namespace"].as_str().unwrap());
    // A chain of one process is refused before anything starts.
    let o = omav(&["bench", "chain", "--hops", "1"]);
    assert_ne!(o.code, 0);
    assert!(o.stderr.contains("--hops 1"), "{}", o.stderr);
    // The spinning chain, one process per CPU: every frame comes back, nothing is left.
    let v = json(&omav(&["bench", "chain", "--hops", "2", "--duration", "1", "--wait", "spin", "--pin", "0,1", "--json"]));
    assert_eq!((v["bare_wait"].as_str(), v["bare_pin"].clone()), (Some("spin"), serde_json::json!([0, 1])), "{v}");
    assert!(v["bare"]["samples"].as_u64().unwrap() > 500, "{v}");
    assert_eq!(v["bare"]["lost"], 0, "{v}");
    assert_nothing_left(v["bare"]["namespace"].as_str().unwrap());
    let o = omav(&["bench", "chain", "--wait", "spin-then-event:0"]);
    assert_ne!(o.code, 0);
    assert!(o.stderr.contains("spin time"), "{}", o.stderr);
}

/// Issue 17 §2: `omav view` attached to a running set serves it to a plain WebSocket client
/// (tests/view_check.py: Python `websockets`, the Foxglove protocol's `foxglove.sdk.v1`, every
/// payload decoded by `rosbags`). The client connects after the set flies and still gets the
/// static transforms and markers; TF, the estimate's pose, the interaction wrench and our
/// own estimate channel arrive, decode, agree with each other, and come decimated (the
/// estimate is published at 1 kHz, the viewer's default is 50 Hz). Skips where rosbags or
/// websockets is not installed, unless `OMAV_REQUIRE_ROSBAGS` is set (CI sets it).
#[test]
fn a_viewer_attached_to_a_running_set_serves_its_scene_to_a_plain_websocket_client() {
    let has = Command::new("python3").args(["-c", "import rosbags, websockets.sync.client"]).status().map(|s| s.success()).unwrap_or(false);
    if !has {
        assert!(std::env::var_os("OMAV_REQUIRE_ROSBAGS").is_none(), "OMAV_REQUIRE_ROSBAGS is set but python3 cannot import rosbags and websockets");
        eprintln!("python rosbags or websockets not installed: the view check skipped");
        return;
    }
    let _g = alone();
    use std::io::BufRead;
    use std::os::unix::process::CommandExt;
    let mut set = Command::new(env!("CARGO_BIN_EXE_omav")).args(["up", "--duration", "40"]).current_dir(root()).stdout(Stdio::null()).stderr(Stdio::piped()).process_group(0).spawn().unwrap();
    let ns = format!("up{}", set.id());
    let stop_set = |set: &mut std::process::Child| {
        omav_runtime::signal_group(set.id(), omav_runtime::SIGINT);
        let start = Instant::now();
        while set.try_wait().unwrap().is_none() {
            assert!(start.elapsed() < Duration::from_secs(60), "omav up did not stop after Ctrl-C");
            std::thread::sleep(Duration::from_millis(50));
        }
    };
    wait_until("every service running as its own process", Duration::from_secs(60), || set_running(&ns));
    wait_for_log(&ns, "2 s of simulated flight in the log", Duration::from_secs(60), |p| p.sim_time_s >= 2.0);
    let mut view = Command::new(env!("CARGO_BIN_EXE_omav"))
        .args(["view", "--namespace", &ns, "--port", "0", "--duration", "30"])
        .current_dir(root())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Its first line says where it serves (or it ended: an empty read).
    let mut line = String::new();
    let mut view_out = std::io::BufReader::new(view.stdout.take().unwrap());
    view_out.read_line(&mut line).unwrap();
    let port = line.split("ws://127.0.0.1:").nth(1).and_then(|r| r.split_whitespace().next()).and_then(|p| p.parse::<u16>().ok());
    let Some(port) = port else {
        let _ = view.kill();
        stop_set(&mut set);
        panic!("omav view did not say where it serves: {line:?}");
    };
    let topics = ["/tf", "/tf_static", "/scene/estimate/pose", "/scene/estimate/interaction_wrench", "/scene/markers", "/estimate/state"];
    let o = Command::new("timeout").args(["40", "python3"]).arg(root().join("tools/omav/tests/view_check.py")).arg(port.to_string()).arg("6").args(topics).output().unwrap();
    omav_runtime::signal(view.id(), omav_runtime::SIGINT);
    let mut rest = String::new();
    view_out.read_to_string(&mut rest).unwrap();
    let view_status = view.wait().unwrap();
    let mut view_err = String::new();
    view.stderr.take().unwrap().read_to_string(&mut view_err).unwrap();
    stop_set(&mut set);
    assert!(o.status.success(), "view_check.py: {}", String::from_utf8_lossy(&o.stderr));
    assert!(view_status.success() && rest.contains("stopped"), "omav view ended with {view_status:?}: {rest} {view_err}");
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    eprintln!("{v}");
    assert_eq!(v["subprotocol"], "foxglove.sdk.v1");
    let ch = &v["channels"];
    for t in topics {
        assert_eq!(ch[t]["errors"], 0, "{t}: messages rosbags could not decode");
        assert!(ch[t]["messages"].as_u64().unwrap_or(0) >= 1, "{t}: nothing arrived in 6 s: {}", ch[t]);
    }
    for t in ["/tf", "/scene/estimate/pose", "/scene/estimate/interaction_wrench", "/estimate/state"] {
        let n = ch[t]["messages"].as_u64().unwrap();
        assert!(n >= 30, "{t}: {n} messages in 6 s: not a live stream");
    }
    // Decimated: our 1 kHz estimate at the viewer's 50 Hz at most (with a margin for the
    // window's ends), the scene's pose likewise.
    for t in ["/estimate/state", "/scene/estimate/pose"] {
        let c = &ch[t];
        let span_s = (c["last_ns"].as_u64().unwrap() - c["first_ns"].as_u64().unwrap()) as f64 * 1e-9;
        let n = c["messages"].as_u64().unwrap() as f64;
        assert!(n <= 50.0 * span_s + 5.0, "{t}: {n} messages in {span_s:.2} s, more than 50 Hz");
    }
    let tf: Vec<&str> = ch["/tf"]["sample"].as_array().unwrap().iter().map(|s| s.as_str().unwrap()).collect();
    for edge in ["world>base_link", "world>truth/base_link", "base_link>tool_tip", "base_link>arm_0"] {
        assert!(tf.contains(&edge), "no {edge} in {tf:?}");
    }
    // The statics reach a client that came late: the FT sensor's mount, the airframe.
    let st: Vec<&str> = ch["/tf_static"]["sample"].as_array().unwrap().iter().map(|s| s.as_str().unwrap()).collect();
    assert!(st.contains(&"base_link>ft_sensor"), "{st:?}");
    let markers: Vec<&str> = ch["/scene/markers"]["sample"].as_array().unwrap().iter().map(|s| s.as_str().unwrap()).collect();
    for ns in ["vehicle", "rotors", "safety_region"] {
        assert!(markers.contains(&ns), "no {ns} markers in {markers:?}");
    }
    // Hovering, the scene's pose and our estimate agree (a few cm, sampled apart).
    let pose: Vec<f64> = ch["/scene/estimate/pose"]["sample"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    let est: Vec<f64> = ch["/estimate/state"]["sample"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    assert!(pose.iter().zip(&est).all(|(a, b)| (a - b).abs() < 0.05), "pose {pose:?} vs estimate {est:?}");
    assert_nothing_left(&ns);
}
