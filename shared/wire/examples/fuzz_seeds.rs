//! Writes valid frames of every message the decoders know into the fuzz corpora
//! (`fuzz/corpus/<target>/`), so the fuzzers start from the accepted paths.
//!
//! `cargo run -p omav-wire --example fuzz_seeds`

use omav_messages::{fc, Header, HwActuators, HwImu};
use omav_wire::ethercat::{self, reg, Command, FrameBuilder};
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
    let msgs = [
        mavlink::imu_to_mavlink(&imu),
        mavlink::heartbeat(fc::HOLD, true),
        mavlink::actuators_to_mavlink(&act),
        mavlink::command_long(mavlink::FcCommand::SetMode(fc::LAND), (1, 1)),
        mavlink::command_ack(mavlink::MAV_CMD_DO_SET_MODE, mavlink::MAV_RESULT_ACCEPTED),
        mavlink::companion_heartbeat(),
    ];
    // The serial line's stream: every message back to back, read 7 bytes at a time (the
    // stream target's first byte is the read size less one).
    let st = dir.join("mavlink_stream");
    std::fs::create_dir_all(&st)?;
    let mut stream = vec![6u8];
    for (i, msg) in msgs.iter().enumerate() {
        let len = s.frame(msg, &mut buf, None);
        std::fs::write(m.join(format!("seed{i}")), &buf[..len])?;
        stream.extend_from_slice(&buf[..len]);
    }
    std::fs::write(st.join("frames"), &stream)?;
    let mut v = Vec::new();
    let body = natnet::RigidBody { id: 1, position_m: [0.0, 0.0, 1.0], q_xyzw: [0.0, 0.0, 0.0, 1.0], mean_error_m: 0.001, tracking_valid: true };
    natnet::encode_frame(&mut v, 7, &[body, natnet::RigidBody { id: 2, ..body }], 1.5, 99);
    std::fs::write(n.join("frame"), &v)?;
    natnet::encode_serverinfo(&mut v, "omav-plant", 1_000_000_000, 1511, Some(std::net::Ipv4Addr::new(239, 255, 42, 99)));
    std::fs::write(n.join("serverinfo"), &v)?;
    natnet::encode_modeldef(&mut v, &[("omav", 1), ("table", 2)]);
    std::fs::write(n.join("modeldef"), &v)?;
    natnet::encode_connect(&mut v);
    std::fs::write(n.join("connect"), &v)?;
    // EtherCAT: a bring-up as a master does it (count, address, EEPROM, sync managers, PRE-OP,
    // an SDO upload, SAFE-OP, FMMU, OP, a logical read), each frame length-prefixed.
    let e = dir.join("ethercat_frames");
    std::fs::create_dir_all(&e)?;
    let a = |ado| ethercat::node(0x1000, ado);
    let mut seq: Vec<Vec<u8>> = Vec::new();
    let mut one = |c: Command, addr: u32, data: &[u8]| {
        let mut f = FrameBuilder::new();
        f.push(c, 0, addr, data);
        seq.push(f.bytes);
    };
    one(Command::Brd, 0, &[0; 2]);
    one(Command::Apwr, ethercat::node(0, reg::STATION_ADDRESS), &0x1000u16.to_le_bytes());
    one(Command::Fpwr, a(reg::EEPROM_CONTROL), &[0, 1, 8, 0, 0, 0]);
    one(Command::Fprd, a(reg::EEPROM_DATA), &[0; 8]);
    let sm = |start: u16, len: u16, ctrl: u8| {
        let mut b = [0u8; 8];
        b[0..2].copy_from_slice(&start.to_le_bytes());
        b[2..4].copy_from_slice(&len.to_le_bytes());
        b[4] = ctrl;
        b[6] = 1;
        b
    };
    let mut sms = sm(ethercat::MBX_OUT, ethercat::MBX_SIZE, 0x26).to_vec();
    sms.extend_from_slice(&sm(ethercat::MBX_IN, ethercat::MBX_SIZE, 0x22));
    one(Command::Fpwr, a(reg::SM0), &sms);
    one(Command::Fpwr, a(reg::AL_CONTROL), &[2, 0]);
    let mut mbx = vec![0u8; ethercat::MBX_SIZE as usize];
    mbx[0] = 10;
    mbx[5] = 0x13;
    mbx[7] = 0x20;
    mbx[8..12].copy_from_slice(&[0x40, 0x18, 0x10, 1]);
    one(Command::Fpwr, a(ethercat::MBX_OUT), &mbx);
    one(Command::Fprd, a(ethercat::MBX_IN), &[0; 128]);
    let mut sms = sm(ethercat::PDO_OUT, 1, 0x64).to_vec();
    sms.extend_from_slice(&sm(ethercat::PDO_IN, ethercat::TXPDO_BYTES as u16, 0x20));
    one(Command::Fpwr, a(reg::SM0 + 16), &sms);
    one(Command::Fpwr, a(reg::AL_CONTROL), &[4, 0]);
    let mut fmmu = [0u8; 16];
    fmmu[4] = ethercat::TXPDO_BYTES as u8;
    fmmu[7] = 7;
    fmmu[8..10].copy_from_slice(&ethercat::PDO_IN.to_le_bytes());
    fmmu[11] = 1;
    fmmu[12] = 1;
    one(Command::Fpwr, a(reg::FMMU0), &fmmu);
    one(Command::Fpwr, a(reg::AL_CONTROL), &[8, 0]);
    one(Command::Lrw, 0, &[0; ethercat::TXPDO_BYTES]);
    let mut all = Vec::new();
    for f in &seq {
        all.extend_from_slice(&(f.len() as u16).to_le_bytes());
        all.extend_from_slice(f);
    }
    std::fs::write(e.join("bring-up"), &all)?;
    println!("seeds in {}", dir.display());
    Ok(())
}
