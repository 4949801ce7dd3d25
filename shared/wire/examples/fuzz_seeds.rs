//! Writes valid frames of every message the decoders know into the fuzz corpora
//! (`fuzz/corpus/<target>/`), so the fuzzers start from the accepted paths.
//!
//! `cargo run -p omav-wire --example fuzz_seeds`

use omav_messages::{fc, Header, HwActuators, HwImu};
use omav_wire::{mavlink, natnet};

fn main() -> std::io::Result<()> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus");
    let m = dir.join("mavlink_frame");
    let n = dir.join("natnet_packet");
    std::fs::create_dir_all(&m)?;
    std::fs::create_dir_all(&n)?;
    let mut s = mavlink::Sender::new(1, 1);
    let mut buf = [0u8; mavlink::MAX_FRAME];
    let imu = HwImu { header: Header { stamp_ns: 1_000_000, ..Default::default() }, gyro_i_radps: [0.1, 0.2, 0.3], accel_i_mps2: [0.0, 0.0, 9.81], fc_mode: 0 };
    let act = HwActuators { armed: 1, fc_mode: fc::HOLD, hold_offset_w_m: [0.0, 0.0, 0.05], ..Default::default() };
    let msgs = [mavlink::imu_to_mavlink(&imu), mavlink::heartbeat(fc::HOLD, true), mavlink::actuators_to_mavlink(&act), mavlink::fc_command(5, true, fc::LAND, &[0.0; 3]), mavlink::companion_heartbeat()];
    for (i, msg) in msgs.iter().enumerate() {
        let len = s.frame(msg, &mut buf);
        std::fs::write(m.join(format!("seed{i}")), &buf[..len])?;
    }
    let mut v = Vec::new();
    let body = natnet::RigidBody { id: 1, position_m: [0.0, 0.0, 1.0], q_xyzw: [0.0, 0.0, 0.0, 1.0], mean_error_m: 0.001, tracking_valid: true };
    natnet::encode_frame(&mut v, 7, &[body, natnet::RigidBody { id: 2, ..body }], 1.5, 99);
    std::fs::write(n.join("frame"), &v)?;
    natnet::encode_serverinfo(&mut v, "omav-plant", 1_000_000_000, 1511);
    std::fs::write(n.join("serverinfo"), &v)?;
    natnet::encode_modeldef(&mut v, &[("omav", 1), ("table", 2)]);
    std::fs::write(n.join("modeldef"), &v)?;
    natnet::encode_connect(&mut v);
    std::fs::write(n.join("connect"), &v)?;
    println!("seeds in {}", dir.display());
    Ok(())
}
