//! The dynamics against closed forms, and contact and collisions in the plant.

use super::*;
use crate::params::GustSpec;
use omav_models::math::{quat_from_wxyz, v3};

fn cfg() -> PlantConfig {
    PlantConfig {
        vehicle: VehicleParams::default(),
        arm: ArmParams::default_stick(),
        sensors: SensorParams::default(),
        plant: PlantParams::default(),
        workpieces: vec![],
        wind: WindParams::default(),
        initial_position_w_m: [0.0, 0.0, 100.0],
        initial_yaw_rad: 0.0,
        initial_joints_rad: None,
        seed: 1,
        mismatch: false,
    }
}

fn run(p: &mut Plant, seconds: f64) {
    let n = (seconds / p.dt_s()).round() as u64;
    for _ in 0..n {
        p.advance();
    }
}

#[test]
fn free_fall_is_exact() {
    let mut p = Plant::new(&cfg()).unwrap();
    let (p0, _) = p.cog_state();
    run(&mut p, 2.0);
    let (p1, v1) = p.cog_state();
    let t = 2.0;
    assert!((p1.z - (p0.z - 0.5 * 9.81 * t * t)).abs() < 1e-9, "{}", p1.z);
    assert!((v1.z + 9.81 * t).abs() < 1e-9);
    assert!((p1.x - p0.x).abs() < 1e-12 && (p1.y - p0.y).abs() < 1e-12);
}

#[test]
fn constant_torque_about_a_principal_axis() {
    let mut c = cfg();
    c.wind.mean_torque_b_nm = [0.0, 0.0, 0.05];
    let mut p = Plant::new(&c).unwrap();
    let izz = p.mass_properties().inertia_cog[(2, 2)];
    // The stick lies along x: z stays a principal axis.
    assert!(p.mass_properties().inertia_cog[(0, 2)].abs() < 1e-15);
    run(&mut p, 3.0);
    let (_, q, _, w) = p.body_state();
    let t = 3.0;
    assert!((w.z - 0.05 / izz * t).abs() < 1e-9, "{w:?}");
    let yaw = q.euler_angles().2;
    let expect = 0.5 * 0.05 / izz * t * t;
    let wrapped = (expect + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI;
    assert!((yaw - wrapped).abs() < 1e-8, "{yaw} vs {wrapped}");
    assert!(w.x.abs() < 1e-12 && w.y.abs() < 1e-12);
}

#[test]
fn torque_free_tumbling_conserves_momentum_and_energy() {
    let mut c = cfg();
    c.arm = ArmParams::default_delta(); // a less symmetric body
    c.initial_position_w_m = [0.0, 0.0, 1000.0]; // 10 s of free fall stays clear of the ground
    let mut p = Plant::new(&c).unwrap();
    let (x, v) = p.cog_state();
    p.set_state(x, v, Quat::identity(), V3::new(1.5, -0.3, 2.0));
    let (h0, e0) = p.rotational_invariants();
    run(&mut p, 10.0);
    let (h1, e1) = p.rotational_invariants();
    assert!((h1 - h0).norm() / h0.norm() < 1e-6, "{}", (h1 - h0).norm() / h0.norm());
    assert!(((e1 - e0) / e0).abs() < 1e-6, "{}", (e1 - e0) / e0);
}

#[test]
fn force_step_gives_the_expected_acceleration() {
    let mut c = cfg();
    c.wind.gust = vec![GustSpec { start_s: 0.5, duration_s: 5.0, rise_s: 0.0, force_w_n: [3.0, -2.0, 1.0], torque_b_nm: [0.0; 3] }];
    let mut p = Plant::new(&c).unwrap();
    let m = p.mass_properties().mass_kg;
    run(&mut p, 0.4);
    let a0 = p.outputs().truth.accel_w_mps2;
    assert!(a0[0].abs() < 1e-12 && (a0[2] + 9.81).abs() < 1e-12);
    let (_, v_before) = p.cog_state();
    run(&mut p, 1.0);
    let a1 = p.outputs().truth.accel_w_mps2;
    assert!((a1[0] - 3.0 / m).abs() < 1e-12 && (a1[1] + 2.0 / m).abs() < 1e-12 && (a1[2] - (1.0 / m - 9.81)).abs() < 1e-12);
    let (_, v_after) = p.cog_state();
    // Over [0.4, 1.4] s the force acted for 0.9 s of it (from 0.5 s, step at a tick boundary).
    let dv = v_after - v_before;
    assert!((dv.x - 3.0 / m * 0.9).abs() < 2e-3 * 3.0 / m, "{dv:?}");
}

fn wall_cfg(push_n: f64, side_n: f64) -> PlantConfig {
    let mut c = cfg();
    c.initial_position_w_m = [0.0, 0.0, 0.2]; // resting on the legs
    c.plant.ground.friction_mu = 0.0; // legs slide freely: the wall takes all the push
                                      // A vertical wall facing −x, 2 mm beyond the tool tip (at x = 0.555).
    let q = Quat::from_axis_angle(&V3::y_axis(), -std::f64::consts::FRAC_PI_2);
    c.workpieces = vec![WorkpieceSpec { name: String::new(), position_w_m: [0.557, 0.0, 0.2], q_wp: quat_to_wxyz(&q), half_size_m: [1.0, 5.0], stiffness_n_per_m: None, damping_ns_per_m: None }];
    c.wind.mean_force_w_n = [push_n, side_n, 0.0];
    c
}

#[test]
fn pressed_tool_settles_at_the_expected_penetration() {
    let c = wall_cfg(5.0, 0.0);
    let k = c.plant.contact.stiffness_n_per_m;
    let mut p = Plant::new(&c).unwrap();
    run(&mut p, 4.0);
    let t = p.outputs().truth;
    assert_eq!(t.in_contact, 1);
    assert_eq!(t.contact_surface, 1);
    assert!((t.penetration_m - 5.0 / k).abs() < 0.01 * 5.0 / k, "{} vs {}", t.penetration_m, 5.0 / k);
    assert!((t.contact_force_b_n[0] + 5.0).abs() < 0.05, "{:?}", t.contact_force_b_n);
    assert_eq!(t.collisions, 0);
}

#[test]
fn sliding_friction_is_mu_times_normal() {
    let c = wall_cfg(5.0, 3.0);
    let mu = c.plant.contact.friction_mu;
    let mut p = Plant::new(&c).unwrap();
    run(&mut p, 1.5);
    let t = p.outputs().truth;
    assert_eq!(t.in_contact, 1);
    assert!(t.velocity_w_mps[1] > 0.2, "not sliding: {:?}", t.velocity_w_mps);
    // In the world frame: the wall's normal is −x; the vehicle may yaw as it slides.
    let f = quat_from_wxyz(&t.q_wb) * v3(&t.contact_force_b_n);
    let ratio = (f.y.powi(2) + f.z.powi(2)).sqrt() / f.x.abs();
    assert!((ratio - mu).abs() < 0.01 * mu, "{ratio}");
    assert!(f.y < 0.0, "friction opposes the sliding");
}

#[test]
fn no_contact_force_when_apart_and_at_rest_on_the_ground() {
    let mut c = wall_cfg(0.0, 0.0);
    c.workpieces[0].position_w_m[0] = 1.0;
    let mut p = Plant::new(&c).unwrap();
    run(&mut p, 2.0);
    let t = p.outputs().truth;
    assert_eq!(t.in_contact, 0);
    assert_eq!(t.contact_force_b_n, [0.0; 3]);
    // Resting on the legs: the ground carries the weight.
    let m = p.mass_properties().mass_kg;
    assert!((t.ground_force_w_n[2] - m * 9.81).abs() < 1e-3 * m * 9.81);
    assert_eq!(t.collisions, 0);
}

#[test]
fn a_rotor_touching_a_surface_is_a_collision() {
    let mut c = cfg();
    c.initial_position_w_m = [0.0, 0.0, 0.2];
    // A table 0.3 m above the rotors, then the vehicle is thrown up into it.
    c.workpieces = vec![WorkpieceSpec { name: String::new(), position_w_m: [0.0, 0.0, 0.6], q_wp: [0.0, 1.0, 0.0, 0.0], half_size_m: [1.0, 1.0], stiffness_n_per_m: None, damping_ns_per_m: None }];
    let mut p = Plant::new(&c).unwrap();
    let (x, _) = p.cog_state();
    p.set_state(x, V3::new(0.0, 0.0, 4.0), Quat::identity(), V3::zeros());
    run(&mut p, 0.3);
    assert_eq!(p.outputs().truth.collisions, 1);
}

#[test]
fn sensors_arrive_at_their_rates_with_latency() {
    let mut p = Plant::new(&cfg()).unwrap();
    let (mut ft, mut imu, mut mocap) = (0, 0, 0);
    let mut last_stamp = 0;
    for _ in 0..1000 {
        let o = p.outputs();
        ft += o.ft.is_some() as u32;
        imu += o.imu.is_some() as u32;
        if let Some(m) = o.mocap {
            mocap += 1;
            assert_eq!(m.header.publish_ns - m.header.stamp_ns, 5_000_000);
            assert!(m.header.stamp_ns > last_stamp || mocap == 1);
            last_stamp = m.header.stamp_ns;
        }
        p.advance();
    }
    assert_eq!((ft, imu), (1000, 500));
    assert_eq!(mocap, 100); // frames from 0 ms .. 990 ms, the last arriving at 995 ms
}

#[test]
fn same_seed_same_run_and_mismatch_differs_by_seed() {
    let mut c = cfg();
    c.mismatch = true;
    let a = Plant::new(&c).unwrap().true_model().clone();
    let b = Plant::new(&c).unwrap().true_model().clone();
    assert_eq!(a, b);
    c.seed = 2;
    let d = Plant::new(&c).unwrap().true_model().clone();
    assert_ne!(a.k_f, d.k_f);
    let n = VehicleParams::default();
    assert!((a.k_f / n.rotor.k_f - 1.0).abs() <= 0.10);
    assert!(a.cog_offset_b.norm() <= 0.01);
    // Each rotor its own thrust constant, within the spread of the vehicle's, all different.
    let spread = c.plant.mismatch.rotor_k_f_spread_frac;
    for k in a.rotor_k_f {
        assert!((k / a.k_f - 1.0).abs() <= spread, "{k} vs {}", a.k_f);
    }
    let mut ks = a.rotor_k_f.to_vec();
    ks.sort_by(f64::total_cmp);
    ks.dedup();
    assert_eq!(ks.len(), 12);
    // The spread is its own draw: without it, the seed's other parameters are the same.
    c.seed = 1;
    c.plant.mismatch.rotor_k_f_spread_frac = 0.0;
    let e = Plant::new(&c).unwrap().true_model().clone();
    assert_eq!((e.k_f, e.cog_offset_b, e.vehicle.body.core_mass_kg), (a.k_f, a.cog_offset_b, a.vehicle.body.core_mass_kg));
    assert_eq!(e.rotor_k_f, [a.k_f; 12]);
    // Without mismatch, every rotor is nominal.
    c.mismatch = false;
    assert_eq!(Plant::new(&c).unwrap().true_model().rotor_k_f, [n.rotor.k_f; 12]);
}

#[test]
fn the_joint_encoders_read_the_joints_to_a_count() {
    let mut c = cfg();
    c.arm = ArmParams::default_delta();
    c.initial_joints_rad = Some([0.1234567, -0.3456789, 0.7654321]);
    let p = Plant::new(&c).unwrap();
    let res = c.sensors.arm.resolution_rad();
    assert!((res - std::f64::consts::TAU / 4096.0).abs() < 1e-15);
    let q = p.joint_encoders_rad();
    for (r, t) in q.iter().zip(p.arm_config().joints_rad) {
        assert!((r - t).abs() <= 0.5 * res + 1e-15, "{r} vs {t}");
        assert!(((r / res) - (r / res).round()).abs() < 1e-9, "{r} is not a whole count");
    }
    assert_ne!(q, p.arm_config().joints_rad, "the encoders are not the truth");
}

#[test]
fn bad_sensor_rate_is_an_error() {
    let mut c = cfg();
    c.sensors.imu.rate_hz = 300.0;
    assert_eq!(Plant::new(&c).err(), Some(PlantError::RateNotDivisor("imu.rate_hz", 300.0)));
}

#[test]
fn standing_on_its_legs_from_the_start_it_stays_put_and_the_sensors_read_only_its_weight() {
    // Feet exactly on the ground (the scenarios' "resting on the legs"), rotors still. The
    // plant settles the legs under the weight at t = 0 (no drop), and the sensors read the
    // tick's mean acceleration: the legs' stiff regularised friction made the instantaneous
    // one alternate from tick to tick, and the FT read it as newtons of arm reaction.
    let mut c = cfg();
    let lowest = c.vehicle.geometry.leg_feet_b_m.iter().map(|f| f[2]).fold(f64::INFINITY, f64::min);
    c.initial_position_w_m = [0.0, 0.0, -lowest];
    let mut p = Plant::new(&c).unwrap();
    let z0 = p.outputs().truth.position_w_m[2];
    let arm = omav_models::Arm::new(&c.arm);
    let at_rest = arm.gravity_wrench(&arm.home(), &omav_models::math::g_w(), &arm.ft_pos_b) + p.ft_bias();
    let (mut worst_ft, mut worst_acc, mut worst_dz, mut n_ft) = (0.0_f64, 0.0_f64, 0.0_f64, 0);
    for _ in 0..500 {
        p.advance();
        let o = p.outputs();
        if let Some(ft) = o.ft {
            let f = v3(&ft.force_s_n) - V3::new(at_rest[0], at_rest[1], at_rest[2]);
            worst_ft = worst_ft.max(f.norm());
            n_ft += 1;
        }
        if let Some(imu) = o.imu {
            worst_acc = worst_acc.max((v3(&imu.accel_i_mps2).norm() - 9.81).abs());
        }
        worst_dz = worst_dz.max((o.truth.position_w_m[2] - z0).abs());
    }
    assert!(n_ft > 400);
    // The legs' compression under the weight is ≈ 0.6 mm: a start that drops shows it.
    assert!(worst_dz < 1e-4, "it moved by {worst_dz} m");
    // FT noise 0.1 N per axis, accelerometer 0.05 m/s²: 5 σ of the 3-axis norm.
    assert!(worst_ft < 5.0 * 0.1 * 3f64.sqrt(), "FT off its at-rest reading by {worst_ft} N");
    assert!(worst_acc < 5.0 * 0.05 * 3f64.sqrt(), "accelerometer off g by {worst_acc} m/s²");
}

/// Issue 15 point 4: the IMU's and the FT sensor's biases random-walk at their datasheet-like
/// rates (sensors.toml): over 20 s, across 8 seeds and 3 axes, the spread of each bias's
/// change is σ_w √20 (within what 24 samples allow), and with the walks off they stay put.
#[test]
fn the_sensor_biases_walk_at_their_rates() {
    let t = 20.0;
    let change = |seed: u64, walk: bool| {
        let mut c = cfg();
        c.seed = seed;
        if !walk {
            c.sensors.imu.gyro_bias_rw_radps_sqrt_s = 0.0;
            c.sensors.imu.accel_bias_rw_mps2_sqrt_s = 0.0;
            c.sensors.ft.force_bias_rw_n_sqrt_s = 0.0;
            c.sensors.ft.torque_bias_rw_nm_sqrt_s = 0.0;
        }
        let mut p = Plant::new(&c).unwrap();
        let (g0, a0, f0) = (p.imu_biases().0, p.imu_biases().1, p.ft_bias());
        for _ in 0..(t / p.dt_s()).round() as u64 {
            let _ = p.outputs();
            p.advance();
        }
        (p.imu_biases().0 - g0, p.imu_biases().1 - a0, p.ft_bias() - f0)
    };
    let s = SensorParams::default();
    let (mut g, mut a, mut f) = (Vec::new(), Vec::new(), Vec::new());
    for seed in 1..=8 {
        let (dg, da, df) = change(seed, true);
        g.extend(dg.iter().copied());
        a.extend(da.iter().copied());
        f.extend(df.fixed_rows::<3>(0).iter().copied());
    }
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
    for (name, v, rw) in [("gyro", &g, s.imu.gyro_bias_rw_radps_sqrt_s), ("accelerometer", &a, s.imu.accel_bias_rw_mps2_sqrt_s), ("FT force", &f, s.ft.force_bias_rw_n_sqrt_s)] {
        let ratio = rms(v) / (rw * t.sqrt());
        assert!(ratio > 0.6 && ratio < 1.5, "{name}: spread {} against {}", rms(v), rw * t.sqrt());
    }
    let (dg, da, df) = change(1, false);
    assert!(dg.norm() == 0.0 && da.norm() == 0.0 && df.norm() == 0.0, "no walk: {dg:?} {da:?} {df:?}");
}
