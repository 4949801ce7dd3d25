//! The hybrid controller in closed loop: the static push that pins the sign convention.

use omav_experiment::{run_observed, NoSink};
use omav_models::math::{quat_from_wxyz, v3, V3};
use omav_tests::scenario;

#[test]
fn static_push_holds_5_n_on_the_wall_with_the_documented_sign() {
    let res = scenario("static_push.toml");
    for seed in 1..=3 {
        let (mut sum, mut n, mut max_err) = (0.0, 0, 0.0f64);
        let r = run_observed(&res, seed, &mut NoSink, |v| {
            if v.time_s >= 11.0 {
                // Contact force on the vehicle, world frame: the wall (z_P = −x_W) pushes back
                // along −x_W when the tool pushes along +x_W.
                let f_w = quat_from_wxyz(&v.truth.q_wb) * v3(&v.truth.contact_force_b_n);
                sum += -f_w.x;
                n += 1;
                max_err = max_err.max((-f_w.x - 5.0).abs());
                assert_eq!(v.truth.in_contact, 1, "seed {seed}: contact lost at {} s", v.time_s);
            }
        })
        .unwrap();
        let mean = sum / n as f64;
        assert!((mean - 5.0).abs() < 0.25, "seed {seed}: mean push {mean:.3} N (max error {max_err:.2} N)");
        assert_eq!(r.collisions, 0);
    }
}

#[test]
fn force_range_holds_half_a_newton_to_10_n_without_contact_loss_within_10_percent() {
    // 0.5 N is 0.17 mm into a 3 kN/m wall: it bounced (10 losses) until the approach was
    // guarded and a bounce held (issue 19).
    let res = scenario("force_range.toml");
    for seed in 1..=2 {
        let r = omav_experiment::run(&res, seed, &mut NoSink).unwrap();
        assert_eq!(r.collisions, 0, "seed {seed}");
        let levels: Vec<_> = r.force_levels.iter().filter(|l| l.level_n >= 0.5 && l.level_n <= 10.0).collect();
        assert_eq!(levels.len(), 5, "seed {seed}: {:?}", r.force_levels);
        for l in levels {
            assert_eq!(l.contact_losses, 0, "seed {seed}: {l:?}");
            assert!(l.mean_relative_error <= 0.10, "seed {seed}: {l:?}");
        }
    }
}

#[test]
fn table_push_makes_a_sideways_force_through_pitch() {
    // ζ = z_B ≠ χ = x_B: the tool is horizontal and pushes down on a table by pitching.
    let res = scenario("table_push.toml");
    for seed in 1..=3 {
        let r = omav_experiment::run(&res, seed, &mut NoSink).unwrap();
        let l = &r.force_levels[0];
        assert!(l.samples_used() > 500, "seed {seed}: too little contact {l:?}");
        assert!((l.mean_push_n - 3.0).abs() < 0.3, "seed {seed}: {l:?}");
        assert_eq!(l.contact_losses, 0, "seed {seed}");
        assert_eq!(r.collisions, 0, "seed {seed}");
    }
}

#[test]
fn l_slide_meets_the_paper_figures_over_seeds_with_and_without_the_virtual_disturbance() {
    // Issue 15's bars: force RMSE ≤ 0.35 N (≤ 0.45 N disturbed; 10 seeds gave 0.18–0.25 and
    // 0.33–0.38), no contact loss, no collision; on hardware the paper reports 0.54 and
    // 0.79 N. l_slide_flowing: the corner flown through.
    for (name, limit) in [("l_slide.toml", 0.35), ("l_slide_disturbed.toml", 0.45), ("l_slide_flowing.toml", 0.35)] {
        let res = scenario(name);
        for seed in 1..=3 {
            let r = omav_experiment::run(&res, seed, &mut NoSink).unwrap();
            assert!(r.force_rmse_n <= limit, "{name} seed {seed}: rmse {}", r.force_rmse_n);
            assert!(r.force_rmse_n > 0.0, "{name} seed {seed}: nothing scored");
            assert_eq!(r.contact_losses, 0, "{name} seed {seed}");
            assert_eq!(r.collisions, 0, "{name} seed {seed}");
            assert_eq!(r.arm_rejections, 0, "{name} seed {seed}");
        }
    }
}

#[test]
fn the_flowing_l_passes_its_corner_without_stopping_and_rests_at_its_stops() {
    let res = scenario("l_slide_flowing.toml");
    let i = res.scenario.waypoint.iter().position(|w| w.pass_through).expect("a pass-through corner");
    let t = res.reference.times_s()[i];
    let c = res.reference.sample(t);
    assert!((c.position_w - V3::from(res.scenario.waypoint[i].position_w_m)).norm() < 1e-9);
    assert!(c.velocity_w.norm() > 0.05, "{:?}", c.velocity_w);
    for j in [i - 1, i + 1] {
        let s = res.reference.sample(res.reference.times_s()[j]);
        assert!(s.velocity_w.norm() < 1e-9, "waypoint {j} is a stop: {:?}", s.velocity_w);
    }
}

#[test]
fn l_slide_slides_without_ringing_and_the_estimate_books_no_force_before_the_touch() {
    // Issue 19: the true normal force's spread over the steady slide ≤ 0.10 N (the old PI
    // rang at 5 Hz, 0.3 N), RMSE ≤ 0.25 N, and |f̂_i| ≤ 0.5 N from t = 0 until the tool first
    // touches (it read 25 N at t = 0, then ≈ 1 N from the legs' friction chatter).
    let res = scenario("l_slide.toml");
    for seed in 1..=3 {
        let r = omav_experiment::run(&res, seed, &mut NoSink).unwrap();
        assert!(r.force_ripple_std_n <= 0.10, "seed {seed}: ripple {} N", r.force_ripple_std_n);
        assert!(r.force_rmse_n <= 0.25, "seed {seed}: rmse {} N", r.force_rmse_n);
        assert!(r.fi_at_rest_max_n <= 0.5, "seed {seed}: f_i at rest {} N", r.fi_at_rest_max_n);
        assert_eq!(r.contact_losses, 0, "seed {seed}");
    }
}

#[test]
fn a_stiffer_workpiece_is_scored_on_its_own_stiffness() {
    // The workpiece's own material (stiffness_n_per_m) reaches the plant: on a 10 kN/m table
    // the tool sinks a third as far for the same push.
    let soft = scenario("static_push.toml");
    let mut hard = soft.clone();
    for w in &mut hard.scenario.bodies {
        w.stiffness_n_per_m = Some(10_000.0);
    }
    let depth = |res: &omav_experiment::Resolved| {
        let w = &res.scenario.bodies[0];
        let q_wp = omav_models::math::quat_from_wxyz(&w.q_wp);
        let origin = omav_models::math::V3::from(w.position_w_m);
        let mut d = Vec::new();
        omav_experiment::run_observed(res, 1, &mut NoSink, |v| {
            if v.time_s > 10.0 && v.time_s < 16.0 && v.truth.in_contact == 1 {
                // Below the face along its normal.
                d.push(-(q_wp.inverse() * (omav_models::math::v3(&v.truth.tip_w_m) - origin)).z);
            }
        })
        .unwrap();
        d.iter().sum::<f64>() / d.len().max(1) as f64
    };
    let (ds, dh) = (depth(&soft), depth(&hard));
    assert!(ds > 0.0 && dh > 0.0, "{ds} {dh}");
    assert!((dh / ds - 0.3).abs() < 0.05, "depth {dh} m on 10 kN/m against {ds} m on 3 kN/m");
}

/// Writes a variant of a shipped task to a temp dir (never the source tree), its
/// `params_dir` pointing at the shipped parameters, and loads it.
fn variant(base: &str, tag: &str, edit: impl Fn(String) -> String) -> Result<omav_experiment::Resolved, String> {
    let root = omav_tests::root();
    let text = std::fs::read_to_string(root.join("deploy/tasks").join(base)).unwrap();
    let params = format!("params_dir = {:?}", root.join("deploy/params").to_str().unwrap());
    let t = text.replace("params_dir = \"../params\"", &params);
    assert_ne!(t, text, "{base}: params_dir is not ../params");
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos();
    let dir = std::env::temp_dir().join(format!("omav-test-variant-{tag}-{}-{nanos}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join(format!("{tag}.toml"));
    std::fs::write(&p, edit(t)).unwrap();
    let r = omav_experiment::resolve(&p).map_err(|e| e.to_string());
    std::fs::remove_dir_all(&dir).ok();
    r
}

#[test]
fn impossible_tasks_are_refused_with_the_key_and_the_reason() {
    // A push the rotors cannot make.
    let e = variant("static_push.toml", "force", |t| t.replace("force_n = 5.0", "force_n = 300.0")).unwrap_err();
    assert!(e.contains("waypoint[") && e.contains("force_n") && e.contains("more than the rotors give"), "{e}");
    // A waypoint that puts the body inside the wall.
    let e = variant("static_push.toml", "inside", |t| t.replace("position_w_m = [1.02, 0.0, 1.0]", "position_w_m = [1.56, 0.0, 1.0]")).unwrap_err();
    assert!(e.contains("position_w_m") && e.contains("inside workpiece 0"), "{e}");
    // A tool target for the stick, which has no joints.
    let e = variant("static_push.toml", "stick", |t| t.replace("time_s = 16.0\n", "time_s = 16.0\ntool_b_m = [0.5, 0.0, 0.0]\n")).unwrap_err();
    assert!(e.contains("tool_b_m") && e.contains("no joints"), "{e}");
    // A delta tool target out of reach, even if only on the way.
    let e = variant("l_slide.toml", "reach", |t| t.replace("tool_b_m = [0.0, 0.0, -0.45]", "tool_b_m = [0.0, 0.0, -0.75]")).unwrap_err();
    assert!(e.contains("tool_b_m") && e.contains("out of reach"), "{e}");
    // A climb the rotors cannot accelerate for (0.96 m in 0.2 s, rest to rest).
    let e = variant("l_slide.toml", "fast", |t| t.replacen("time_s = 4.0\n", "time_s = 0.7\n", 1)).unwrap_err();
    assert!(e.contains("waypoint[1].time_s") && e.contains("more than the rotors give"), "{e}");
    // A push through the attitude whose reference overshoots the contact's geometry (the
    // 7° the scenarios carried before issue 15: the tip planned 3.8 cm into the table): the
    // error names the attitude that touches.
    let e = variant("table_push.toml", "overshoot", |t| t.replace("rpy_deg = [0.0, 3.099, 0.0]", "rpy_deg = [0.0, 7.0, 0.0]")).unwrap_err();
    assert!(e.contains("waypoint[4].rpy_deg") && e.contains("into workpiece 0") && e.contains("rpy_deg = [0.00, 3.09"), "{e}");
    // ... and one from outside the safety region (§3.1.3): the body 0.63 m over the table,
    // the tip 0.555 m out.
    let e = variant("table_push.toml", "outside", |t| t.replace("position_w_m = [0.35, 0.0, 1.0]", "position_w_m = [0.35, 0.0, 1.6]")).unwrap_err();
    assert!(e.contains("rpy_deg") && e.contains("outside the safety region"), "{e}");
    // The shipped files themselves pass.
    assert!(variant("l_slide.toml", "ok", |t| t).is_ok());
    assert!(variant("consecutive_workpieces.toml", "ok", |t| t).is_ok());
}

#[test]
fn triangle_moves_the_tool_with_the_arm_while_the_force_holds() {
    // §5.3: the body holds still, the delta arm traces the triangle on the table at 3 N.
    let res = scenario("triangle.toml");
    for seed in 1..=2 {
        let r = omav_experiment::run(&res, seed, &mut NoSink).unwrap();
        assert!(r.force_rmse_n < 0.6, "seed {seed}: rmse {}", r.force_rmse_n);
        assert!(r.ee_position_rmse_m < 0.02, "seed {seed}: tool off its path by {} m", r.ee_position_rmse_m);
        assert_eq!(r.contact_losses, 0, "seed {seed}");
        assert_eq!(r.collisions, 0, "seed {seed}");
        assert_eq!(r.arm_rejections, 0, "seed {seed}");
    }
}

#[test]
fn consecutive_workpieces_meets_the_acceptance_over_seeds() {
    // §5.4, issue 4: attitude error within 4.5°, no contact loss through the corner
    // transitions, no collision.
    let res = scenario("consecutive_workpieces.toml");
    for seed in 1..=3 {
        let r = omav_experiment::run(&res, seed, &mut NoSink).unwrap();
        assert!(r.force_rmse_n < 0.3, "seed {seed}: rmse {}", r.force_rmse_n);
        assert!(r.attitude_error_max_deg <= 4.5, "seed {seed}: attitude {}", r.attitude_error_max_deg);
        assert_eq!(r.contact_losses, 0, "seed {seed}");
        assert_eq!(r.collisions, 0, "seed {seed}");
    }
}

/// Eq. 34–36 on walls tilted 15°, 30° and 45° from the tool axis, with the plant's Coulomb
/// friction (μ = 0.3: it holds the tip at 15°, not at 30° and 45°): the true normal push
/// within 5 % of the 5 N reference over its steady window. Without the adaptation the loop
/// tracks the reference's part along ζ only and is further off on every wall (10 seeds:
/// 1.1 / 4.5 / 3.7 % against 0.17 / 0.15 / 1.7 %, docs/experiments.md). How far the bare loop
/// lands depends on how the friction took the tip at the touch (from N = |p| / (1 + μ) to
/// N = |p| / (1 − μ) at 45°), so no bound is put on that beyond the comparison.
#[test]
fn the_reference_adaptation_holds_the_normal_force_on_tilted_walls() {
    for deg in [15, 30, 45] {
        let res = scenario(&format!("tilted_{deg}.toml"));
        assert!(res.controller.force.adapt_reference);
        let mut bare = res.clone();
        bare.controller.force.adapt_reference = false;
        let (mut with, mut without) = (0.0f64, 0.0f64);
        for seed in 1..=2 {
            let r = omav_experiment::run(&res, seed, &mut NoSink).unwrap();
            assert_eq!((r.collisions, r.contact_losses), (0, 0), "{deg} deg, seed {seed}");
            let l = &r.force_levels[0];
            assert!(l.mean_relative_error <= 0.05, "{deg} deg, seed {seed}: {l:?}");
            with = with.max(l.mean_relative_error);
            let b = omav_experiment::run(&bare, seed, &mut NoSink).unwrap();
            without = without.max(b.force_levels[0].mean_relative_error);
        }
        eprintln!("{deg} deg: largest normal-force error {:.2} % with the adaptation, {:.2} % without", with * 100.0, without * 100.0);
        assert!(without > with, "{deg} deg: the adaptation is what holds it ({with} vs {without})");
    }
}

/// static_push in a world whose wall stands 2 cm deeper than the task was planned for (within
/// the workpiece tolerance): the planned approach ends 1 cm short of it, the guarded approach
/// creeps on and finds it, and the push holds 5 N from then on, over three seeds. Without the
/// creep (`approach_overrun_m = 0`) the tool never touches it.
/// static_push's task in deploy/worlds/wall.toml with the wall's face at `x_m` instead of
/// 1.56 (the task's frame): the world a surface off its plan stands in.
fn static_push_with_the_wall_at(x_m: f64) -> omav_experiment::Resolved {
    let root = omav_tests::root();
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos();
    let dir = std::env::temp_dir().join(format!("omav-test-wall-{}-{nanos}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text = std::fs::read_to_string(root.join("deploy/worlds/wall.toml")).unwrap();
    let moved = text.replace("position_w_m = [1.56, 0.0, 1.0]", &format!("position_w_m = [{x_m}, 0.0, 1.0]"));
    assert_ne!(moved, text);
    let world = dir.join("moved.toml");
    std::fs::write(&world, moved).unwrap();
    let sc = dir.join("scenario.toml");
    std::fs::write(&sc, omav_experiment::scenario::scenario_text(&root.join("deploy/tasks/static_push.toml"), &world).unwrap()).unwrap();
    let res = omav_experiment::scenario::resolve_simulated(&sc).unwrap_or_else(|e| panic!("{e}"));
    std::fs::remove_dir_all(&dir).ok();
    res
}

#[test]
fn a_wall_deeper_than_planned_is_found_by_the_guarded_approach() {
    let res = static_push_with_the_wall_at(1.58);
    for seed in 1..=3 {
        let (mut sum, mut n, mut first) = (0.0, 0, None);
        let r = run_observed(&res, seed, &mut NoSink, |v| {
            if v.truth.in_contact == 1 && first.is_none() {
                first = Some(v.time_s);
            }
            if v.time_s >= 13.0 {
                let f_w = quat_from_wxyz(&v.truth.q_wb) * v3(&v.truth.contact_force_b_n);
                sum += -f_w.x;
                n += 1;
                assert_eq!(v.truth.in_contact, 1, "seed {seed}: contact lost at {} s", v.time_s);
            }
        })
        .unwrap();
        let first = first.unwrap_or_else(|| panic!("seed {seed}: the deeper wall was never touched"));
        let mean = sum / n as f64;
        assert!(first > 8.0, "seed {seed}: touched at {first:.2} s, before the planned approach's end");
        assert!((mean - 5.0).abs() < 0.25, "seed {seed}: mean push {mean:.3} N after 13 s (touched at {first:.2} s)");
        assert_eq!((r.collisions, r.contact_losses), (0, 0), "seed {seed}");
        assert_eq!(r.in_process.map(|c| c.surfaces_not_found), Some(0), "seed {seed}: found, so not said missing");
    }
    // The creep bounded to 1 mm, so the wall lies past its bound (a world farther off than
    // the 5 cm tolerance is refused at planning): not found, said once, nothing hit.
    let mut beyond = res.clone();
    beyond.controller.force.approach_overrun_m = 0.001;
    let mut touched = false;
    let r = run_observed(&beyond, 1, &mut NoSink, |v| touched |= v.truth.in_contact == 1).unwrap();
    assert!(!touched && r.collisions == 0, "the wall beyond the bound is not reached");
    assert_eq!(r.in_process.map(|c| c.surfaces_not_found), Some(1), "and the push says it found no surface");
    let mut off = res.clone();
    off.controller.force.approach_overrun_m = 0.0;
    let mut touched = false;
    run_observed(&off, 1, &mut NoSink, |v| touched |= v.truth.in_contact == 1).unwrap();
    assert!(!touched, "without the creep the deeper wall is not reached (the test's premise)");
}

/// static_push in worlds whose wall stands 2 and 4 cm nearer than planned (within the
/// workpiece tolerance): the tool meets it in free flight, before the planned approach's end
/// (6.5 s), at the plan's speed. The force guard stops the reference short of the touch, so
/// the position loop does not press the wall while no force is asked (at most the bounce of
/// the first touch), and the push that follows flies the plan shifted back: 5 N held from 10 s,
/// no contact lost, over three seeds. Without the guard (`early_standoff_m = 0`) the 4 cm wall
/// is pressed by the position loop's error and the push loses its contact (the premise).
#[test]
fn a_wall_nearer_than_planned_is_met_by_the_force_guard() {
    for x_m in [1.54, 1.52] {
        let res = static_push_with_the_wall_at(x_m);
        for seed in 1..=3 {
            let (mut sum, mut n, mut first, mut pressed) = (0.0, 0, None::<f64>, 0.0f64);
            let r = run_observed(&res, seed, &mut NoSink, |v| {
                let push = -(quat_from_wxyz(&v.truth.q_wb) * v3(&v.truth.contact_force_b_n)).x;
                if v.truth.in_contact == 1 && first.is_none() {
                    first = Some(v.time_s);
                }
                // Half a second after the touch, until the push is asked: what the position
                // loop presses with.
                if first.is_some_and(|t| v.time_s > t + 0.5) && v.time_s < 6.5 {
                    pressed = pressed.max(push);
                }
                if v.time_s >= 10.0 {
                    sum += push;
                    n += 1;
                }
            })
            .unwrap();
            let first = first.unwrap_or_else(|| panic!("wall at {x_m}, seed {seed}: never touched"));
            assert!(first < 6.3, "wall at {x_m}, seed {seed}: touched at {first:.2} s, not before the plan's approach");
            let early = r.in_process.map(|c| c.early_touches);
            assert!(early >= Some(1), "wall at {x_m}, seed {seed}: {early:?}");
            assert!(pressed < 0.5, "wall at {x_m}, seed {seed}: pressed with {pressed:.2} N before the push was asked");
            let mean = sum / n as f64;
            assert!((mean - 5.0).abs() < 0.25, "wall at {x_m}, seed {seed}: mean push {mean:.3} N");
            assert_eq!((r.collisions, r.contact_losses), (0, 0), "wall at {x_m}, seed {seed}");
        }
    }
    let mut off = static_push_with_the_wall_at(1.52);
    off.controller.force.early_standoff_m = 0.0;
    let r = run_observed(&off, 1, &mut NoSink, |_| {}).unwrap();
    assert_eq!(r.in_process.map(|c| c.early_touches), Some(0));
    assert!(r.contact_losses > 0, "without the guard the nearer wall costs the push its contact (the test's premise)");
}
