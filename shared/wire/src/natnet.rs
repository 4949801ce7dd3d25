//! NatNet 4.1 (OptiTrack Motive's streaming protocol, UDP), as far as a rigid-body client and
//! the plant's server need it: the connect handshake (NAT_CONNECT → NAT_SERVERINFO), the
//! model description (NAT_REQUEST_MODELDEF → NAT_MODELDEF with rigid-body descriptions) and
//! the frames (NAT_FRAMEOFDATA). Little-endian throughout.
//!
//! A 4.1 frame is its frame number, then eight sections (marker sets, legacy markers, rigid
//! bodies, skeletons, assets, labeled markers, force plates, devices), each as a count, the
//! section's size in bytes and its items, then a suffix (timecode, timestamps, params) and an
//! end-of-data tag. The decoder reads the rigid bodies and skips every other section by its
//! size; anything that does not add up is an error with its reason, never a partial frame.
//!
//! Axes: the server must stream Z up (Motive's "Up Axis" setting); positions in metres,
//! quaternions as (qx, qy, qz, qw) on the wire, (w, x, y, z) in the stack's messages.

use omav_messages::{Header, HwMocap};

pub const NAT_CONNECT: u16 = 0;
pub const NAT_SERVERINFO: u16 = 1;
pub const NAT_REQUEST_MODELDEF: u16 = 4;
pub const NAT_MODELDEF: u16 = 5;
pub const NAT_FRAMEOFDATA: u16 = 7;
pub const NAT_KEEPALIVE: u16 = 10;
/// The NatNet version this codec speaks.
pub const VERSION: [u8; 4] = [4, 1, 0, 0];
/// Rigid bodies a frame may carry here (the vehicle is one; the margin is for the lab's
/// other objects, which are read and ignored).
pub const MAX_BODIES: usize = 16;
/// A rigid body item in a frame: id, position, orientation, mean error, params.
pub const RIGID_BODY_BYTES: usize = 38;
/// Frames stay below this (the SDK's Python client reads the size as a signed 16-bit value).
pub const MAX_PACKET: usize = 32767;
/// NAT_SERVERINFO's payload.
pub const SERVERINFO_BYTES: usize = 279;

/// Why a packet is not what it claims.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NatNetError {
    /// Shorter than its header says, or a field runs past the end (at byte offset).
    Truncated { at: usize },
    /// The header's size disagrees with the datagram's.
    SizeMismatch { header: usize, datagram: usize },
    /// A section's byte size does not match its items (section index 0–7).
    Section { index: u8 },
    /// More rigid bodies than [`MAX_BODIES`].
    TooManyBodies(usize),
    /// A message id this codec does not decode (a server may send others).
    Unexpected(u16),
    /// A non-finite or absurd value in a rigid body.
    BadValue,
}

impl std::fmt::Display for NatNetError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            NatNetError::Truncated { at } => write!(f, "packet ends at byte {at}, inside a field"),
            NatNetError::SizeMismatch { header, datagram } => write!(f, "header says {header} payload bytes, the datagram has {datagram}"),
            NatNetError::Section { index } => write!(f, "section {index}'s byte size does not match its items"),
            NatNetError::TooManyBodies(n) => write!(f, "{n} rigid bodies (at most {MAX_BODIES})"),
            NatNetError::Unexpected(id) => write!(f, "message id {id} is not decoded here"),
            NatNetError::BadValue => write!(f, "a rigid body carries a non-finite value"),
        }
    }
}

impl std::error::Error for NatNetError {}

/// One rigid body of a frame.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RigidBody {
    pub id: i32,
    pub position_m: [f32; 3],
    /// (qx, qy, qz, qw), as on the wire.
    pub q_xyzw: [f32; 4],
    pub mean_error_m: f32,
    /// Bit 0 of the params: the body is tracked in this frame.
    pub tracking_valid: bool,
}

/// A decoded NAT_FRAMEOFDATA.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Frame {
    pub frame_number: i32,
    pub n_bodies: usize,
    pub bodies: [RigidBody; MAX_BODIES],
    /// Motive's timestamp (s since its start).
    pub timestamp_s: f64,
    /// Camera mid-exposure and transmit times (ticks of the server's high-resolution clock).
    pub mid_exposure_ticks: u64,
    pub transmit_ticks: u64,
}

impl Frame {
    pub fn body(&self, id: i32) -> Option<&RigidBody> {
        self.bodies[..self.n_bodies].iter().find(|b| b.id == id)
    }
}

struct Reader<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], NatNetError> {
        let end = self.at.checked_add(n).filter(|e| *e <= self.b.len()).ok_or(NatNetError::Truncated { at: self.b.len() })?;
        let s = &self.b[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn i32(&mut self) -> Result<i32, NatNetError> {
        Ok(i32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }
    fn u32(&mut self) -> Result<u32, NatNetError> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }
    fn u64(&mut self) -> Result<u64, NatNetError> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    fn f32(&mut self) -> Result<f32, NatNetError> {
        Ok(f32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }
    fn f64(&mut self) -> Result<f64, NatNetError> {
        Ok(f64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    fn i16(&mut self) -> Result<i16, NatNetError> {
        Ok(i16::from_le_bytes(self.take(2)?.try_into().unwrap()))
    }
    /// A section's count and byte size (4.1); the size must fit what is left.
    fn section(&mut self, index: u8) -> Result<(usize, usize), NatNetError> {
        let count = self.i32()?;
        let size = self.i32()?;
        if count < 0 || size < 0 || self.at + size as usize > self.b.len() {
            return Err(NatNetError::Section { index });
        }
        Ok((count as usize, size as usize))
    }
}

/// The message id and payload of a datagram, its header checked against its length.
pub fn split(datagram: &[u8]) -> Result<(u16, &[u8]), NatNetError> {
    if datagram.len() < 4 {
        return Err(NatNetError::Truncated { at: datagram.len() });
    }
    let id = u16::from_le_bytes([datagram[0], datagram[1]]);
    let size = u16::from_le_bytes([datagram[2], datagram[3]]) as usize;
    let payload = &datagram[4..];
    // Clients pad some requests with one NUL beyond the size they declare.
    if payload.len() != size && !(payload.len() == size + 1 && payload[size] == 0) {
        return Err(NatNetError::SizeMismatch { header: size, datagram: payload.len() });
    }
    Ok((id, &payload[..size.min(payload.len())]))
}

/// Decodes a NAT_FRAMEOFDATA datagram.
pub fn decode_frame(datagram: &[u8]) -> Result<Frame, NatNetError> {
    let (id, p) = split(datagram)?;
    if id != NAT_FRAMEOFDATA {
        return Err(NatNetError::Unexpected(id));
    }
    let mut r = Reader { b: p, at: 0 };
    let mut f = Frame { frame_number: r.i32()?, ..Default::default() };
    // 0 marker sets, 1 legacy markers: skipped by size.
    for index in 0..2 {
        let (_, size) = r.section(index)?;
        r.take(size)?;
    }
    let (n, size) = r.section(2)?;
    if n > MAX_BODIES {
        return Err(NatNetError::TooManyBodies(n));
    }
    if size != n * RIGID_BODY_BYTES {
        return Err(NatNetError::Section { index: 2 });
    }
    for b in f.bodies.iter_mut().take(n) {
        b.id = r.i32()?;
        for v in b.position_m.iter_mut() {
            *v = r.f32()?;
        }
        for v in b.q_xyzw.iter_mut() {
            *v = r.f32()?;
        }
        b.mean_error_m = r.f32()?;
        b.tracking_valid = r.i16()? & 1 != 0;
        if !(b.position_m.iter().chain(&b.q_xyzw).all(|v| v.is_finite()) && b.mean_error_m.is_finite()) {
            return Err(NatNetError::BadValue);
        }
    }
    f.n_bodies = n;
    // 3 skeletons, 4 assets, 5 labeled markers, 6 force plates, 7 devices: skipped by size.
    for index in 3..8 {
        let (_, size) = r.section(index)?;
        r.take(size)?;
    }
    let _timecode = r.u32()?;
    let _timecode_sub = r.u32()?;
    f.timestamp_s = r.f64()?;
    f.mid_exposure_ticks = r.u64()?;
    let _received = r.u64()?;
    f.transmit_ticks = r.u64()?;
    let _precision_s = r.u32()?;
    let _precision_frac = r.u32()?;
    let _params = r.i16()?;
    let _eod = r.i32()?;
    if !f.timestamp_s.is_finite() {
        return Err(NatNetError::BadValue);
    }
    Ok(f)
}

fn header(out: &mut Vec<u8>, id: u16) {
    out.clear();
    out.extend_from_slice(&id.to_le_bytes());
    out.extend_from_slice(&[0, 0]);
}

fn finish(out: &mut [u8]) {
    let n = (out.len() - 4) as u16;
    out[2..4].copy_from_slice(&n.to_le_bytes());
}

/// Encodes a NAT_FRAMEOFDATA with these rigid bodies (and empty other sections) into `out`.
pub fn encode_frame(out: &mut Vec<u8>, frame_number: i32, bodies: &[RigidBody], timestamp_s: f64, ticks: u64) {
    header(out, NAT_FRAMEOFDATA);
    out.extend_from_slice(&frame_number.to_le_bytes());
    let empty = |out: &mut Vec<u8>| out.extend_from_slice(&[0u8; 8]);
    empty(out);
    empty(out);
    out.extend_from_slice(&(bodies.len() as i32).to_le_bytes());
    out.extend_from_slice(&((bodies.len() * RIGID_BODY_BYTES) as i32).to_le_bytes());
    for b in bodies {
        out.extend_from_slice(&b.id.to_le_bytes());
        for v in b.position_m.iter().chain(&b.q_xyzw).chain(std::iter::once(&b.mean_error_m)) {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&(b.tracking_valid as i16).to_le_bytes());
    }
    for _ in 3..8 {
        empty(out);
    }
    out.extend_from_slice(&0u32.to_le_bytes());
    out.extend_from_slice(&0u32.to_le_bytes());
    out.extend_from_slice(&timestamp_s.to_le_bytes());
    for _ in 0..3 {
        out.extend_from_slice(&ticks.to_le_bytes());
    }
    out.extend_from_slice(&((ticks / 1_000_000_000) as u32).to_le_bytes());
    out.extend_from_slice(&((ticks % 1_000_000_000) as u32).to_le_bytes());
    out.extend_from_slice(&0i16.to_le_bytes());
    out.extend_from_slice(&0i32.to_le_bytes());
    finish(out);
}

/// The client's NAT_CONNECT, asking for version 4.1 (the SDK's layout: a 256-byte name, two
/// version fields, the subscribed-data-only flag, the requested version).
pub fn encode_connect(out: &mut Vec<u8>) {
    header(out, NAT_CONNECT);
    let mut name = [0u8; 256];
    name[..4].copy_from_slice(b"Ping");
    out.extend_from_slice(&name);
    out.extend_from_slice(&[0u8; 8]);
    out.push(0);
    out.extend_from_slice(&VERSION);
    out.push(0);
    finish(out);
}

/// The server's NAT_SERVERINFO: its name, versions, clock rate, data port, and the
/// multicast group its frames go to (None: unicast to each client).
pub fn encode_serverinfo(out: &mut Vec<u8>, app: &str, clock_hz: u64, data_port: u16, multicast: Option<std::net::Ipv4Addr>) {
    header(out, NAT_SERVERINFO);
    let mut name = [0u8; 256];
    let a = app.as_bytes();
    name[..a.len().min(255)].copy_from_slice(&a[..a.len().min(255)]);
    out.extend_from_slice(&name);
    out.extend_from_slice(&[1, 0, 0, 0]);
    out.extend_from_slice(&VERSION);
    out.extend_from_slice(&clock_hz.to_le_bytes());
    out.extend_from_slice(&data_port.to_le_bytes());
    out.push(multicast.is_some() as u8);
    out.extend_from_slice(&multicast.map_or([0u8; 4], |g| g.octets()));
    finish(out);
}

/// What a NAT_SERVERINFO says of the server.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServerInfo {
    pub natnet_version: [u8; 4],
    /// Its high-resolution clock (ticks per second).
    pub clock_hz: u64,
    /// The port its frames leave from (unicast) or arrive on (multicast).
    pub data_port: u16,
    /// The group its frames are multicast to (None: unicast).
    pub multicast: Option<std::net::Ipv4Addr>,
}

/// The server's NatNet version, clock rate and data port from a NAT_SERVERINFO.
pub fn decode_serverinfo(datagram: &[u8]) -> Result<ServerInfo, NatNetError> {
    let (id, p) = split(datagram)?;
    if id != NAT_SERVERINFO {
        return Err(NatNetError::Unexpected(id));
    }
    if p.len() < SERVERINFO_BYTES {
        return Err(NatNetError::Truncated { at: p.len() });
    }
    Ok(ServerInfo {
        natnet_version: [p[260], p[261], p[262], p[263]],
        clock_hz: u64::from_le_bytes(p[264..272].try_into().expect("8 bytes")),
        data_port: u16::from_le_bytes([p[272], p[273]]),
        multicast: (p[274] != 0).then(|| std::net::Ipv4Addr::new(p[275], p[276], p[277], p[278])),
    })
}

/// A NAT_MODELDEF with one rigid-body description per (name, id) (4.1: each dataset's type,
/// then its size, then the description; no markers).
pub fn encode_modeldef(out: &mut Vec<u8>, bodies: &[(&str, i32)]) {
    header(out, NAT_MODELDEF);
    out.extend_from_slice(&(bodies.len() as i32).to_le_bytes());
    for (name, id) in bodies {
        out.extend_from_slice(&1i32.to_le_bytes()); // rigid body
        let size = name.len() + 1 + 4 + 4 + 12 + 4;
        out.extend_from_slice(&(size as i32).to_le_bytes());
        out.extend_from_slice(name.as_bytes());
        out.push(0);
        out.extend_from_slice(&id.to_le_bytes());
        out.extend_from_slice(&(-1i32).to_le_bytes());
        out.extend_from_slice(&[0u8; 12]);
        out.extend_from_slice(&0i32.to_le_bytes());
    }
    finish(out);
}

/// The rigid bodies a NAT_MODELDEF describes, as (id, name) up to [`MAX_BODIES`]; other
/// dataset types are skipped by their size.
pub fn decode_modeldef(datagram: &[u8]) -> Result<Vec<(i32, String)>, NatNetError> {
    let (id, p) = split(datagram)?;
    if id != NAT_MODELDEF {
        return Err(NatNetError::Unexpected(id));
    }
    let mut r = Reader { b: p, at: 0 };
    let n = r.i32()?;
    let mut out = Vec::new();
    for i in 0..n.max(0) {
        let kind = r.i32()?;
        let size = r.i32()?;
        if size < 0 {
            return Err(NatNetError::Section { index: (i.min(255)) as u8 });
        }
        let body = r.take(size as usize)?;
        if kind == 1 && out.len() < MAX_BODIES {
            let end = body.iter().position(|b| *b == 0).ok_or(NatNetError::Truncated { at: r.at })?;
            let name = String::from_utf8_lossy(&body[..end]).into_owned();
            let rest = &body[end + 1..];
            if rest.len() < 4 {
                return Err(NatNetError::Truncated { at: r.at });
            }
            out.push((i32::from_le_bytes(rest[..4].try_into().unwrap()), name));
        }
    }
    Ok(out)
}

/// The `hw/mocap` frame of rigid body `b` (stamped with the frame's timestamp).
pub fn to_hw_mocap(f: &Frame, b: &RigidBody) -> HwMocap {
    let q = b.q_xyzw;
    HwMocap {
        header: Header { seq: 0, stamp_ns: (f.timestamp_s * 1e9).round().max(0.0) as u64, origin_ns: 0, publish_ns: 0 },
        frame_number: f.frame_number.max(0) as u64,
        position_w_m: [b.position_m[0] as f64, b.position_m[1] as f64, b.position_m[2] as f64],
        q_wm: [q[3] as f64, q[0] as f64, q[1] as f64, q[2] as f64],
        tracked: b.tracking_valid as u8,
    }
}

/// A client's view of the stream: frames, gaps in the frame numbers, stale (repeated or
/// older) frames, frames where the body was untracked or absent, and decode errors.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StreamStats {
    pub frames: u64,
    pub gaps: u64,
    pub frames_lost: u64,
    pub stale: u64,
    pub untracked: u64,
    pub missing_body: u64,
    pub errors: u64,
    last: Option<i32>,
}

impl StreamStats {
    /// Decodes a datagram and returns body `id`'s frame if it is new, present and tracked;
    /// counts everything else.
    pub fn receive(&mut self, datagram: &[u8], id: i32) -> Option<HwMocap> {
        self.receive_frame(datagram, id).and_then(|(_, m)| m)
    }

    /// [`StreamStats::receive`], with the whole frame when it is new (its other bodies: the
    /// workpieces).
    pub fn receive_frame(&mut self, datagram: &[u8], id: i32) -> Option<(Frame, Option<HwMocap>)> {
        let f = match decode_frame(datagram) {
            Ok(f) => f,
            Err(_) => {
                self.errors += 1;
                return None;
            }
        };
        if let Some(last) = self.last {
            if f.frame_number <= last {
                self.stale += 1;
                return None;
            }
            if f.frame_number > last + 1 {
                self.gaps += 1;
                self.frames_lost += (f.frame_number - last - 1) as u64;
            }
        }
        self.last = Some(f.frame_number);
        self.frames += 1;
        let m = match f.body(id) {
            None => {
                self.missing_body += 1;
                None
            }
            Some(b) if !b.tracking_valid => {
                self.untracked += 1;
                None
            }
            Some(b) => Some(to_hw_mocap(&f, b)),
        };
        Some((f, m))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn body(id: i32, tracked: bool) -> RigidBody {
        RigidBody { id, position_m: [0.1, -0.2, 1.3], q_xyzw: [0.0, 0.0, 0.38268343, 0.9238795], mean_error_m: 0.0004, tracking_valid: tracked }
    }

    #[test]
    fn a_frame_round_trips_and_the_vehicle_is_found_among_the_bodies() {
        let mut buf = Vec::new();
        encode_frame(&mut buf, 42, &[body(7, true), body(1, true)], 12.345, 999);
        let f = decode_frame(&buf).unwrap();
        assert_eq!((f.frame_number, f.n_bodies, f.transmit_ticks), (42, 2, 999));
        let m = to_hw_mocap(&f, f.body(1).unwrap());
        assert_eq!((m.frame_number, m.tracked, m.header.stamp_ns), (42, 1, 12_345_000_000));
        assert!((m.position_w_m[2] - 1.3).abs() < 1e-6);
        // (qx, qy, qz, qw) on the wire, (w, x, y, z) in the message.
        assert!((m.q_wm[0] - 0.9238795).abs() < 1e-6 && (m.q_wm[3] - 0.38268343).abs() < 1e-6);
    }

    #[test]
    fn gaps_stale_frames_and_untracked_bodies_are_counted_not_passed_on() {
        let mut s = StreamStats::default();
        let mut buf = Vec::new();
        for (n, tracked) in [(1, true), (2, true), (5, true), (5, true), (4, true), (6, false)] {
            encode_frame(&mut buf, n, &[body(1, tracked)], n as f64 * 0.01, 0);
            s.receive(&buf, 1);
        }
        encode_frame(&mut buf, 7, &[body(9, true)], 0.07, 0);
        assert!(s.receive(&buf, 1).is_none());
        assert_eq!((s.frames, s.gaps, s.frames_lost, s.stale, s.untracked, s.missing_body), (5, 1, 2, 2, 1, 1));
        buf.truncate(buf.len() - 3);
        assert!(s.receive(&buf, 1).is_none());
        assert_eq!(s.errors, 1);
    }

    #[test]
    fn every_inconsistency_is_an_error_with_its_reason() {
        let mut buf = Vec::new();
        encode_frame(&mut buf, 1, &[body(1, true)], 0.01, 0);
        let mut short = buf.clone();
        short.truncate(20);
        assert!(matches!(decode_frame(&short), Err(NatNetError::SizeMismatch { .. })));
        // The rigid-body section claims one more byte than its item.
        let mut bad = buf.clone();
        let at = 4 + 4 + 8 + 8 + 4;
        bad[at..at + 4].copy_from_slice(&39i32.to_le_bytes());
        assert!(matches!(decode_frame(&bad), Err(NatNetError::Section { .. }) | Err(NatNetError::Truncated { .. })));
        let mut nan = buf.clone();
        nan[at + 4 + 4..at + 4 + 8].copy_from_slice(&f32::NAN.to_le_bytes());
        assert_eq!(decode_frame(&nan), Err(NatNetError::BadValue));
        let mut other = buf.clone();
        other[0] = NAT_MODELDEF as u8;
        assert_eq!(decode_frame(&other), Err(NatNetError::Unexpected(NAT_MODELDEF)));
    }

    #[test]
    fn the_handshake_and_the_model_description_round_trip() {
        let mut buf = Vec::new();
        encode_connect(&mut buf);
        assert_eq!(split(&buf).unwrap().0, NAT_CONNECT);
        encode_serverinfo(&mut buf, "omav-plant", 1_000_000_000, 1511, None);
        assert_eq!(buf.len(), 4 + SERVERINFO_BYTES);
        assert_eq!(decode_serverinfo(&buf).unwrap(), ServerInfo { natnet_version: VERSION, clock_hz: 1_000_000_000, data_port: 1511, multicast: None });
        let group = std::net::Ipv4Addr::new(239, 255, 42, 99);
        encode_serverinfo(&mut buf, "omav-plant", 1_000_000_000, 1511, Some(group));
        assert_eq!(decode_serverinfo(&buf).unwrap().multicast, Some(group));
        encode_modeldef(&mut buf, &[("omav", 1), ("table", 2)]);
        assert_eq!(decode_modeldef(&buf).unwrap(), vec![(1, "omav".to_string()), (2, "table".to_string())]);
    }
}
