//! Every frame this stack puts on the flight controller's line, read by an independent MAVLink
//! implementation: pymavlink's code generator (mavgen, the MAVLink project's own) turns our
//! dialect XML into a Python parser, which reads a byte stream of every message both ends
//! send (the flight controller's HIGHRES_IMU, HEARTBEAT and COMMAND_ACK; the companion's
//! setpoint, arming and mode commands and heartbeat) with every checksum good and every
//! field as we wrote it. The standard messages are read by pymavlink's own common dialect
//! too: they are the standard's, not look-alikes. Skipped, saying so, where pymavlink is not
//! installed (`.ci/run` installs it).
use omav_messages::{fc, Header, HwActuators, HwImu};
use omav_wire::mavlink::{self, FcCommand, Sender, MAX_FRAME};
use std::process::Command;

/// What pymavlink made of `stream` (hex): one line per message (its type and fields), then
/// the frames it could not read. None when pymavlink is not here.
fn pymavlink(stream: &str, dialect: &str) -> Option<String> {
    let dir = std::env::temp_dir().join(format!("omav-mavgen-{}-{dialect}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let xml = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("mavlink/omav.xml");
    let code = r#"
import sys, importlib, importlib.util, contextlib
stream, dialect, xml, out = bytes.fromhex(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4]
if dialect == "omav":
    from pymavlink.generator import mavgen
    opts = mavgen.Opts(out + "/omav.py", wire_protocol="2.0", language="Python3", validate=True)
    with contextlib.redirect_stdout(sys.stderr):  # its progress lines
        assert mavgen.mavgen(opts, [xml]), "mavgen failed"
    spec = importlib.util.spec_from_file_location("omav", out + "/omav.py")
    m2 = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(m2)
else:
    from pymavlink.dialects.v20 import common as m2
mav = m2.MAVLink(None)
mav.robust_parsing = True
for m in mav.parse_buffer(stream) or []:
    t = m.get_type()
    if t == "BAD_DATA":
        print("BAD_DATA", m.reason)
        continue
    fields = " ".join(f"{k}={getattr(m, k)}" for k in m.get_fieldnames())
    print(t, m.get_srcSystem(), m.get_srcComponent(), m.get_crc() is not None, fields)
print("ERRORS", mav.total_receive_errors)
"#;
    let o = Command::new("python3").arg("-c").arg(code).arg(stream).arg(dialect).arg(&xml).arg(&dir).output().ok()?;
    std::fs::remove_dir_all(&dir).ok();
    if !o.status.success() {
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("No module named 'pymavlink'"), "pymavlink failed: {err}");
        return None;
    }
    Some(String::from_utf8_lossy(&o.stdout).trim().to_string())
}

/// The line's traffic both ways, as our endpoints frame it.
fn stream() -> String {
    let (mut fc_end, mut bridge, mut buf) = (Sender::new(1, 1), Sender::new(1, 192), [0u8; MAX_FRAME]);
    let imu = HwImu { header: Header { stamp_ns: 2_000_000, ..Default::default() }, gyro_i_radps: [0.1, 0.2, 0.3], accel_i_mps2: [0.5, 0.0, 9.81], fc_mode: 0 };
    let act = HwActuators {
        header: Header { stamp_ns: 3_000_000, origin_ns: 2_500_000, ..Default::default() },
        rotor_speed_radps: [400.0; 12],
        tilt_rad: [0.25; 6],
        hold_offset_w_m: [0.0, 0.0, 0.05],
        armed: 1,
        fc_mode: fc::HOLD,
    };
    let mut out = String::new();
    let mut put = |s: &mut Sender, m: &mavlink::MavMessage| {
        let n = s.frame(m, &mut buf, None);
        out.extend(buf[..n].iter().map(|b| format!("{b:02x}")));
    };
    put(&mut fc_end, &mavlink::imu_to_mavlink(&imu));
    put(&mut fc_end, &mavlink::heartbeat(fc::HOLD, true));
    put(&mut bridge, &mavlink::companion_heartbeat());
    put(&mut bridge, &mavlink::actuators_to_mavlink(&act));
    put(&mut bridge, &mavlink::command_long(FcCommand::Arm(true), (1, 1)));
    put(&mut bridge, &mavlink::command_long(FcCommand::SetMode(fc::HOLD), (1, 1)));
    put(&mut fc_end, &mavlink::command_ack(mavlink::MAV_CMD_DO_SET_MODE, mavlink::MAV_RESULT_ACCEPTED));
    out
}

#[test]
fn pymavlink_given_our_dialect_xml_reads_every_frame_on_the_line() {
    let Some(got) = pymavlink(&stream(), "omav") else {
        eprintln!("SKIPPED: pymavlink is not installed (pip install pymavlink)");
        return;
    };
    eprintln!("{got}");
    let lines: Vec<&str> = got.lines().collect();
    let types: Vec<&str> = lines.iter().map(|l| l.split(' ').next().unwrap()).collect();
    assert_eq!(types, ["HIGHRES_IMU", "HEARTBEAT", "HEARTBEAT", "OMAV_ACTUATOR_SETPOINT", "COMMAND_LONG", "COMMAND_LONG", "COMMAND_ACK", "ERRORS"], "{got}");
    assert_eq!(*lines.last().unwrap(), "ERRORS 0", "{got}");
    let has = |i: usize, s: &str| assert!(lines[i].contains(s), "line {i} lacks `{s}`: {}", lines[i]);
    // HIGHRES_IMU in FRD: y and z change sign at the boundary.
    has(0, "1 1 True");
    has(0, "time_usec=2000 xacc=0.5");
    has(0, "zacc=-9.81");
    has(1, "custom_mode=1");
    has(2, "1 192 True");
    has(2, "type=18");
    has(3, "time_usec=3000 origin_usec=2500");
    has(3, "armed=1 fc_mode=1");
    has(4, "target_system=1 target_component=1 command=400 confirmation=0 param1=1.0");
    has(5, "command=176");
    has(5, "param1=1.0 param2=1.0");
    has(6, "command=176 result=0");
}

#[test]
fn the_standard_messages_on_the_line_are_read_by_pymavlinks_common_dialect() {
    let Some(got) = pymavlink(&stream(), "common") else {
        eprintln!("SKIPPED: pymavlink is not installed (pip install pymavlink)");
        return;
    };
    eprintln!("{got}");
    let read: Vec<&str> = got.lines().map(|l| l.split(' ').next().unwrap()).filter(|t| *t != "BAD_DATA" && *t != "ERRORS" && !t.starts_with("UNKNOWN_")).collect();
    // Everything but this project's setpoint, which common.xml does not define (pymavlink
    // passes it on as UNKNOWN_59100 with its bytes).
    assert_eq!(read, ["HIGHRES_IMU", "HEARTBEAT", "HEARTBEAT", "COMMAND_LONG", "COMMAND_LONG", "COMMAND_ACK"], "{got}");
    assert!(got.contains("COMMAND_ACK 1 1 True command=176 result=0"), "{got}");
}
