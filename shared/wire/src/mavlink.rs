//! MAVLink 2 between the companion computer and the flight controller: one frame per
//! datagram on UDP (as PX4 and ArduPilot SITL use it), or frames found in a serial line's
//! byte stream by [`stream::StreamDeframer`] and fed to the same decoder frame by frame.
//!
//! The dialect is generated from `mavlink/omav.xml` by `build.rs`. HEARTBEAT, HIGHRES_IMU,
//! COMMAND_LONG and COMMAND_ACK are wire-identical to the standard ones (same ids, fields and
//! CRC_EXTRA): arming and modes are the standard commands (MAV_CMD_COMPONENT_ARM_DISARM,
//! MAV_CMD_DO_SET_MODE with the custom mode), answered by COMMAND_ACK; the bridge's
//! OMAV_ACTUATOR_SETPOINT is this project's.
//!
//! Frames: HIGHRES_IMU is in the NED body frame (FRD); the stack's body frame is FLU (x
//! forward between arms 5 and 0, z up, docs/conventions.md), so y and z change sign at this
//! boundary and nowhere else.
//!
//! [`decode`] checks what mavlink-core's stream reader would skip silently (a bad checksum
//! is dropped there and the next frame read): here every bad frame is an error with its
//! reason, which [`LinkStats`] counts, and sequence gaps are counted per link.
//!
//! Signing: a link with a [`Signing`] key signs every frame it sends and takes only frames
//! signed with that key, in timestamp order per stream (MAVLink 2 message signing, the
//! standard's own, as mavlink-core implements it: SHA-256 over the key, the frame and its
//! link id and timestamp, the first 48 bits). Unsigned frames, wrong signatures and replays
//! are refused and counted.

include!(concat!(env!("OUT_DIR"), "/mod.rs"));

#[path = "mavlink_stream.rs"]
pub mod stream;

pub use mavlink_core::MavHeader;
pub use omav::MavMessage;
use omav::{COMMAND_ACK_DATA, COMMAND_LONG_DATA, HEARTBEAT_DATA, HIGHRES_IMU_DATA, OMAV_ACTUATOR_SETPOINT_DATA};
use omav_messages::{fc, Header, HwActuators, HwImu, N_ROTORS, N_TILTS};

/// A signature's bytes after the checksum: link id (1), timestamp (6), signature (6).
pub const SIGNATURE_LEN: usize = 13;
/// Header (10 bytes) + the largest payload (255) + checksum (2) + signature: the longest
/// MAVLink 2 frame this stack sends or takes.
pub const MAX_FRAME: usize = 10 + 255 + 2 + SIGNATURE_LEN;
/// The incompatibility flag of a signed frame.
pub const IFLAG_SIGNED: u8 = 0x01;
/// Start of a MAVLink 2 frame.
pub const STX_V2: u8 = 0xFD;
/// HEARTBEAT.type: MAV_TYPE_GENERIC_MULTIROTOR (flight controller) and MAV_TYPE_ONBOARD_CONTROLLER
/// (companion), from minimal.xml.
pub const MAV_TYPE_MULTIROTOR: u8 = 13;
pub const MAV_TYPE_ONBOARD_CONTROLLER: u8 = 18;
/// HEARTBEAT.autopilot: MAV_AUTOPILOT_GENERIC.
pub const MAV_AUTOPILOT_GENERIC: u8 = 0;
/// HEARTBEAT.base_mode bit: MAV_MODE_FLAG_SAFETY_ARMED.
pub const MAV_MODE_FLAG_SAFETY_ARMED: u8 = 128;
/// HEARTBEAT.system_status: MAV_STATE_ACTIVE.
pub const MAV_STATE_ACTIVE: u8 = 4;

/// Why a datagram is not a frame of this dialect.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FrameError {
    /// Shorter than a header and checksum, or than its header's payload length says.
    Truncated { len: usize },
    /// Longer than its header says: a datagram holds exactly one frame.
    Trailing { len: usize, frame: usize },
    /// Not a MAVLink 2 start byte (MAVLink 1, or noise).
    NotV2(u8),
    /// Incompatibility flags this link does not use (a signed frame on a link without a
    /// key, a 32-bit system id).
    IncompatFlags(u8),
    /// Unsigned, on a link that takes signed frames only.
    Unsigned { id: u32 },
    /// Signed, but not with this link's key, or replayed (its timestamp not newer than the
    /// last of its stream, or a new stream's more than a minute old).
    BadSignature { id: u32 },
    /// A message id the dialect does not define.
    UnknownMessage(u32),
    /// The checksum does not match.
    Crc { id: u32 },
    /// The payload does not decode as the message (an enum value out of range, say).
    Payload { id: u32 },
}

impl std::fmt::Display for FrameError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FrameError::Truncated { len } => write!(f, "truncated frame ({len} bytes)"),
            FrameError::Trailing { len, frame } => write!(f, "{len} bytes for a {frame}-byte frame"),
            FrameError::NotV2(b) => write!(f, "start byte {b:#04x}, not MAVLink 2's 0xfd"),
            FrameError::IncompatFlags(b) => write!(f, "incompatibility flags {b:#04x} (not used on this link)"),
            FrameError::Unsigned { id } => write!(f, "unsigned frame (message {id}) on a signed link"),
            FrameError::BadSignature { id } => write!(f, "bad signature or replayed timestamp (message {id})"),
            FrameError::UnknownMessage(id) => write!(f, "message id {id} is not in the OMAV dialect"),
            FrameError::Crc { id } => write!(f, "checksum mismatch (message {id})"),
            FrameError::Payload { id } => write!(f, "payload of message {id} does not decode"),
        }
    }
}

impl std::error::Error for FrameError {}

/// A link's MAVLink 2 signing: its 32-byte secret key and link id, and the timestamps seen
/// per stream (mavlink-core's `SigningData`). Every frame sent is signed; only frames signed
/// with the key are taken.
pub struct Signing {
    data: mavlink_core::SigningData,
}

impl Signing {
    pub fn new(key: &[u8; 32], link_id: u8) -> Self {
        Self { data: mavlink_core::SigningData::from_config(mavlink_core::SigningConfig::new(*key, link_id, true, false)) }
    }
}

impl std::fmt::Debug for Signing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never the key.
        f.write_str("Signing { .. }")
    }
}

/// Encodes one frame into `out` (signed when `signing` is given); returns its length.
pub fn encode(header: MavHeader, msg: &MavMessage, out: &mut [u8; MAX_FRAME], signing: Option<&Signing>) -> usize {
    let mut raw = mavlink_core::MAVLinkV2MessageRaw::new();
    match signing {
        Some(s) => {
            raw.serialize_message_for_signing(header, msg);
            s.data.sign_message(&mut raw);
        }
        None => raw.serialize_message(header, msg),
    }
    let b = raw.raw_bytes();
    out[..b.len()].copy_from_slice(b);
    b.len()
}

/// Decodes one datagram holding one frame; with `signing`, only a frame signed with its key
/// (checked after the checksum, so that noise is counted as noise).
pub fn decode(bytes: &[u8], signing: Option<&Signing>) -> Result<(MavHeader, MavMessage), FrameError> {
    use mavlink_core::{Message, MessageData};
    let len = bytes.len();
    if len < 12 {
        return Err(FrameError::Truncated { len });
    }
    if bytes[0] != STX_V2 {
        return Err(FrameError::NotV2(bytes[0]));
    }
    let signed = match (bytes[2], signing) {
        (0, _) => false,
        (IFLAG_SIGNED, Some(_)) => true,
        (flags, _) => return Err(FrameError::IncompatFlags(flags)),
    };
    let frame = 10 + bytes[1] as usize + 2 + if signed { SIGNATURE_LEN } else { 0 };
    if len < frame {
        return Err(FrameError::Truncated { len });
    }
    if len > frame {
        return Err(FrameError::Trailing { len, frame });
    }
    let id = u32::from_le_bytes([bytes[7], bytes[8], bytes[9], 0]);
    if ![HEARTBEAT_DATA::ID, HIGHRES_IMU_DATA::ID, COMMAND_LONG_DATA::ID, COMMAND_ACK_DATA::ID, OMAV_ACTUATOR_SETPOINT_DATA::ID].contains(&id) {
        return Err(FrameError::UnknownMessage(id));
    }
    let mut buf = [0u8; mavlink_core::consts::MAX_FRAME_SIZE];
    buf[..len].copy_from_slice(bytes);
    let raw = mavlink_core::MAVLinkV2MessageRaw::from_bytes_unparsed(buf);
    if !raw.has_valid_crc::<MavMessage>() {
        return Err(FrameError::Crc { id });
    }
    if let Some(s) = signing {
        if !signed {
            return Err(FrameError::Unsigned { id });
        }
        if !s.data.verify_signature(&raw) {
            return Err(FrameError::BadSignature { id });
        }
    }
    let header = MavHeader { system_id: raw.system_id(), component_id: raw.component_id(), sequence: raw.sequence() };
    let msg = MavMessage::parse(mavlink_core::MavlinkVersion::V2, id, raw.payload()).map_err(|_| FrameError::Payload { id })?;
    Ok((header, msg))
}

/// The X.25 checksum of a frame's bytes after the start byte (header and payload), with the
/// message's CRC_EXTRA: what a sender appends (the fuzz harness frames arbitrary payloads).
pub fn frame_crc(header_and_payload: &[u8], id: u32) -> u16 {
    use mavlink_core::Message;
    mavlink_core::calculate_crc(header_and_payload, MavMessage::extra_crc(id))
}

/// One link's counters: what arrived, what was refused and why, and the sequence gaps (per
/// sending component: each keeps its own sequence).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LinkStats {
    pub frames: u64,
    pub crc_errors: u64,
    /// Truncated, trailing bytes, not MAVLink 2, unused incompatibility flags.
    pub framing_errors: u64,
    /// On a signed link: frames without a signature, and frames with a wrong signature or a
    /// replayed timestamp.
    pub unsigned: u64,
    pub bad_signatures: u64,
    pub unknown_messages: u64,
    pub payload_errors: u64,
    /// Times a frame's sequence number was not the previous one + 1, and the frames that
    /// were missing (sequence numbers wrap at 256, so a gap of more than 255 reads short).
    pub sequence_gaps: u64,
    pub frames_lost: u64,
    /// The last sequence number seen from each component id.
    last_seq: [Option<u8>; 256],
}

impl Default for LinkStats {
    fn default() -> Self {
        Self { frames: 0, crc_errors: 0, framing_errors: 0, unsigned: 0, bad_signatures: 0, unknown_messages: 0, payload_errors: 0, sequence_gaps: 0, frames_lost: 0, last_seq: [None; 256] }
    }
}

impl LinkStats {
    /// Decodes a datagram (signed with `signing`'s key when given) and counts what it was.
    pub fn receive(&mut self, bytes: &[u8], signing: Option<&Signing>) -> Result<(MavHeader, MavMessage), FrameError> {
        match decode(bytes, signing) {
            Ok((h, m)) => {
                self.frames += 1;
                let last = &mut self.last_seq[h.component_id as usize];
                if let Some(prev) = *last {
                    let expected = prev.wrapping_add(1);
                    if h.sequence != expected {
                        self.sequence_gaps += 1;
                        self.frames_lost += h.sequence.wrapping_sub(expected) as u64;
                    }
                }
                *last = Some(h.sequence);
                Ok((h, m))
            }
            Err(e) => {
                match e {
                    FrameError::Crc { .. } => self.crc_errors += 1,
                    FrameError::UnknownMessage(_) => self.unknown_messages += 1,
                    FrameError::Payload { .. } => self.payload_errors += 1,
                    FrameError::Unsigned { .. } => self.unsigned += 1,
                    FrameError::BadSignature { .. } => self.bad_signatures += 1,
                    _ => self.framing_errors += 1,
                }
                Err(e)
            }
        }
    }

    pub fn errors(&self) -> u64 {
        self.crc_errors + self.framing_errors + self.unknown_messages + self.payload_errors + self.unsigned + self.bad_signatures
    }
}

/// A sender's sequence counter (+1 per frame, wrapping).
#[derive(Debug, Clone, Copy)]
pub struct Sender {
    pub system_id: u32,
    pub component_id: u8,
    seq: u8,
}

impl Sender {
    pub fn new(system_id: u32, component_id: u8) -> Self {
        Self { system_id, component_id, seq: 0 }
    }

    /// Encodes `msg` with the next sequence number (signed when `signing` is given).
    pub fn frame(&mut self, msg: &MavMessage, out: &mut [u8; MAX_FRAME], signing: Option<&Signing>) -> usize {
        let h = MavHeader { system_id: self.system_id, component_id: self.component_id, sequence: self.seq };
        self.seq = self.seq.wrapping_add(1);
        encode(h, msg, out, signing)
    }
}

/// FLU (the stack's body axes) ↔ FRD (MAVLink's NED body frame).
fn flu_frd(v: &[f64; 3]) -> [f32; 3] {
    [v[0] as f32, -v[1] as f32, -v[2] as f32]
}
fn frd_flu(x: f32, y: f32, z: f32) -> [f64; 3] {
    [x as f64, -(y as f64), -(z as f64)]
}

/// The flight controller's IMU sample as HIGHRES_IMU (`stamp_ns` becomes `time_usec`).
pub fn imu_to_mavlink(m: &HwImu) -> MavMessage {
    let a = flu_frd(&m.accel_i_mps2);
    let g = flu_frd(&m.gyro_i_radps);
    MavMessage::HIGHRES_IMU(HIGHRES_IMU_DATA {
        time_usec: m.header.stamp_ns / 1000,
        xacc: a[0],
        yacc: a[1],
        zacc: a[2],
        xgyro: g[0],
        ygyro: g[1],
        zgyro: g[2],
        // Accelerometer and gyro updated (HIGHRES_IMU_UPDATED_FLAGS bits 0-5).
        fields_updated: 0b11_1111,
        ..Default::default()
    })
}

/// HIGHRES_IMU back to the `hw/imu` frame the IMU driver converts (`fc_mode` from the newest
/// heartbeat); None for any other message. The stamp keeps microsecond resolution.
pub fn imu_from_mavlink(msg: &MavMessage, fc_mode: u8) -> Option<HwImu> {
    let MavMessage::HIGHRES_IMU(d) = msg else { return None };
    Some(HwImu {
        header: Header { seq: 0, stamp_ns: d.time_usec * 1000, origin_ns: 0, publish_ns: 0 },
        gyro_i_radps: frd_flu(d.xgyro, d.ygyro, d.zgyro),
        accel_i_mps2: frd_flu(d.xacc, d.yacc, d.zacc),
        fc_mode,
    })
}

/// The flight controller's heartbeat: its mode in `custom_mode`, armed in `base_mode`.
pub fn heartbeat(fc_mode: u8, armed: bool) -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        mavtype: MAV_TYPE_MULTIROTOR,
        autopilot: MAV_AUTOPILOT_GENERIC,
        base_mode: if armed { MAV_MODE_FLAG_SAFETY_ARMED } else { 0 },
        custom_mode: fc_mode as u32,
        system_status: MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// A heartbeat's flight-controller mode, if it carries a valid one.
pub fn fc_mode_of(msg: &MavMessage) -> Option<u8> {
    let MavMessage::HEARTBEAT(h) = msg else { return None };
    (h.custom_mode <= fc::LAND as u32).then_some(h.custom_mode as u8)
}

/// The bridge's frame as OMAV_ACTUATOR_SETPOINT.
pub fn actuators_to_mavlink(a: &HwActuators) -> MavMessage {
    let mut d = OMAV_ACTUATOR_SETPOINT_DATA { time_usec: a.header.stamp_ns / 1000, origin_usec: a.header.origin_ns / 1000, armed: a.armed, ..Default::default() };
    for i in 0..N_ROTORS {
        d.rotor_speed[i] = a.rotor_speed_radps[i] as f32;
    }
    for i in 0..N_TILTS {
        d.tilt[i] = a.tilt_rad[i] as f32;
    }
    for i in 0..3 {
        d.hold_offset[i] = a.hold_offset_w_m[i] as f32;
    }
    d.fc_mode = match a.fc_mode {
        fc::HOLD => omav::OmavFcMode::OMAV_FC_MODE_HOLD,
        fc::LAND => omav::OmavFcMode::OMAV_FC_MODE_LAND,
        _ => omav::OmavFcMode::OMAV_FC_MODE_OFFBOARD,
    };
    MavMessage::OMAV_ACTUATOR_SETPOINT(d)
}

/// OMAV_ACTUATOR_SETPOINT back to the `hw/actuators` frame the flight controller applies;
/// None for any other message. (The origin keeps microsecond resolution.)
pub fn actuators_from_mavlink(msg: &MavMessage) -> Option<HwActuators> {
    let MavMessage::OMAV_ACTUATOR_SETPOINT(d) = msg else { return None };
    let mut a = HwActuators { header: Header { seq: 0, stamp_ns: d.time_usec * 1000, origin_ns: d.origin_usec * 1000, publish_ns: 0 }, armed: d.armed, ..Default::default() };
    for i in 0..N_ROTORS {
        a.rotor_speed_radps[i] = d.rotor_speed[i] as f64;
    }
    for i in 0..N_TILTS {
        a.tilt_rad[i] = d.tilt[i] as f64;
    }
    for i in 0..3 {
        a.hold_offset_w_m[i] = d.hold_offset[i] as f64;
    }
    a.fc_mode = match d.fc_mode {
        omav::OmavFcMode::OMAV_FC_MODE_HOLD => fc::HOLD,
        omav::OmavFcMode::OMAV_FC_MODE_LAND => fc::LAND,
        _ => fc::OFFBOARD,
    };
    Some(a)
}

/// MAV_CMD_COMPONENT_ARM_DISARM and MAV_CMD_DO_SET_MODE (common.xml's MAV_CMD).
pub const MAV_CMD_COMPONENT_ARM_DISARM: u16 = 400;
pub const MAV_CMD_DO_SET_MODE: u16 = 176;
/// MAV_MODE_FLAG_CUSTOM_MODE_ENABLED: DO_SET_MODE's param1 when param2 is a custom mode.
pub const MAV_MODE_FLAG_CUSTOM_MODE_ENABLED: u8 = 1;
/// MAV_RESULT values of COMMAND_ACK.
pub const MAV_RESULT_ACCEPTED: u8 = 0;
pub const MAV_RESULT_DENIED: u8 = 2;
pub const MAV_RESULT_UNSUPPORTED: u8 = 3;

/// What the bridge asks of the flight controller, as the standard commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FcCommand {
    Arm(bool),
    /// An OMAV_FC_MODE (OFFBOARD, HOLD, LAND); the hold offset travels in the setpoint.
    SetMode(u8),
}

/// The COMMAND_LONG of a command, addressed to the flight controller (`target`: its system
/// and component).
pub fn command_long(c: FcCommand, target: (u8, u8)) -> MavMessage {
    let (command, param1, param2) = match c {
        FcCommand::Arm(on) => (MAV_CMD_COMPONENT_ARM_DISARM, if on { 1.0 } else { 0.0 }, 0.0),
        FcCommand::SetMode(mode) => (MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED as f32, mode as f32),
    };
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        target_system: target.0,
        target_component: target.1,
        command,
        confirmation: 0,
        param1,
        param2,
        param3: 0.0,
        param4: 0.0,
        param5: 0.0,
        param6: 0.0,
        param7: 0.0,
    })
}

/// The commands a change from `was` (armed, mode) to `now` asks for, in order: arming first,
/// then the mode (at most two).
pub fn commands_for(was: (u8, u8), now: (u8, u8)) -> impl Iterator<Item = FcCommand> {
    let arm = (was.0 != now.0).then_some(FcCommand::Arm(now.0 == 1));
    let mode = (was.1 != now.1).then_some(FcCommand::SetMode(now.1));
    arm.into_iter().chain(mode)
}

/// The command a COMMAND_LONG carries, if this flight controller knows it: None for any other
/// message; Err(command id) for a command it does not support (answered UNSUPPORTED).
pub fn fc_command_of(msg: &MavMessage) -> Option<Result<FcCommand, u16>> {
    let MavMessage::COMMAND_LONG(d) = msg else { return None };
    let id = d.command;
    Some(match id {
        MAV_CMD_COMPONENT_ARM_DISARM => Ok(FcCommand::Arm(d.param1 >= 0.5)),
        MAV_CMD_DO_SET_MODE if d.param1 as u8 & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED != 0 && d.param2.is_finite() && (0.0..=fc::LAND as f32).contains(&d.param2) && d.param2.fract() == 0.0 => {
            Ok(FcCommand::SetMode(d.param2 as u8))
        }
        other => Err(other),
    })
}

/// The COMMAND_ACK of a command (its MAV_RESULT).
pub fn command_ack(command: u16, result: u8) -> MavMessage {
    MavMessage::COMMAND_ACK(COMMAND_ACK_DATA { command, result })
}

/// The companion's heartbeat (an onboard computer, armed or not).
pub fn companion_heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA { mavtype: MAV_TYPE_ONBOARD_CONTROLLER, autopilot: 8, base_mode: 0, custom_mode: 0, system_status: MAV_STATE_ACTIVE, mavlink_version: 3 })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn imu() -> HwImu {
        HwImu { header: Header { seq: 3, stamp_ns: 1_234_567_000, origin_ns: 0, publish_ns: 0 }, gyro_i_radps: [0.1, -0.2, 0.3], accel_i_mps2: [0.5, 0.25, 9.81], fc_mode: fc::OFFBOARD }
    }

    #[test]
    fn highres_imu_round_trips_through_frd_and_back() {
        let mut s = Sender::new(1, 1);
        let mut buf = [0u8; MAX_FRAME];
        let n = s.frame(&imu_to_mavlink(&imu()), &mut buf, None);
        let (h, m) = decode(&buf[..n], None).unwrap();
        assert_eq!((h.system_id, h.component_id, h.sequence), (1, 1, 0));
        let back = imu_from_mavlink(&m, fc::HOLD).unwrap();
        assert_eq!(back.header.stamp_ns, 1_234_567_000);
        for i in 0..3 {
            assert!((back.gyro_i_radps[i] - imu().gyro_i_radps[i]).abs() < 1e-6);
            assert!((back.accel_i_mps2[i] - imu().accel_i_mps2[i]).abs() < 1e-5);
        }
        assert_eq!(back.fc_mode, fc::HOLD);
        // On the wire it is FRD: z (up in FLU) is down.
        let MavMessage::HIGHRES_IMU(d) = m else { panic!() };
        assert!((d.zacc + 9.81).abs() < 1e-5 && (d.yacc + 0.25).abs() < 1e-6);
    }

    #[test]
    fn the_standard_messages_keep_their_ids_and_crc_extra() {
        use mavlink_core::Message;
        // CRC_EXTRA of HEARTBEAT and HIGHRES_IMU in the MAVLink standard (minimal.xml, common.xml).
        assert_eq!(MavMessage::extra_crc(0), 50);
        assert_eq!(MavMessage::extra_crc(105), 93);
        // COMMAND_LONG and COMMAND_ACK (common.xml).
        assert_eq!(MavMessage::extra_crc(76), 152);
        assert_eq!(MavMessage::extra_crc(77), 143);
    }

    #[test]
    fn actuator_setpoint_round_trips() {
        let mut a = HwActuators {
            header: Header { seq: 1, stamp_ns: 5_000_000_000, origin_ns: 4_999_700_000, publish_ns: 0 },
            armed: 1,
            fc_mode: fc::HOLD,
            hold_offset_w_m: [0.0, 0.0, 0.05],
            ..Default::default()
        };
        for i in 0..N_ROTORS {
            a.rotor_speed_radps[i] = 500.0 + i as f64;
        }
        a.tilt_rad[2] = -0.7;
        let mut buf = [0u8; MAX_FRAME];
        let n = Sender::new(2, 191).frame(&actuators_to_mavlink(&a), &mut buf, None);
        let (_, m) = decode(&buf[..n], None).unwrap();
        let b = actuators_from_mavlink(&m).unwrap();
        assert_eq!((b.armed, b.fc_mode, b.header.stamp_ns, b.header.origin_ns), (1, fc::HOLD, 5_000_000_000, 4_999_700_000));
        assert_eq!(b.rotor_speed_radps[11], 511.0);
        assert!((b.tilt_rad[2] + 0.7).abs() < 1e-6 && (b.hold_offset_w_m[2] - 0.05).abs() < 1e-7);
        assert_eq!(fc_mode_of(&heartbeat(fc::LAND, true)), Some(fc::LAND));
    }

    #[test]
    fn arming_and_modes_are_the_standard_commands_and_round_trip() {
        let mut buf = [0u8; MAX_FRAME];
        // Disarmed OFFBOARD → armed HOLD: arm first, then the mode.
        let cmds: Vec<FcCommand> = commands_for((0, fc::OFFBOARD), (1, fc::HOLD)).collect();
        assert_eq!(cmds, [FcCommand::Arm(true), FcCommand::SetMode(fc::HOLD)]);
        assert_eq!(commands_for((1, fc::HOLD), (1, fc::HOLD)).count(), 0, "nothing changed, nothing asked");
        for c in [FcCommand::Arm(true), FcCommand::Arm(false), FcCommand::SetMode(fc::OFFBOARD), FcCommand::SetMode(fc::HOLD), FcCommand::SetMode(fc::LAND)] {
            let n = Sender::new(1, 192).frame(&command_long(c, (1, 1)), &mut buf, None);
            let (_, m) = decode(&buf[..n], None).unwrap();
            let MavMessage::COMMAND_LONG(d) = &m else { panic!("{m:?}") };
            assert_eq!((d.target_system, d.target_component), (1, 1));
            assert_eq!(d.command, if matches!(c, FcCommand::Arm(_)) { MAV_CMD_COMPONENT_ARM_DISARM } else { MAV_CMD_DO_SET_MODE });
            assert_eq!(fc_command_of(&m), Some(Ok(c)));
        }
        // A command this flight controller does not know, a mode it does not have, a
        // non-custom DO_SET_MODE: unsupported, with the id.
        let mut other = command_long(FcCommand::SetMode(fc::HOLD), (1, 1));
        if let MavMessage::COMMAND_LONG(d) = &mut other {
            d.param2 = 7.0;
        }
        assert_eq!(fc_command_of(&other), Some(Err(MAV_CMD_DO_SET_MODE)));
        if let MavMessage::COMMAND_LONG(d) = &mut other {
            d.command = 21; // MAV_CMD_NAV_LAND
        }
        assert_eq!(fc_command_of(&other), Some(Err(21)));
        assert_eq!(fc_command_of(&heartbeat(0, true)), None);
        let n = Sender::new(1, 1).frame(&command_ack(MAV_CMD_DO_SET_MODE, MAV_RESULT_ACCEPTED), &mut buf, None);
        assert!(matches!(decode(&buf[..n], None).unwrap().1, MavMessage::COMMAND_ACK(a) if a.command == MAV_CMD_DO_SET_MODE && a.result == MAV_RESULT_ACCEPTED));
    }

    #[test]
    fn every_corruption_is_an_error_with_its_reason_and_counted() {
        let mut s = Sender::new(1, 1);
        let mut buf = [0u8; MAX_FRAME];
        let n = s.frame(&imu_to_mavlink(&imu()), &mut buf, None);
        let good = buf[..n].to_vec();
        let mut stats = LinkStats::default();
        let mut flip = good.clone();
        flip[20] ^= 0x40;
        assert_eq!(stats.receive(&flip, None).unwrap_err(), FrameError::Crc { id: 105 });
        assert!(matches!(stats.receive(&good[..n - 3], None).unwrap_err(), FrameError::Truncated { .. }));
        let mut long = good.clone();
        long.push(0);
        assert!(matches!(stats.receive(&long, None).unwrap_err(), FrameError::Trailing { .. }));
        let mut v1 = good.clone();
        v1[0] = 0xFE;
        assert_eq!(stats.receive(&v1, None).unwrap_err(), FrameError::NotV2(0xFE));
        let mut signed = good.clone();
        signed[2] = 1;
        assert_eq!(stats.receive(&signed, None).unwrap_err(), FrameError::IncompatFlags(1));
        let mut unknown = good.clone();
        unknown[7] = 0x22;
        unknown[8] = 0x22;
        assert!(matches!(stats.receive(&unknown, None).unwrap_err(), FrameError::UnknownMessage(_)));
        assert_eq!((stats.crc_errors, stats.framing_errors, stats.unknown_messages, stats.frames), (1, 4, 1, 0));
        // Sequence: 0 (good), then 1, then 4: one gap, two frames lost.
        stats.receive(&good, None).unwrap();
        for seq in [1u8, 4] {
            let n = Sender { system_id: 1, component_id: 1, seq }.frame(&imu_to_mavlink(&imu()), &mut buf, None);
            stats.receive(&buf[..n], None).unwrap();
        }
        assert_eq!((stats.frames, stats.sequence_gaps, stats.frames_lost), (3, 1, 2));
        assert_eq!(stats.errors(), 6);
        // Another component keeps its own sequence: no gap.
        let n = Sender::new(1, 192).frame(&imu_to_mavlink(&imu()), &mut buf, None);
        stats.receive(&buf[..n], None).unwrap();
        assert_eq!(stats.sequence_gaps, 1);
    }

    #[test]
    fn a_signed_link_takes_only_its_keys_frames_in_order() {
        let key = [7u8; 32];
        let tx = Signing::new(&key, 3);
        let rx = Signing::new(&key, 0);
        let mut s = Sender::new(1, 1);
        let mut buf = [0u8; MAX_FRAME];
        let n = s.frame(&imu_to_mavlink(&imu()), &mut buf, Some(&tx));
        assert_eq!(buf[2], IFLAG_SIGNED);
        assert_eq!(buf[10 + buf[1] as usize + 2], 3, "the link id follows the checksum");
        let good = buf[..n].to_vec();
        let mut stats = LinkStats::default();
        stats.receive(&good, Some(&rx)).unwrap();
        // The same frame again: a replay (its timestamp is not newer than its stream's last).
        assert_eq!(stats.receive(&good, Some(&rx)).unwrap_err(), FrameError::BadSignature { id: 105 });
        // Another key's frame, and one whose signature was altered.
        let n = s.frame(&imu_to_mavlink(&imu()), &mut buf, Some(&Signing::new(&[8u8; 32], 3)));
        assert_eq!(stats.receive(&buf[..n], Some(&rx)).unwrap_err(), FrameError::BadSignature { id: 105 });
        let n = s.frame(&imu_to_mavlink(&imu()), &mut buf, Some(&tx));
        buf[n - 1] ^= 1;
        assert_eq!(stats.receive(&buf[..n], Some(&rx)).unwrap_err(), FrameError::BadSignature { id: 105 });
        // Unsigned on a signed link; signed on a link without a key.
        let n = s.frame(&imu_to_mavlink(&imu()), &mut buf, None);
        assert_eq!(stats.receive(&buf[..n], Some(&rx)).unwrap_err(), FrameError::Unsigned { id: 105 });
        assert_eq!(stats.receive(&good, None).unwrap_err(), FrameError::IncompatFlags(IFLAG_SIGNED));
        // A payload byte changed with its checksum made good again: the signature catches it.
        let n = s.frame(&imu_to_mavlink(&imu()), &mut buf, Some(&tx));
        let plen = buf[1] as usize;
        buf[10] ^= 0x40;
        let crc = frame_crc(&buf[1..10 + plen], 105);
        buf[10 + plen..12 + plen].copy_from_slice(&crc.to_le_bytes());
        assert_eq!(stats.receive(&buf[..n], Some(&rx)).unwrap_err(), FrameError::BadSignature { id: 105 });
        // And the next genuine frame is taken.
        let n = s.frame(&imu_to_mavlink(&imu()), &mut buf, Some(&tx));
        stats.receive(&buf[..n], Some(&rx)).unwrap();
        assert_eq!((stats.frames, stats.unsigned, stats.bad_signatures, stats.framing_errors), (2, 1, 4, 1));
    }
}
