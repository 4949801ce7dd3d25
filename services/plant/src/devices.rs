//! The plant's devices on the wire (`run.source = "sim-wire"`): the motion-capture system's
//! NatNet server and the Rokubi's EtherCAT SubDevice. (The flight controller's MAVLink end is
//! `omav_kit::wire::MavEndpoint`, shared with its companion-side peers.)

use omav_kit::wire::{bind_local, publish_addr, ETHERCAT, MOCAP_BODY_ID, MOCAP_BODY_NAME, NATNET, NATNET_CLOCK_HZ};
use omav_kit::ServiceError;
use omav_runtime::UdpLink;
use std::net::SocketAddr;
use std::path::Path;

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
