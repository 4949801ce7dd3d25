//! The plant's devices on the wire (`run.source = "sim-wire"`): the motion-capture system's
//! NatNet server and the Rokubi's EtherCAT SubDevice. (The flight controller's MAVLink end is
//! `omav_kit::wire::MavEndpoint`, shared with its companion-side peers.)

use omav_kit::wire::{bind_local, publish_addr, try_addr, ETHERCAT, FT_ETHERCAT, MOCAP_BODY_ID, MOCAP_BODY_NAME, NATNET, NATNET_CLOCK_HZ};
use omav_kit::ServiceError;
use omav_runtime::UdpLink;
use std::net::SocketAddr;
use std::path::Path;

/// How many NatNet clients the server streams to at once (Motive serves every client that
/// connects; a connect past this many is refused and counted, never served in another's place).
pub const MAX_NATNET_CLIENTS: usize = 4;

/// The plant's NatNet server: a command socket (handshake, model description) and a data
/// socket the frames leave from, unicast to every client that connected (as Motive does in
/// unicast mode: a second client gets its own stream and never takes the first one's), or
/// multicast once to a group every client joins (Motive's default).
pub struct NatNetServer {
    pub cmd: UdpLink,
    pub data: UdpLink,
    /// Where the frames are multicast (None: unicast to each client).
    group: Option<SocketAddr>,
    /// The rig has unplugged the stream: no frames go (the server still answers).
    pub paused: bool,
    clients: Vec<SocketAddr>,
    /// Connects refused because [`MAX_NATNET_CLIENTS`] were being served.
    pub refused: u64,
    buf: Vec<u8>,
    rx: [u8; 2048],
    frame: i32,
    /// Requests it could not decode.
    pub errors: u64,
    pub frames_sent: u64,
    /// Each frame's rigid bodies: the vehicle's (slot 0, its pose set per frame), then the
    /// world's bodies (static, as a workpiece on its stand is).
    frame_bodies: Vec<omav_wire::natnet::RigidBody>,
    /// The NAT_MODELDEF answer, encoded once: the vehicle's body and the world's, by name.
    modeldef: Vec<u8>,
}

/// The world's bodies' streaming ids: from here up, in the world's order (the vehicle's is
/// [`MOCAP_BODY_ID`]).
pub const FIRST_WORKPIECE_BODY_ID: i32 = 100;

impl NatNetServer {
    /// Binds both sockets and writes the command port's address to `run_dir/natnet.addr`.
    /// With `multicast`, the frames go to its group out of its interface, at its port (0: the
    /// data socket's own port, unique to the run).
    /// `device`: the server's command address and multicast as the `--device natnet:` names
    /// them. Port 0 (the simulator's): a free port on the loopback, written in the run
    /// directory for the set's client; a port (the rig's, as Motive serves it): that address,
    /// which the set's manifest names.
    /// `bodies`: the world's bodies (name, position, q_WP w first), streamed beside the vehicle.
    pub fn start(run_dir: &Path, device: Option<(SocketAddr, Option<&omav_kit::device::Multicast>)>, bodies: &[(&str, [f64; 3], [f64; 4])]) -> Result<Self, ServiceError> {
        if bodies.len() + 1 > omav_wire::natnet::MAX_BODIES {
            return Err(ServiceError::Peer(format!("plant: {} world bodies and the vehicle: a NatNet frame carries at most {}", bodies.len(), omav_wire::natnet::MAX_BODIES)));
        }
        let wire = |what: String| move |source| ServiceError::Wire { what, source };
        let (server, multicast) = match device {
            Some((s, m)) => (Some(s).filter(|s| s.port() != 0), m),
            None => (None, None),
        };
        let host = server.map_or(std::net::IpAddr::from([127, 0, 0, 1]), |s| s.ip());
        let data = match multicast {
            Some(m) if m.port != 0 => UdpLink::bind(SocketAddr::new(host, m.port)).map_err(wire(format!("the NatNet data socket on {host}:{}", m.port)))?,
            _ => bind_local()?,
        };
        let group = match multicast {
            Some(m) => {
                data.multicast_from(&m.interface).map_err(wire(format!("multicast out of {}", m.interface)))?;
                let port = data.local_addr()?.port();
                Some(SocketAddr::from((m.group, port)))
            }
            None => None,
        };
        let cmd = match server {
            Some(a) => UdpLink::bind(a).map_err(wire(format!("the NatNet command socket on {a}")))?,
            None => bind_local()?,
        };
        let mut s = Self {
            cmd,
            data,
            group,
            paused: false,
            clients: Vec::with_capacity(MAX_NATNET_CLIENTS),
            refused: 0,
            buf: Vec::with_capacity(omav_wire::natnet::MAX_PACKET),
            rx: [0; 2048],
            frame: 0,
            errors: 0,
            frames_sent: 0,
            frame_bodies: Vec::with_capacity(bodies.len() + 1),
            modeldef: Vec::with_capacity(omav_wire::natnet::MAX_PACKET),
        };
        let ids: Vec<(&str, i32)> = std::iter::once((MOCAP_BODY_NAME, MOCAP_BODY_ID)).chain(bodies.iter().enumerate().map(|(i, b)| (b.0, FIRST_WORKPIECE_BODY_ID + i as i32))).collect();
        omav_wire::natnet::encode_modeldef(&mut s.modeldef, &ids);
        s.frame_bodies.push(omav_wire::natnet::RigidBody { id: MOCAP_BODY_ID, position_m: [0.0; 3], q_xyzw: [0.0, 0.0, 0.0, 1.0], mean_error_m: 0.0, tracking_valid: false });
        for (i, (_, p, q)) in bodies.iter().enumerate() {
            s.frame_bodies.push(omav_wire::natnet::RigidBody {
                id: FIRST_WORKPIECE_BODY_ID + i as i32,
                position_m: [p[0] as f32, p[1] as f32, p[2] as f32],
                q_xyzw: [q[1] as f32, q[2] as f32, q[3] as f32, q[0] as f32],
                mean_error_m: 0.0,
                tracking_valid: true,
            });
        }
        publish_addr(run_dir, NATNET, s.cmd.local_addr()?)?;
        Ok(s)
    }

    /// The clients it streams to.
    pub fn clients(&self) -> usize {
        self.clients.len()
    }

    /// Answers what arrived on the command socket.
    pub fn serve(&mut self) -> Result<(), omav_runtime::RuntimeError> {
        use omav_wire::natnet as nn;
        let io = |e: std::io::Error| omav_runtime::RuntimeError::Io { topic: "natnet", reason: e.to_string() };
        while let Some((n, from)) = self.cmd.try_recv(&mut self.rx).map_err(io)? {
            match nn::split(&self.rx[..n]) {
                Ok((nn::NAT_CONNECT, _)) => {
                    if !self.clients.contains(&from) {
                        if self.clients.len() == MAX_NATNET_CLIENTS {
                            self.refused += 1;
                            continue;
                        }
                        self.clients.push(from);
                    }
                    let port = self.data.local_addr().map_err(io)?.port();
                    let group = self.group.and_then(|g| if let SocketAddr::V4(g) = g { Some(*g.ip()) } else { None });
                    nn::encode_serverinfo(&mut self.buf, "omav-plant", NATNET_CLOCK_HZ, port, group);
                    let _ = self.cmd.send_to(&self.buf, from);
                }
                Ok((nn::NAT_REQUEST_MODELDEF, _)) => {
                    let _ = self.cmd.send_to(&self.modeldef, from);
                }
                Ok((nn::NAT_KEEPALIVE, _)) => {}
                _ => self.errors += 1,
            }
        }
        Ok(())
    }

    /// Streams one mocap frame to every connected client (none yet: nothing is sent), or to
    /// the multicast group (always, as Motive does: whoever joined gets it).
    pub fn send(&mut self, m: &omav_messages::HwMocap, now_ns: u64) {
        if self.paused || (self.group.is_none() && self.clients.is_empty()) {
            return;
        }
        self.frame = (m.frame_number as i64).clamp(0, i32::MAX as i64) as i32;
        let q = m.q_wm;
        self.frame_bodies[0] = omav_wire::natnet::RigidBody {
            id: MOCAP_BODY_ID,
            position_m: [m.position_w_m[0] as f32, m.position_w_m[1] as f32, m.position_w_m[2] as f32],
            q_xyzw: [q[1] as f32, q[2] as f32, q[3] as f32, q[0] as f32],
            mean_error_m: 0.0,
            tracking_valid: m.tracked == 1,
        };
        omav_wire::natnet::encode_frame(&mut self.buf, self.frame, &self.frame_bodies, m.header.stamp_ns as f64 * 1e-9, now_ns);
        if let Some(g) = self.group {
            if self.data.send_to(&self.buf, g).is_ok() {
                self.frames_sent += 1;
            }
            return;
        }
        for to in &self.clients {
            if self.data.send_to(&self.buf, *to).is_ok() {
                self.frames_sent += 1;
            }
        }
    }
}

/// The plant's Rokubi: the simulated SubDevice on its end of the virtual wire. Every frame
/// that arrives from the MainDevice is answered in place and sent back, as an ESC passes a
/// frame on. On the UDP wire the MainDevice is the FT driver's socket, pinned from its
/// address file: a frame from any other socket is counted and never processed (a stranger's
/// broadcast write to the AL control register cannot take the sensor out of OP).
pub struct EthercatWire {
    pub device: omav_wire::ethercat::SubDevice,
    buf: [u8; 1600],
    /// The MainDevice's socket (the UDP wire), once its address file is there.
    main_device: Option<SocketAddr>,
    /// On a raw socket the wire itself is the pin (a NIC or a veth with one peer).
    raw: bool,
    /// Frames from a socket that is not the MainDevice's.
    pub foreign: u64,
    /// The rig has pulled the cable: frames arrive and go nowhere, nothing answers.
    pub unplugged: bool,
    /// Receives and sends the raw socket refused (its NIC down).
    pub link_errors: u64,
}

impl EthercatWire {
    /// Binds the wire's socket (returned: the loop's WaitSet waits on it) and writes its
    /// address to `run_dir/ethercat.addr`.
    pub fn start(run_dir: &Path, serial: u32) -> Result<(UdpLink, Self), ServiceError> {
        let link = bind_local()?;
        publish_addr(run_dir, ETHERCAT, link.local_addr()?)?;
        Ok((link, Self { device: omav_wire::ethercat::SubDevice::new(serial), buf: [0; 1600], main_device: None, raw: false, foreign: 0, unplugged: false, link_errors: 0 }))
    }

    /// On a raw socket instead (a NIC or a veth): no address file.
    pub fn new(serial: u32) -> Self {
        Self { device: omav_wire::ethercat::SubDevice::new(serial), buf: [0; 1600], main_device: None, raw: true, foreign: 0, unplugged: false, link_errors: 0 }
    }

    /// Whether the MainDevice is known (always, on a raw socket).
    pub fn pinned(&self) -> bool {
        self.raw || self.main_device.is_some()
    }

    /// Pins the MainDevice from its address file once it has appeared.
    pub fn pin(&mut self, run_dir: &Path) -> Result<(), ServiceError> {
        if !self.pinned() {
            self.main_device = try_addr(run_dir, FT_ETHERCAT)?;
        }
        Ok(())
    }

    /// Whether `from` is the MainDevice, looking for its address file again while it is not
    /// pinned: the MainDevice publishes its address before it sends, so its first frame
    /// always finds the file.
    fn is_main_device(&mut self, from: std::net::SocketAddr, run_dir: &Path) -> Result<bool, omav_runtime::RuntimeError> {
        if self.main_device.is_none() {
            self.pin(run_dir).map_err(|e| omav_runtime::RuntimeError::Io { topic: "ethercat", reason: e.to_string() })?;
        }
        Ok(self.main_device == Some(from))
    }

    /// Answers the frames waiting on a raw socket (its own answers, marked in the source MAC,
    /// are not answered again).
    /// On a raw socket: a NIC that is down (or a receive or send it refuses) takes the
    /// device off the wire while it lasts, counted in `link_errors`; the MainDevice sees a
    /// lost link, and the rig plays on.
    pub fn serve_raw(&mut self, link: &omav_runtime::RawLink) -> Result<(), omav_runtime::RuntimeError> {
        loop {
            let n = match link.try_recv(&mut self.buf) {
                Ok(Some(n)) => n,
                Ok(None) => return Ok(()),
                Err(e) => {
                    self.note_link_error(&e);
                    return Ok(());
                }
            };
            if self.unplugged {
                continue;
            }
            if n > 6 && self.buf[6] & 0x02 == 0 && self.device.process(&mut self.buf[..n]).is_ok() {
                if let Err(e) = link.send(&self.buf[..n]) {
                    self.note_link_error(&e);
                }
            }
        }
    }

    fn note_link_error(&mut self, e: &std::io::Error) {
        if self.link_errors == 0 || self.link_errors.is_power_of_two() {
            tracing::warn!(error = %e, count = self.link_errors + 1, "rig: the EtherCAT link refuses (NIC down?)");
        }
        self.link_errors += 1;
    }

    /// Answers the frames from the MainDevice (pinned by its address file in `run_dir`);
    /// a frame from any other socket is counted in `foreign` and dropped.
    pub fn serve(&mut self, link: &UdpLink, run_dir: &Path) -> Result<(), omav_runtime::RuntimeError> {
        let io = |e: std::io::Error| omav_runtime::RuntimeError::Io { topic: "ethercat", reason: e.to_string() };
        while let Some((n, from)) = link.try_recv(&mut self.buf).map_err(io)? {
            if !self.is_main_device(from, run_dir)? {
                self.foreign += 1;
                continue;
            }
            if self.unplugged {
                continue;
            }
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

/// The rig's delta arm: its three joint servos on a Dynamixel bus, the plant's end of a
/// pseudo-terminal pair whose other end is the tty the set's arm driver opens. The servos
/// answer the driver's instructions as X-series servos do; their goals (with the torque
/// on) are the plant's joint targets, and their present positions the plant's encoders.
pub struct DynamixelServos {
    pub chain: omav_wire::dynamixel::Chain,
    deframer: omav_wire::dynamixel::Deframer,
    out: Vec<u8>,
    /// Answers the line's queue did not take whole.
    pub short_writes: u64,
}

impl DynamixelServos {
    pub fn new(ids: &[u8]) -> Self {
        Self { chain: omav_wire::dynamixel::Chain::new(ids), deframer: omav_wire::dynamixel::Deframer::new(), out: Vec::with_capacity(4 * omav_wire::dynamixel::MAX_PACKET), short_writes: 0 }
    }

    /// The encoders (rad, joint 0 first) and the joints' rates, as the servos report them.
    pub fn set_present(&mut self, joints_rad: &[f64; 3], rates_radps: &[f64; 3]) {
        for (k, s) in self.chain.servos.iter_mut().enumerate().take(3) {
            s.set_present(omav_wire::dynamixel::count_of_rad(joints_rad[k]), rates_radps[k]);
        }
    }

    /// Answers what the driver sent on `line`; returns the joints' goals (rad) once every
    /// servo holds one with its torque on (None: the arm is limp, or not yet commanded).
    pub fn serve(&mut self, line: &omav_runtime::SerialLink) -> Result<Option<[f64; 3]>, omav_runtime::RuntimeError> {
        loop {
            while let Some(p) = self.deframer.next() {
                self.out.clear();
                self.chain.handle(&p, &mut self.out);
                if !self.out.is_empty() && !matches!(line.write(&self.out), Ok(n) if n == self.out.len()) {
                    self.short_writes += 1;
                }
            }
            match line.read(self.deframer.space()).map_err(|e| omav_runtime::RuntimeError::Io { topic: "dynamixel pty", reason: e.to_string() })? {
                omav_runtime::LineRead::Bytes(n) => self.deframer.filled(n),
                omav_runtime::LineRead::Empty | omav_runtime::LineRead::HungUp => break,
            }
        }
        let s = &self.chain.servos;
        if s.len() < 3 || !s.iter().all(|s| s.torque_on()) {
            return Ok(None);
        }
        Ok(Some([0, 1, 2].map(|k| omav_wire::dynamixel::rad_of_count(s[k].goal_position()))))
    }

    pub fn counters(&self) -> omav_kit::counters::DynamixelServos {
        let st = self.chain.stats;
        omav_kit::counters::DynamixelServos { instructions: st.instructions, refused: st.refused, goals: st.goals, crc_errors: self.deframer.crc_errors, skipped_bytes: self.deframer.skipped_bytes }
    }
}
