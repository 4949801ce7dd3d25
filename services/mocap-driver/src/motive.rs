//! `mocap-driver` on the wire: a NatNet 4.1 client, as OptiTrack Motive serves it. It
//! connects to the server's command port, asks for the model description to find the
//! vehicle's rigid body by name ([`Session`]), then converts that body's frames through the
//! same driver core as the topic's. The frames come unicast to the client's socket, or
//! multicast to a group joined on the mocap network's interface (`--device
//! natnet:HOST:PORT?multicast=GROUP:PORT&interface=IFACE`; Motive's default). Gaps, stale
//! frames and untracked or missing bodies are counted, never passed on; datagrams from anyone
//! but the configured server (its command socket, and the data port it named) are counted as
//! foreign, on either socket; poses pass the [`PoseGate`] first.

use crate::shell::{PoseGate, Request, Sender, Session};
use omav_kit::device::Multicast;
use omav_kit::wire::{bind_towards, publish_addr, wait_addr, MOCAP_BODY_NAME, MOCAP_NATNET, NATNET};
use omav_kit::{counters, driver, open, ClockIn, LinkOut, Out, Service, ServiceArgs, ServiceError, IDLE_INTERVAL, TOPIC_QOS};
use omav_messages::topics as t;
use omav_messages::{link, SensorsMocap, SensorsWorkpieces, Validate, WorkpiecePose};
use omav_runtime::{monotonic_ns, LoopEnd, RuntimeError, UdpLink};
use omav_wire::natnet as nn;
use std::net::SocketAddr;

/// The client's state: the ports, the driver core, the handshake and the stream's counters.
struct Client {
    core: omav_drivers::MocapDriver,
    clock: ClockIn,
    out: Out<SensorsMocap>,
    link_out: LinkOut,
    session: Session,
    stats: nn::StreamStats,
    gate: PoseGate,
    rejections: driver::Rejections,
    foreign: u64,
    send_errors: u64,
    /// `sensors/workpieces`, and the frames and samples that went into it.
    o_workpieces: Out<SensorsWorkpieces>,
    workpiece_frames: u64,
    workpieces_sent: u64,
    /// The group the server says it multicasts to (its NAT_SERVERINFO).
    server_group: Option<std::net::Ipv4Addr>,
    buf: Vec<u8>,
    rx: Vec<u8>,
}

impl Client {
    /// The clock, readiness, the link's report and a request that is due, at every wake-up.
    fn tick(&mut self, cmd: &UdpLink) -> Result<(), RuntimeError> {
        self.clock.tick()?;
        let st = self.stats;
        self.link_out.report(if self.session.body.is_some() { link::UP } else { link::CONNECTING }, st.frames, st.errors + st.stale + st.untracked + st.missing_body, st.frames_lost, 0)?;
        if let Some(req) = self.session.due(monotonic_ns()) {
            match req {
                Request::ModelDef => {
                    self.buf.clear();
                    self.buf.extend_from_slice(&nn::NAT_REQUEST_MODELDEF.to_le_bytes());
                    self.buf.extend_from_slice(&[0, 0]);
                }
                Request::Connect => nn::encode_connect(&mut self.buf),
            }
            // A refused send is retried with the request; counted.
            if cmd.send_to(&self.buf, self.session.server).is_err() {
                self.send_errors += 1;
            }
        }
        Ok(())
    }

    /// Everything waiting on `sock`.
    fn drain(&mut self, sock: &UdpLink) -> Result<(), RuntimeError> {
        let io = |e: std::io::Error| RuntimeError::Io { topic: "natnet", reason: e.to_string() };
        while let Some((n, from)) = sock.try_recv(&mut self.rx).map_err(io)? {
            let rx = std::mem::take(&mut self.rx);
            let r = self.on_datagram(&rx[..n], from);
            self.rx = rx;
            r?;
        }
        Ok(())
    }

    fn on_datagram(&mut self, d: &[u8], from: SocketAddr) -> Result<(), RuntimeError> {
        match (self.session.sender(from), nn::split(d).map(|(id, _)| id)) {
            (Sender::Foreign, _) => self.foreign += 1,
            (Sender::Server, Ok(nn::NAT_SERVERINFO)) => match nn::decode_serverinfo(d) {
                Ok(info) => {
                    self.server_group = info.multicast;
                    self.session.on_server_info(info.data_port);
                }
                Err(_) => self.stats.errors += 1,
            },
            (Sender::Server, Ok(nn::NAT_MODELDEF)) => match nn::decode_modeldef(d) {
                Ok(bodies) => self.session.on_model(&bodies, MOCAP_BODY_NAME),
                Err(_) => self.stats.errors += 1,
            },
            (Sender::Data, Ok(nn::NAT_FRAMEOFDATA)) => {
                let Some(id) = self.session.body else { return Ok(()) };
                let Some((frame, vehicle)) = self.stats.receive_frame(d, id) else { return Ok(()) };
                let receipt_ns = monotonic_ns();
                if let Some(mut hw) = vehicle.filter(|hw| self.gate.admit(hw.frame_number, hw.position_w_m)) {
                    hw.header.origin_ns = receipt_ns;
                    if let Some(stamp) = self.clock.stamper.restamp(&mut hw.header.stamp_ns, hw.header.origin_ns) {
                        driver::feed(&mut self.core, &mut self.out, &hw, stamp, Some(hw.header.origin_ns), &mut self.rejections)?;
                    }
                }
                self.workpieces(&frame, receipt_ns)?;
            }
            _ => self.stats.errors += 1,
        }
        Ok(())
    }
}

impl Client {
    /// The task's workpieces in this frame, published every [`WORKPIECE_EVERY_FRAMES`] frames
    /// (they stand still: the controller needs where they are, not how they move).
    fn workpieces(&mut self, f: &nn::Frame, receipt_ns: u64) -> Result<(), RuntimeError> {
        if self.session.workpiece_ids.is_empty() {
            return Ok(());
        }
        self.workpiece_frames += 1;
        if !self.workpiece_frames.is_multiple_of(WORKPIECE_EVERY_FRAMES) {
            return Ok(());
        }
        let mut m = SensorsWorkpieces { count: self.session.workpiece_ids.len() as u32, ..Default::default() };
        for (i, id) in self.session.workpiece_ids.iter().enumerate() {
            let Some(b) = id.and_then(|id| f.body(id)).filter(|b| b.tracking_valid) else { continue };
            let q = b.q_xyzw.map(f64::from);
            let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
            // f32 on the wire: renormalised, as any client of Motive's does.
            m.poses[i] = WorkpiecePose { position_w_m: b.position_m.map(f64::from), q_wp: [q[3] / n, q[0] / n, q[1] / n, q[2] / n] };
            m.located_mask |= 1 << i;
        }
        let mut stamp = (f.timestamp_s * 1e9).round().max(0.0) as u64;
        let Some(_) = self.clock.stamper.restamp(&mut stamp, receipt_ns) else { return Ok(()) };
        m.header = omav_messages::Header { seq: 0, stamp_ns: stamp, origin_ns: receipt_ns, publish_ns: 0 };
        if m.validate().is_err() {
            // A body's pose that is no pose (a zero quaternion): counted, never passed on.
            self.rejections.count += 1;
            return Ok(());
        }
        self.workpieces_sent += 1;
        self.o_workpieces.send(m)
    }
}

/// Frames per `sensors/workpieces` sample (10 Hz at Motive's 100 Hz).
pub const WORKPIECE_EVERY_FRAMES: u64 = 10;

pub fn run(res: &omav_flight::Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = Service::MocapDriver.name();
    let (p, wake) = open(args, me)?;
    // Port 0: the simulator's server, whose address is in the run directory.
    let (server, multicast) = match args.natnet_device() {
        Some((server, m)) if server.port() != 0 => (server, m.cloned()),
        Some((_, m)) => (wait_addr(&args.run_dir, NATNET)?, m.cloned()),
        None => (wait_addr(&args.run_dir, NATNET)?, None),
    };
    let cmd = bind_towards(server)?;
    publish_addr(&args.run_dir, MOCAP_NATNET, cmd.local_addr()?)?;
    let mut c = Client {
        core: omav_drivers::MocapDriver::default(),
        clock: ClockIn::new(&p, Service::MocapDriver, args)?,
        out: Out::new(&p, &t::SENSORS_MOCAP, &TOPIC_QOS, false, me)?,
        link_out: LinkOut::new(&p, link::NATNET_MOCAP, me)?,
        session: Session::new(server, &res.scenario.workpiece.iter().map(|w| w.name.clone()).collect::<Vec<_>>()),
        o_workpieces: Out::new(&p, &t::SENSORS_WORKPIECES, &TOPIC_QOS, false, me)?,
        workpiece_frames: 0,
        workpieces_sent: 0,
        stats: nn::StreamStats::default(),
        gate: PoseGate::default(),
        rejections: driver::Rejections::new(Service::MocapDriver),
        foreign: 0,
        send_errors: 0,
        server_group: None,
        buf: Vec::with_capacity(512),
        rx: vec![0u8; nn::MAX_PACKET],
    };
    // The group's socket: at once for a port the manifest names; for port 0 once the
    // server has named its data port (the loop is then rebuilt with it).
    let join = |m: &Multicast, port: u16| {
        UdpLink::multicast_receiver(m.group, port, &m.interface).map_err(|source| ServiceError::Wire { what: format!("NatNet multicast {}:{port} on {}", m.group, m.interface), source })
    };
    let mut data = match &multicast {
        Some(m) if m.port != 0 => Some(join(m, m.port)?),
        _ => None,
    };
    let end = loop {
        let mut join_at = None;
        let links: Vec<&UdpLink> = std::iter::once(&cmd).chain(data.iter()).collect();
        let end = omav_runtime::run_loop_io(&wake, &links, IDLE_INTERVAL, || {
            c.tick(&cmd)?;
            c.drain(&cmd)?;
            if let Some(d) = &data {
                c.drain(d)?;
            }
            if let (Some(_), None, Some(port)) = (&multicast, &data, c.session.data.map(|a| a.port())) {
                join_at = Some(port);
                return Ok(false);
            }
            Ok(true)
        })?;
        match (join_at, &multicast) {
            (Some(port), Some(m)) => {
                if c.server_group != Some(m.group) {
                    tracing::warn!(server_says = ?c.server_group, manifest = %m.group, "the NatNet server names another multicast group than the manifest: joining the manifest's");
                }
                tracing::info!(group = %m.group, port, interface = %m.interface, "NatNet multicast joined");
                data = Some(join(m, port)?);
            }
            _ => break end,
        }
    };
    let s = c.stats;
    let natnet = counters::NatNetClient {
        connected: c.session.connected,
        body_found: c.session.body.is_some(),
        frames: s.frames,
        gaps: s.gaps,
        frames_lost: s.frames_lost,
        stale: s.stale,
        untracked: s.untracked,
        missing_body: s.missing_body,
        errors: s.errors + c.send_errors,
        foreign: c.foreign,
        jumps: c.gate.jumps,
        acquiring: c.gate.held,
        multicast: data.is_some(),
        workpieces_found: c.session.workpiece_ids.iter().filter(|i| i.is_some()).count() as u64,
        workpieces_sent: c.workpieces_sent,
    };
    counters::write(args, Service::MocapDriver, &counters::Driver { rejections: c.rejections.count, unclocked: c.clock.stamper.unclocked, natnet: Some(natnet), ..Default::default() })?;
    Ok(end)
}
