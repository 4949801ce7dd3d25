//! One EKF prediction plus one full measurement update (pose, velocity, gyro, accelerometer
//! and FT: every
//! measurement the filter takes), on a state in contact with a disturbance.

use criterion::{criterion_group, criterion_main, Criterion};
use omav_estimation::ekf::{Ekf, EkfModel, EkfNoise};
use omav_models::math::{Quat, M3, V3};
use omav_models::Wrench;
use std::hint::black_box;

fn noise() -> EkfNoise {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../deploy/params/ekf.toml")).unwrap();
    let p: omav_estimation::EstimationParams = omav_models::params::parse_toml(&text, std::path::Path::new("ekf.toml")).unwrap();
    p.ekf
}

fn bench(c: &mut Criterion) {
    let model = EkfModel { mass_kg: 4.34, inertia: M3::from_diagonal(&V3::new(0.08, 0.09, 0.16)), cog_b: V3::new(0.014, 0.0, 0.0), tip_b: V3::new(0.555, 0.0, 0.0), ft_pos_b: V3::new(0.16, 0.0, 0.0) };
    let mut ekf = Ekf::new(0, V3::new(0.0, 0.0, 1.0), Quat::identity(), V3::zeros(), model, noise());
    let u = Wrench::new(0.5, 0.0, 42.6, 0.0, 0.02, 0.0);
    let q = Quat::from_axis_angle(&V3::z_axis(), 0.01);
    let mut t = 0u64;
    c.bench_function("ekf_step", |b| {
        b.iter(|| {
            t += 5_000_000;
            ekf.predict(t, black_box(&u));
            let _ = ekf.update_pose(t, black_box(&V3::new(0.001, 0.0, 1.0)), black_box(&q), &u);
            let _ = ekf.update_velocity(t, black_box(&V3::new(0.0, 0.01, 0.0)), &u);
            let _ = ekf.update_gyro(t, black_box(&V3::new(0.0, 0.0, 0.01)), &u);
            let _ = ekf.update_accel(t, black_box(&V3::new(0.1, 0.0, 9.8)), &u);
            let _ = ekf.update_ft(t, black_box(&Wrench::new(-3.0, 0.0, 0.0, 0.0, 0.0, 0.0)), &u);
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
