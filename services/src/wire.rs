//! The wire protocols' links in the process set (`run.source = "sim-wire"`): the flight
//! controller (the plant) and its companion-side peers (the IMU driver, the actuator bridge)
//! talk MAVLink 2 over UDP on the loopback instead of the `hw/imu` and `hw/actuators` topics.
//!
//! Addresses: a server (the flight controller's MAVLink port) binds an ephemeral port and
//! writes `run_dir/NAME.addr`; its peers read it at start (so parallel runs never meet). On
//! the vehicle the addresses come from the manifest's arguments instead.

use crate::ServiceError;
use omav_runtime::UdpLink;
use omav_wire::mavlink::{LinkStats, MavHeader, MavMessage, Sender, MAX_FRAME};
use std::net::SocketAddr;
use std::path::Path;

/// How long a peer waits for its server's address at start (the plant writes it before its
/// readiness barrier, so this is start-up time only).
pub const ADDR_WAIT: std::time::Duration = std::time::Duration::from_secs(10);
/// The flight controller's MAVLink endpoint's address file.
pub const FC_MAVLINK: &str = "fc-mavlink";
/// The FT sensor's EtherCAT link: in simulation the Ethernet frames travel whole in UDP
/// datagrams on the loopback (a virtual wire: no raw socket, no root); on the vehicle
/// ethercrab's raw-socket task on the NIC.
pub const ETHERCAT: &str = "ethercat";
/// The motion-capture server's NatNet command port's address file.
pub const NATNET: &str = "natnet";
/// The vehicle's rigid body in the motion-capture system: its streaming id and name.
pub const MOCAP_BODY_ID: i32 = 1;
pub const MOCAP_BODY_NAME: &str = "omav";
/// The server's high-resolution clock (ticks per second): nanoseconds.
pub const NATNET_CLOCK_HZ: u64 = 1_000_000_000;
/// MAVLink system and component ids: the vehicle is system 1; the flight controller is its
/// autopilot (component 1), the IMU driver and the bridge are onboard computers 191 and 192.
pub const SYSTEM_ID: u32 = 1;
pub const COMP_FC: u8 = 1;
pub const COMP_IMU_DRIVER: u8 = 191;
pub const COMP_BRIDGE: u8 = 192;

/// Is this run on the wire protocols?
pub fn wired(source: &str) -> bool {
    source == "sim-wire"
}

fn wire_err(what: &str, e: impl std::fmt::Display) -> ServiceError {
    ServiceError::Wire(format!("{what}: {e}"))
}

/// Binds a loopback UDP link on an ephemeral port.
pub fn bind_local() -> Result<UdpLink, ServiceError> {
    UdpLink::bind("127.0.0.1:0".parse().expect("a literal address")).map_err(|e| wire_err("cannot bind a UDP socket on 127.0.0.1", e))
}

/// Writes a server's address for its peers (atomically: a peer never reads half a file).
pub fn publish_addr(run_dir: &Path, name: &str, addr: SocketAddr) -> Result<(), ServiceError> {
    let tmp = run_dir.join(format!("{name}.addr.tmp"));
    std::fs::write(&tmp, addr.to_string())?;
    std::fs::rename(&tmp, run_dir.join(format!("{name}.addr")))?;
    Ok(())
}

/// Reads a server's address, waiting for it up to [`ADDR_WAIT`].
pub fn wait_addr(run_dir: &Path, name: &str) -> Result<SocketAddr, ServiceError> {
    let path = run_dir.join(format!("{name}.addr"));
    let t0 = std::time::Instant::now();
    loop {
        if let Ok(t) = std::fs::read_to_string(&path) {
            return t.trim().parse().map_err(|e| wire_err(&format!("{} does not hold an address", path.display()), e));
        }
        if t0.elapsed() > ADDR_WAIT {
            return Err(ServiceError::Wire(format!("{} did not appear within {:?}: is the plant (the flight controller's MAVLink endpoint) running?", path.display(), ADDR_WAIT)));
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
}

/// A MAVLink endpoint's codec state: its sequence counter, its link counters and buffers
/// (the socket, a [`UdpLink`], stays with the loop's WaitSet).
pub struct MavEndpoint {
    pub stats: LinkStats,
    sender: Sender,
    buf: [u8; MAX_FRAME],
    rx: [u8; 2048],
    /// Datagrams the socket refused to send (a peer not yet listening).
    pub send_errors: u64,
}

impl MavEndpoint {
    pub fn new(component_id: u8) -> Self {
        Self { stats: LinkStats::default(), sender: Sender::new(SYSTEM_ID, component_id), buf: [0; MAX_FRAME], rx: [0; 2048], send_errors: 0 }
    }

    pub fn send(&mut self, link: &UdpLink, msg: &MavMessage, to: SocketAddr) {
        let n = self.sender.frame(msg, &mut self.buf);
        if link.send_to(&self.buf[..n], to).is_err() {
            self.send_errors += 1;
        }
    }

    /// The next valid frame, its header and its sender; invalid ones are counted in
    /// [`Self::stats`] and skipped.
    pub fn recv(&mut self, link: &UdpLink) -> Result<Option<(MavHeader, MavMessage, SocketAddr)>, omav_runtime::RuntimeError> {
        loop {
            match link.try_recv(&mut self.rx).map_err(|e| omav_runtime::RuntimeError::Io { topic: "mavlink", reason: e.to_string() })? {
                None => return Ok(None),
                Some((n, from)) => {
                    if let Ok((h, m)) = self.stats.receive(&self.rx[..n]) {
                        return Ok(Some((h, m, from)));
                    }
                }
            }
        }
    }

    pub fn json(&self) -> serde_json::Value {
        let s = &self.stats;
        serde_json::json!({"frames": s.frames, "crc_errors": s.crc_errors, "framing_errors": s.framing_errors, "unknown_messages": s.unknown_messages, "payload_errors": s.payload_errors, "sequence_gaps": s.sequence_gaps, "frames_lost": s.frames_lost, "send_errors": self.send_errors})
    }
}

/// The plant's NatNet server: a command socket (handshake, model description) and a data
/// socket the frames leave from, unicast to the client that connected.
pub struct NatNetServer {
    pub cmd: UdpLink,
    pub data: UdpLink,
    client: Option<SocketAddr>,
    buf: Vec<u8>,
    rx: [u8; 2048],
    frame: i32,
    /// Requests it could not decode.
    pub errors: u64,
    pub frames_sent: u64,
}

impl NatNetServer {
    /// Binds both sockets and writes the command port's address to `run_dir/natnet.addr`.
    pub fn start(run_dir: &Path) -> Result<Self, ServiceError> {
        let s = Self { cmd: bind_local()?, data: bind_local()?, client: None, buf: Vec::with_capacity(omav_wire::natnet::MAX_PACKET), rx: [0; 2048], frame: 0, errors: 0, frames_sent: 0 };
        publish_addr(run_dir, NATNET, s.cmd.local_addr()?)?;
        Ok(s)
    }

    /// Answers what arrived on the command socket.
    pub fn serve(&mut self) -> Result<(), omav_runtime::RuntimeError> {
        use omav_wire::natnet as nn;
        let io = |e: std::io::Error| omav_runtime::RuntimeError::Io { topic: "natnet", reason: e.to_string() };
        while let Some((n, from)) = self.cmd.try_recv(&mut self.rx).map_err(io)? {
            match nn::split(&self.rx[..n]) {
                Ok((nn::NAT_CONNECT, _)) => {
                    self.client = Some(from);
                    let port = self.data.local_addr().map_err(io)?.port();
                    nn::encode_serverinfo(&mut self.buf, "omav-plant", NATNET_CLOCK_HZ, port);
                    let _ = self.cmd.send_to(&self.buf, from);
                }
                Ok((nn::NAT_REQUEST_MODELDEF, _)) => {
                    nn::encode_modeldef(&mut self.buf, &[(MOCAP_BODY_NAME, MOCAP_BODY_ID)]);
                    let _ = self.cmd.send_to(&self.buf, from);
                }
                Ok((nn::NAT_KEEPALIVE, _)) => {}
                _ => self.errors += 1,
            }
        }
        Ok(())
    }

    /// Streams one mocap frame to the connected client (none yet: nothing is sent).
    pub fn send(&mut self, m: &omav_messages::HwMocap, now_ns: u64) {
        let Some(to) = self.client else { return };
        self.frame = (m.frame_number as i64).clamp(0, i32::MAX as i64) as i32;
        let q = m.q_wm;
        let body = omav_wire::natnet::RigidBody {
            id: MOCAP_BODY_ID,
            position_m: [m.position_w_m[0] as f32, m.position_w_m[1] as f32, m.position_w_m[2] as f32],
            q_xyzw: [q[1] as f32, q[2] as f32, q[3] as f32, q[0] as f32],
            mean_error_m: 0.0,
            tracking_valid: m.tracked == 1,
        };
        omav_wire::natnet::encode_frame(&mut self.buf, self.frame, &[body], m.header.stamp_ns as f64 * 1e-9, now_ns);
        if self.data.send_to(&self.buf, to).is_ok() {
            self.frames_sent += 1;
        }
    }
}

/// The plant's Rokubi: the simulated SubDevice on its end of the virtual wire. Every frame
/// that arrives is answered in place and sent back, as an ESC passes a frame on.
pub struct EthercatWire {
    pub device: omav_wire::ethercat::SubDevice,
    buf: [u8; 1600],
}

impl EthercatWire {
    /// Binds the wire's socket (returned: the loop's WaitSet waits on it) and writes its
    /// address to `run_dir/ethercat.addr`.
    pub fn start(run_dir: &Path, serial: u32) -> Result<(UdpLink, Self), ServiceError> {
        let link = bind_local()?;
        publish_addr(run_dir, ETHERCAT, link.local_addr()?)?;
        Ok((link, Self { device: omav_wire::ethercat::SubDevice::new(serial), buf: [0; 1600] }))
    }

    /// On a raw socket instead (a NIC or a veth): no address file.
    pub fn new(serial: u32) -> Self {
        Self { device: omav_wire::ethercat::SubDevice::new(serial), buf: [0; 1600] }
    }

    /// Answers the frames waiting on a raw socket (its own answers, marked in the source MAC,
    /// are not answered again).
    pub fn serve_raw(&mut self, link: &omav_runtime::RawLink) -> Result<(), omav_runtime::RuntimeError> {
        let io = |e: std::io::Error| omav_runtime::RuntimeError::Io { topic: "ethercat", reason: e.to_string() };
        while let Some(n) = link.try_recv(&mut self.buf).map_err(io)? {
            if n > 6 && self.buf[6] & 0x02 == 0 && self.device.process(&mut self.buf[..n]).is_ok() {
                link.send(&self.buf[..n]).map_err(io)?;
            }
        }
        Ok(())
    }

    pub fn serve(&mut self, link: &UdpLink) -> Result<(), omav_runtime::RuntimeError> {
        let io = |e: std::io::Error| omav_runtime::RuntimeError::Io { topic: "ethercat", reason: e.to_string() };
        while let Some((n, from)) = link.try_recv(&mut self.buf).map_err(io)? {
            if self.device.process(&mut self.buf[..n]).is_ok() {
                let _ = link.send_to(&self.buf[..n], from);
            }
        }
        Ok(())
    }

    /// The plant's FT sample becomes the sensor's next TxPDO.
    pub fn set_reading(&mut self, ft: &omav_messages::HwFt) {
        let f = |v: &[f64; 3]| [v[0] as f32, v[1] as f32, v[2] as f32];
        let r = omav_wire::ethercat::Reading {
            status: 0,
            warnings_errors_fatals: ft.status,
            force_n: f(&ft.force_s_n),
            torque_nm: f(&ft.torque_s_nm),
            force_torque_saturated: ft.saturated as u16,
            temperature_c: 30.0,
            orientation_xyzw: [0.0, 0.0, 0.0, 1.0],
            ..Default::default()
        };
        self.device.set_reading(&r);
    }
}

/// A simulated Rokubi's counters and state as JSON (the plant's counters, `omav ethercat-sim`).
pub fn subdevice_json(d: &omav_wire::ethercat::SubDevice) -> serde_json::Value {
    let s = d.stats;
    serde_json::json!({"frames": s.frames, "bad_frames": s.bad_frames, "logical_cycles": s.logical_cycles, "sdo_requests": s.sdo_requests, "sdo_aborts": s.sdo_aborts, "eeprom_reads": s.eeprom_reads, "al_transitions": s.al_transitions, "al_errors": s.al_errors, "state": d.state()})
}
