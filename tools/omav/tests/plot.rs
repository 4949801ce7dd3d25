//! End-to-end tests of `omav plot`: log a real static-push run with the built binary, plot it,
//! and check that every figure is a complete SVG with real lines, and that the force figure's
//! reference line, read back through its own axis labels, reaches the scenario's 5 N push.
//! Also: a missing log is a clean error (exit code 2) naming the file.

mod common;
use common::*;

/// The value of attribute `name` in the tag text `tag`.
fn attr<'a>(tag: &'a str, name: &str) -> Option<&'a str> {
    let key = format!(" {name}=\"");
    let i = tag.find(&key)? + key.len();
    Some(&tag[i..i + tag[i..].find('"')?])
}

/// Every polyline of an SVG fragment: (data-label, [(x, y) pixels]).
fn polylines(svg: &str) -> Vec<(String, Vec<(f64, f64)>)> {
    svg.split("<polyline")
        .skip(1)
        .map(|rest| {
            let tag = &rest[..rest.find('>').unwrap()];
            let label = attr(tag, "data-label").unwrap_or("").to_string();
            let pts = attr(tag, "points")
                .unwrap()
                .split_whitespace()
                .map(|p| {
                    let (x, y) = p.split_once(',').unwrap();
                    (x.parse().unwrap(), y.parse().unwrap())
                })
                .collect();
            (label, pts)
        })
        .collect()
}

/// The y axis of an SVG fragment as (pixel y, value) pairs, from its tick labels.
fn y_ticks(svg: &str) -> Vec<(f64, f64)> {
    svg.split("<text class=\"ytick\"")
        .skip(1)
        .map(|rest| {
            let tag = &rest[..rest.find('>').unwrap()];
            let y: f64 = attr(tag, "y").unwrap().parse().unwrap();
            let text = &rest[rest.find('>').unwrap() + 1..rest.find("</text>").unwrap()];
            (y, text.parse().unwrap())
        })
        .collect()
}

#[test]
fn a_static_push_log_plots_into_four_figures_and_the_reference_reaches_5_n() {
    let tmp = TmpDir::new("push");
    let log = tmp.0.join("run.mcap");
    let plots = tmp.0.join("plots");
    let o = omav(&["experiment", "deploy/scenarios/static_push.toml", "--log", log.to_str().unwrap()]);
    assert_eq!(o.code, 0, "experiment: {}", o.stderr);

    let o = omav(&["plot", log.to_str().unwrap(), "--out", plots.to_str().unwrap()]);
    assert_eq!(o.code, 0, "plot: {}", o.stderr);
    let figures = ["force_tracking.svg", "disturbance.svg", "pose.svg", "observers.svg"];
    for f in figures.iter().copied().chain(["index.html"]) {
        assert!(o.stdout.contains(plots.join(f).to_str().unwrap()), "{f} not reported written: {}", o.stdout);
    }
    for f in figures {
        let svg = std::fs::read_to_string(plots.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"), "{f} is not a complete SVG");
        assert!(!svg.contains("no data"), "{f} says no data although every topic was logged");
        let lines = polylines(&svg);
        assert!(lines.iter().any(|l| l.1.len() > 1000), "{f}: no line with many points");
        // Decimation bounds every line.
        assert!(lines.iter().all(|l| l.1.len() <= 4000), "{f}: a line has more than 4000 points");
    }
    let index = std::fs::read_to_string(plots.join("index.html")).unwrap();
    for f in figures {
        assert!(index.contains(&format!("<img src=\"{f}\"")), "index.html does not embed {f}");
    }

    // The force panel: map the reference line's pixels back to newtons through the y tick
    // labels (a straight line through the first and last tick), and check the push level.
    let svg = std::fs::read_to_string(plots.join("force_tracking.svg")).unwrap();
    let ticks = y_ticks(&svg);
    assert!(ticks.len() >= 3, "too few y ticks: {ticks:?}");
    let ((ya, va), (yb, vb)) = (ticks[0], ticks[ticks.len() - 1]);
    let value = |y: f64| va + (y - ya) * (vb - va) / (yb - ya);
    let lines = polylines(&svg);
    let reference = &lines.iter().find(|l| l.0.starts_with("push reference")).expect("a reference line").1;
    let (xmin, xmax) = (reference.first().unwrap().0, reference.last().unwrap().0);
    let peak = reference.iter().map(|p| value(p.1)).fold(f64::NEG_INFINITY, f64::max);
    assert!((peak - 5.0).abs() < 0.1, "the reference peaks at {peak} N, not 5 N");
    // It starts at zero (free flight) and holds 5 N over the last half of the run.
    assert!(value(reference[0].1).abs() < 0.1, "reference starts at {} N", value(reference[0].1));
    let late: Vec<f64> = reference.iter().filter(|p| p.0 > xmin + 0.6 * (xmax - xmin)).map(|p| value(p.1)).collect();
    assert!(!late.is_empty() && late.iter().all(|v| (v - 5.0).abs() < 0.1), "reference not held at 5 N late in the run");
    // The measured contact force pushes back with about the same force on average.
    let truth = &lines.iter().find(|l| l.0.starts_with("true |f_i|")).expect("a contact line").1;
    let late_truth: Vec<f64> = truth.iter().filter(|p| p.0 > xmin + 0.6 * (xmax - xmin)).map(|p| value(p.1)).collect();
    let mean = late_truth.iter().sum::<f64>() / late_truth.len() as f64;
    assert!((2.5..7.5).contains(&mean), "late mean contact force {mean} N");
}

#[test]
fn a_missing_log_is_an_error_naming_the_file() {
    let tmp = TmpDir::new("missing");
    let out = tmp.0.join("x");
    let o = omav(&["plot", "missing.mcap", "--out", out.to_str().unwrap()]);
    assert_eq!(o.code, 2, "stderr: {}", o.stderr);
    assert!(o.stderr.contains("missing.mcap"), "{}", o.stderr);
    assert!(!o.stderr.contains("panicked"), "{}", o.stderr);
    assert!(!out.exists(), "no output directory for a failed read");

    // A file that is not an MCAP is named too.
    let bogus = tmp.0.join("not_a_log.mcap");
    std::fs::write(&bogus, "hello").unwrap();
    let o = omav(&["plot", bogus.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert_eq!(o.code, 2, "stderr: {}", o.stderr);
    assert!(o.stderr.contains("not_a_log.mcap") && o.stderr.contains("not an MCAP"), "{}", o.stderr);
}

/// Bit flips and truncations of a real log (seeded, so every run tries the same 40): `omav
/// plot` plots what reads or fails in one line naming the file, and never panics or aborts
/// (a flipped chunk size once made the reader allocate what it claimed and abort).
#[test]
fn a_corrupt_log_is_plotted_as_far_as_it_reads_or_refused_in_one_line() {
    let tmp = TmpDir::new("corrupt");
    let log = tmp.0.join("run.mcap");
    let o = omav(&["experiment", "deploy/scenarios/hover.toml", "--seed", "2", "--log", log.to_str().unwrap()]);
    assert_eq!(o.code, 0, "{}", o.stderr);
    let good = std::fs::read(&log).unwrap();
    let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
    let mut next = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x
    };
    for case in 0..40 {
        let mut bad = good.clone();
        for _ in 0..1 + next() % 8 {
            let i = (next() % bad.len() as u64) as usize;
            bad[i] ^= 1 << (next() % 8);
        }
        if case % 4 == 0 {
            bad.truncate((next() % bad.len() as u64) as usize);
        }
        let f = tmp.0.join(format!("bad{case}.mcap"));
        std::fs::write(&f, &bad).unwrap();
        let out = tmp.0.join(format!("out{case}"));
        let o = omav(&["plot", f.to_str().unwrap(), "--out", out.to_str().unwrap()]);
        assert!(o.code == 0 || o.code == 2, "case {case}: exit {} {}", o.code, o.stderr);
        assert!(!o.stderr.contains("panicked") && !o.stderr.contains("memory allocation"), "case {case}: {}", o.stderr);
        if o.code == 2 {
            let errors: Vec<&str> = o.stderr.lines().filter(|l| l.starts_with("error")).collect();
            assert_eq!(errors.len(), 1, "case {case}: one line: {}", o.stderr);
            assert!(errors[0].contains(&format!("bad{case}.mcap")), "case {case}: names the file: {}", o.stderr);
        }
        std::fs::remove_file(&f).ok();
    }
}

/// Issue 17 §1: a log opens as a scene. `omav experiment --log` of a static push, read by
/// the independent `rosbags` parser (tests/scene_check.py, with Foxglove's Python `mcap`
/// reader): every standard channel (TF, poses, wrenches, IMU, markers) decodes with ROS 2
/// Humble's own definitions, the log's embedded definitions name the same fields, each value
/// equals the one in the channel of ours it was derived from, every frame a message or marker
/// names is joined to `world` by the transforms, the wall's static frame is where the world
/// file puts it, and every message path of the shipped Foxglove layout exists in the log.
/// Skips where rosbags is not installed, unless `OMAV_REQUIRE_ROSBAGS` is set (CI sets it).
#[test]
fn a_log_opens_as_a_scene_for_an_independent_ros2_parser() {
    let has = std::process::Command::new("python3").args(["-c", "import rosbags, mcap"]).status().map(|s| s.success()).unwrap_or(false);
    if !has {
        assert!(std::env::var_os("OMAV_REQUIRE_ROSBAGS").is_none(), "OMAV_REQUIRE_ROSBAGS is set but python3 cannot import rosbags and mcap");
        eprintln!("python rosbags or mcap not installed: the scene check skipped");
        return;
    }
    let tmp = TmpDir::new("scene");
    let log = tmp.0.join("run.mcap");
    let o = omav(&["experiment", "deploy/scenarios/static_push.toml", "--log", log.to_str().unwrap()]);
    assert_eq!(o.code, 0, "experiment: {}", o.stderr);
    let script = root().join("tools/omav/tests/scene_check.py");
    let layout = root().join("deploy/foxglove/omav-layout.json");
    let o = std::process::Command::new("python3").arg(&script).arg(&log).arg(&layout).output().unwrap();
    assert!(o.status.success(), "scene_check.py: {}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    eprintln!("{v}");
    let counts = &v["counts"];
    // 16 s at the scene's 100 Hz (the control rate is 200 Hz), the moving markers at 10 Hz.
    for ch in [
        "/scene/estimate/pose",
        "/scene/reference/pose",
        "/scene/truth/pose",
        "/scene/ft/wrench",
        "/scene/estimate/interaction_wrench",
        "/scene/estimate/disturbance_wrench",
        "/scene/truth/contact_wrench",
        "/scene/truth/disturbance_wrench",
        "/scene/imu",
    ] {
        let n = counts[ch].as_u64().unwrap_or(0);
        assert!((1500..=1700).contains(&n), "{ch}: {n} messages, not about 100 Hz over 16 s");
    }
    // /tf carries five sources at that rate: the estimate, the truth, the reference, the
    // tool tip and the tilt units.
    let tf = counts["/tf"].as_u64().unwrap_or(0);
    assert!((7500..=8500).contains(&tf), "/tf: {tf} messages");
    assert_eq!(counts["/tf_static"], 1);
    // The moving markers: the push reference and safety region, and the contact point.
    assert!((310..=330).contains(&counts["/scene/markers"].as_u64().unwrap()), "{}", counts["/scene/markers"]);
    assert_eq!(v["decode_errors"], 0);
    assert_eq!(v["definition_mismatch"].as_array().unwrap().len(), 0, "{}", v["definition_mismatch"]);
    let diffs = v["diff"].as_object().unwrap();
    for key in ["tf_base_link", "estimate_pose", "reference_pose", "truth_pose", "interaction_wrench", "truth_contact_wrench", "ft_wrench", "imu"] {
        let d = diffs.get(key).and_then(|d| d.as_f64()).unwrap_or_else(|| panic!("{key} was never compared"));
        assert!(d < 1e-9, "{key}: the scene differs from our channel by {d}");
    }
    assert_eq!(v["unresolved_frames"].as_array().unwrap().len(), 0, "{}", v["unresolved_frames"]);
    let frames: Vec<&str> = v["frames"].as_array().unwrap().iter().map(|f| f.as_str().unwrap()).collect();
    for f in ["world", "base_link", "truth/base_link", "ft_sensor", "tool_tip", "arm_0", "arm_5", "workpiece/wall"] {
        assert!(frames.contains(&f), "no frame {f} in {frames:?}");
    }
    // The wall of deploy/worlds/wall.toml, and the FT sensor of the stick arm's mount.
    let wall = &v["static"]["workpiece/wall"];
    assert_eq!(wall["parent"], "world");
    let t: Vec<f64> = wall["translation"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    assert!((t[0] - 1.56).abs() < 1e-12 && t[1].abs() < 1e-12 && (t[2] - 1.0).abs() < 1e-12, "{t:?}");
    assert_eq!(v["static"]["ft_sensor"]["parent"], "base_link");
    assert!(v["layout_paths"].as_u64().unwrap() >= 10, "{}", v["layout_paths"]);
    assert_eq!(v["layout_bad_paths"].as_array().unwrap().len(), 0, "{}", v["layout_bad_paths"]);
}
