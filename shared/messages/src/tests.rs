use crate::topics;
use crate::*;

/// Fills every f64 of a message with distinct values by round-tripping through CDR with a
/// patterned byte buffer is awkward; instead build a few messages by hand.
fn sample_ft() -> SensorsFt {
    SensorsFt { header: Header { seq: 7, stamp_ns: 1_000, origin_ns: 900, publish_ns: 1_100 }, force_b_n: [1.0, -2.0, 3.5], torque_b_nm: [0.1, 0.2, -0.3], saturated: 0 }
}

#[test]
fn cdr_round_trip_is_exact() {
    let m = sample_ft();
    let mut buf = Vec::new();
    m.encode_cdr(&mut buf);
    assert_eq!(SensorsFt::decode_cdr(&buf).unwrap(), m);

    let t = SimTruth { q_wb: Q_IDENTITY, penetration_m: 1e-3, collisions: 3, contact_surface: 255, ..Default::default() };
    t.encode_cdr(&mut buf);
    assert_eq!(SimTruth::decode_cdr(&buf).unwrap(), t);

    let mut h = SystemHealth::default();
    h.restarts[15] = 9;
    h.last_seen_ns[3] = u64::MAX;
    h.encode_cdr(&mut buf);
    assert_eq!(SystemHealth::decode_cdr(&buf).unwrap(), h);
}

#[test]
fn cdr_layout_matches_the_schema_by_hand() {
    // Header: 4 × uint64 = 32 bytes; then 6 float64 = 48; then uint8 = 1.
    let mut buf = Vec::new();
    sample_ft().encode_cdr(&mut buf);
    assert_eq!(buf.len(), 4 + 32 + 48 + 1);
    assert_eq!(u64::from_le_bytes(buf[4..12].try_into().unwrap()), 7);
    assert_eq!(f64::from_le_bytes(buf[36..44].try_into().unwrap()), 1.0);
}

#[test]
fn truncated_buffer_is_an_error_not_a_panic() {
    let mut buf = Vec::new();
    sample_ft().encode_cdr(&mut buf);
    for n in 0..buf.len() {
        assert!(SensorsFt::decode_cdr(&buf[..n]).is_err(), "len {n}");
    }
}

#[test]
fn schema_lists_nested_definitions_once() {
    let s = SensorsFt::ros2msg_schema();
    assert!(s.starts_with("omav_msgs/Header header\nfloat64[3] force_b_n\nfloat64[3] torque_b_nm\nuint8 saturated\n"));
    assert_eq!(s.matches("MSG: omav_msgs/Header").count(), 1);
    assert!(s.contains("uint64 stamp_ns\n"));
    assert_eq!(SensorsFt::ros_full_name(), "omav_msgs/msg/SensorsFt");
}

#[test]
fn validation_rejects_non_finite_and_names_the_field() {
    let mut m = sample_ft();
    assert_eq!(m.validate(), Ok(()));
    m.torque_b_nm[2] = f64::NAN;
    assert_eq!(m.validate(), Err(Invalid::NonFinite("torque_b_nm")));
    m.torque_b_nm[2] = 0.0;
    m.force_b_n[0] = f64::INFINITY;
    assert_eq!(m.validate(), Err(Invalid::NonFinite("force_b_n")));
    m.force_b_n[0] = 1.0e6;
    assert_eq!(m.validate(), Err(Invalid::OutOfRange("force_b_n")));
}

#[test]
fn validation_checks_quaternions_and_ranges() {
    let mut m = SensorsMocap { q_wb: Q_IDENTITY, ..Default::default() };
    assert_eq!(m.validate(), Ok(()));
    m.q_wb = [0.9, 0.0, 0.0, 0.0];
    assert_eq!(m.validate(), Err(Invalid::NotUnit("q_wb")));
    let mut a = HwActuators::default();
    assert_eq!(a.validate(), Ok(()));
    a.rotor_speed_radps[4] = -1.0;
    assert_eq!(a.validate(), Err(Invalid::OutOfRange("rotor_speed_radps")));
    let mode = SystemMode { mode: 3, ..Default::default() };
    assert_eq!(mode.validate(), Err(Invalid::OutOfRange("mode")));
    // A default reference has a zero quaternion: not valid until filled in.
    assert!(ReferenceSetpoint::default().validate().is_err());
}

#[test]
fn topics_are_unique_and_typed() {
    let all = topics::all();
    assert_eq!(all.len(), 20);
    for (i, a) in all.iter().enumerate() {
        for b in &all[i + 1..] {
            assert_ne!(a.name, b.name);
        }
        assert!(a.size_bytes > 0 && a.size_bytes % 8 == 0, "{a:?}");
    }
    let ft = topics::find("sensors/ft").unwrap();
    assert_eq!(ft.type_name, "SensorsFt");
    assert_eq!(ft.size_bytes, core::mem::size_of::<SensorsFt>());
    assert!(topics::find("sensors/nope").is_none());
}
