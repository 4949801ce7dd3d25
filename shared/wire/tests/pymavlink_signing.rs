//! Our MAVLink 2 signing against an independent implementation, pymavlink's (the reference
//! the MAVLink project generates, Python): a HIGHRES_IMU we sign, pymavlink verifies and
//! decodes; one pymavlink signs, we verify and decode; and each refuses the other's frame
//! under another key. Skipped, saying so, where pymavlink is not installed (`.ci/run`
//! installs it).
use omav_wire::mavlink::{self, FrameError, LinkStats, MavMessage, Sender, Signing, MAX_FRAME};
use std::process::Command;

const KEY: [u8; 32] = [0x5a; 32];
const OTHER: [u8; 32] = [0xa5; 32];

/// pymavlink, given a key (hex) and either `verify FRAME_HEX` or `sign`: what it made of the
/// frame, or a frame it signed. None when pymavlink is not here.
fn pymavlink(args: &[&str]) -> Option<String> {
    let code = r#"
import sys, time
from pymavlink.dialects.v20 import common as m2
key, mode = bytes.fromhex(sys.argv[1]), sys.argv[2]
mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
mav.signing.secret_key = key
mav.signing.link_id = 5
if mode == "verify":
    try:
        msgs = mav.parse_buffer(bytes.fromhex(sys.argv[3])) or []
    except m2.MAVError as e:
        print("REFUSED", e, mav.signing.goodsig_count, mav.signing.badsig_count)
        msgs = []
    for m in msgs:
        if m.get_type() == "HIGHRES_IMU":
            print("HIGHRES_IMU", m.time_usec, m.xacc, m.zgyro, m.get_srcComponent(), mav.signing.goodsig_count, mav.signing.badsig_count)
        else:
            print(m.get_type(), mav.signing.goodsig_count, mav.signing.badsig_count)
else:
    mav.signing.sign_outgoing = True
    # The standard's timestamp: 10 us units since 2015-01-01 (pymavlink starts at 1).
    mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)
    m = m2.MAVLink_highres_imu_message(123456, 0.5, -0.25, 9.75, 0.01, -0.02, 0.03, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    print(m.pack(mav).hex())
"#;
    let o = Command::new("python3").arg("-c").arg(code).args(args).output().ok()?;
    if !o.status.success() {
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("No module named 'pymavlink'"), "pymavlink failed: {err}");
        return None;
    }
    Some(String::from_utf8_lossy(&o.stdout).trim().to_string())
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|b| format!("{b:02x}")).collect()
}

fn imu() -> MavMessage {
    mavlink::imu_to_mavlink(&omav_messages::HwImu {
        header: omav_messages::Header { stamp_ns: 2_000_000, ..Default::default() },
        gyro_i_radps: [0.1, 0.2, 0.3],
        accel_i_mps2: [0.5, 0.0, 9.81],
        fc_mode: 0,
    })
}

#[test]
fn pymavlink_verifies_our_signed_frames_and_we_verify_its() {
    let mut buf = [0u8; MAX_FRAME];
    let n = Sender::new(1, 191).frame(&imu(), &mut buf, Some(&Signing::new(&KEY, 1)));
    let Some(ours) = pymavlink(&[&hex(&KEY), "verify", &hex(&buf[..n])]) else {
        eprintln!("pymavlink not installed: the independent signing check skipped");
        return;
    };
    // HIGHRES_IMU is FRD: our FLU z-gyro 0.3 is -0.3 there.
    let f: Vec<&str> = ours.split_whitespace().collect();
    assert_eq!(f[0], "HIGHRES_IMU", "pymavlink did not take our signed frame: {ours}");
    assert_eq!(f[1], "2000");
    assert!((f[2].parse::<f64>().unwrap() - 0.5).abs() < 1e-6 && (f[3].parse::<f64>().unwrap() + 0.3).abs() < 1e-6, "{ours}");
    assert_eq!((f[4], f[5], f[6]), ("191", "1", "0"), "component, good and bad signatures: {ours}");
    // Under another key pymavlink refuses it.
    let theirs = pymavlink(&[&hex(&OTHER), "verify", &hex(&buf[..n])]).unwrap();
    assert!(!theirs.starts_with("HIGHRES_IMU"), "pymavlink took a frame signed with another key: {theirs}");
    assert!(theirs.starts_with("REFUSED") && theirs.ends_with(" 0 1"), "pymavlink counts one bad signature: {theirs}");

    // pymavlink signs; we verify and decode.
    let signed_hex = pymavlink(&[&hex(&KEY), "sign"]).unwrap();
    let signed: Vec<u8> = (0..signed_hex.len()).step_by(2).map(|i| u8::from_str_radix(&signed_hex[i..i + 2], 16).unwrap()).collect();
    assert_eq!(signed[2], mavlink::IFLAG_SIGNED, "pymavlink signed it");
    let rx = Signing::new(&KEY, 0);
    let mut stats = LinkStats::default();
    let (h, m) = stats.receive(&signed, Some(&rx)).expect("we take pymavlink's signed frame");
    assert_eq!((h.system_id, h.component_id), (1, 1));
    let MavMessage::HIGHRES_IMU(d) = m else { panic!("not HIGHRES_IMU: {m:?}") };
    assert_eq!(d.time_usec, 123456);
    assert!((d.zacc - 9.75).abs() < 1e-6 && (d.zgyro - 0.03).abs() < 1e-6);
    // Under another key, or replayed, we refuse it.
    assert_eq!(LinkStats::default().receive(&signed, Some(&Signing::new(&OTHER, 0))).unwrap_err(), FrameError::BadSignature { id: 105 });
    assert_eq!(stats.receive(&signed, Some(&rx)).unwrap_err(), FrameError::BadSignature { id: 105 }, "a replay");
    assert_eq!((stats.frames, stats.bad_signatures), (1, 1));
}
