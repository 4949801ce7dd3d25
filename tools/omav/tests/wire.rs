//! The process set over the wire protocols (`deploy/sim-wire.toml`, real time, the real
//! binaries): the plant plays the flight controller over MAVLink 2 and the motion-capture
//! system over NatNet 4.1 on the loopback, and the set flies on them with every frame
//! accounted for.

mod common;
use common::*;

#[test]
fn the_set_flies_over_mavlink_and_natnet_with_no_link_error() {
    let v = json(&omav(&["up", "--manifest", "deploy/sim-wire.toml", "--duration", "8", "--json"]));
    eprintln!("wire: {}", v["wire"]);
    assert_eq!(v["collisions"], 0, "{v}");
    assert!(v["position_error_rms_m"].as_f64().unwrap() < 0.01, "{v}");
    let w = &v["wire"];
    assert_eq!(w["source"], "sim-wire");
    // 8 s: the flight controller gets the bridge's frames at 200 Hz, the IMU driver the
    // IMU at 500 Hz, the mocap driver the frames at 100 Hz.
    assert!(w["mavlink_fc"]["frames"].as_u64().unwrap() > 1000, "{w}");
    assert!(w["mavlink_imu_driver"]["frames"].as_u64().unwrap() > 3000, "{w}");
    assert!(w["natnet_client"]["frames"].as_u64().unwrap() > 600, "{w}");
    assert_eq!(w["natnet_client"]["body_found"], true);
    for link in ["mavlink_fc", "mavlink_imu_driver"] {
        for k in ["crc_errors", "framing_errors", "unknown_messages", "payload_errors", "sequence_gaps"] {
            assert_eq!(w[link][k], 0, "{link}.{k}: {w}");
        }
    }
    for k in ["gaps", "stale", "untracked", "missing_body", "errors"] {
        assert_eq!(w["natnet_client"][k], 0, "natnet.{k}: {w}");
    }
    assert_eq!(w["wire_rejections"], 0);
    // The end-to-end latency is still measured: the origin travels in the MAVLink frame.
    assert!(v["latency_e2e_us"]["samples"].as_u64().unwrap() > 1000, "{v}");
    assert_nothing_left(v["namespace"].as_str().unwrap());
    std::fs::remove_dir_all(std::path::Path::new(v["mcap"].as_str().unwrap()).parent().unwrap()).ok();
}
