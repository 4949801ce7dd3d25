//! Real time: the plant ticks on CLOCK_MONOTONIC at its rate ([`TickClock`]) and stamps each
//! raw frame's `origin_ns` with the monotonic time it left; it applies the newest actuator
//! frame at the next tick and measures the end-to-end latency on every frame the flight
//! controller flies (now − the origin of the newest sample behind it).

use crate::devices::{DynamixelServos, EthercatWire, NatNetServer};
use omav_experiment::{control_period, flight, joint_state, plant_config, plant_control_inputs, Resolved};
use omav_kit::clock::TickClock;
use omav_kit::device::{DeviceSpec, RigAction, RigDevice, RigFault};
use omav_kit::wire::{bind_local, publish_addr, try_addr, MavEndpoint, Peer, BRIDGE_MAVLINK, COMP_BRIDGE, COMP_FC, COMP_IMU_DRIVER, FC_MAVLINK, IMU_DRIVER_MAVLINK, SYSTEM_ID};
use omav_kit::{counters, drain, open, tick_time, Out, Service, ServiceArgs, ServiceError, ServiceId, ACK_QOS, READY_TICK, TOPIC_QOS};
use omav_messages::topics as t;
use omav_messages::{Header, HwActuators, ReferenceSetpoint, Validate};
use omav_plant::Plant;
use omav_runtime::{monotonic_ns, LineRead, LoopEnd, RawLink, RuntimeError, SerialLink, UdpLink};
use omav_wire::mavlink as mav;
use omav_wire::mavlink::stream::StreamDeframer;

/// The plant's backstop wake-up: its ticks wake it by a timer armed at the next one's time
/// (`omav_runtime::TickTimer`: the WaitSet's own interval is whole milliseconds, and with a
/// 100 µs interval the ticks started up to a millisecond late); an actuator frame wakes it at
/// once, so the latency it measures is not held up by its own sleep.
const PLANT_INTERVAL: core::time::Duration = core::time::Duration::from_millis(50);
/// The flight controller's heartbeat period (ns); it also goes out at once on a mode change.
const FC_HEARTBEAT_NS: u64 = 100_000_000;

/// The sockets the plant's WaitSet wakes on in wire mode: the flight controller's MAVLink
/// endpoint (a UDP socket, or the master of a pseudo-terminal pair: `--device
/// mavlink:serial:PATH:BAUD` links its slave at PATH, the tty the IMU driver and the bridge
/// open), and the Rokubi's UDP virtual wire or raw socket.
struct WireLinks {
    fc: Option<UdpLink>,
    fc_line: Option<SerialLink>,
    /// The delta arm's servos' bus (the rig's, `--device dynamixel:serial:`).
    arm_line: Option<SerialLink>,
    ecat_udp: Option<UdpLink>,
    ecat_raw: Option<RawLink>,
}

/// The plant's devices on the wire (`run.source = "sim-wire"`).
struct Wire {
    /// The flight controller's MAVLink codec; its companions (the IMU driver, the bridge),
    /// pinned from their address files as they appear (nothing else is taken); and whether
    /// the IMU driver's heartbeat has asked for the telemetry yet.
    mav: MavEndpoint,
    /// What the pseudo-terminal's master reads, deframed.
    deframer: StreamDeframer,
    /// Frames the line's queue did not take whole (nobody reading the tty yet).
    line_short_writes: u64,
    peers: Vec<Peer>,
    imu_peer: Option<std::net::SocketAddr>,
    hb_at: u64,
    hb_mode: u8,
    ecat: EthercatWire,
    natnet: NatNetServer,
    arm: Option<DynamixelServos>,
    rejections: u64,
    arm_commands: u64,
    /// DO_SET_MODE commands taken, and commands this flight controller does not support.
    mode_commands: u64,
    unsupported_commands: u64,
    /// The hold offset of the newest setpoint: what a DO_SET_MODE to HOLD engages with.
    hold_offset: [f64; 3],
    /// The rig puts noise on the flight controller's line: bytes that are not frames before
    /// each frame (a wrong baud rate, a bad cable), from a fixed-seed generator.
    noise: bool,
    noise_rng: u32,
    pub noise_bytes: u64,
}

/// Noise bytes the rig writes before each frame while `noise` is on.
const NOISE_BYTES_PER_FRAME: usize = 24;

impl Wire {
    fn start(res: &Resolved, args: &ServiceArgs) -> Result<(WireLinks, Self), ServiceError> {
        let (fc, fc_line) = match args.mavlink_device() {
            Some(DeviceSpec::MavlinkSerial { path, .. }) => (None, Some(device_pty(&DeviceSpec::tty_path(path, &args.run_dir), "the flight controller")?)),
            Some(other) => {
                return Err(ServiceError::Peer(format!(
                    "plant: --device {other}: the plant's flight controller plays on a pseudo-terminal (mavlink:serial:PATH:BAUD) or on the loopback (no --device)"
                )))
            }
            None => {
                let fc = bind_local()?;
                publish_addr(&args.run_dir, FC_MAVLINK, fc.local_addr()?)?;
                (Some(fc), None)
            }
        };
        let (ecat_udp, ecat_raw, ecat) = match &args.ethercat_interface {
            Some(iface) => {
                let raw =
                    RawLink::open(iface, omav_wire::ethercat::ETHERTYPE).map_err(|source| ServiceError::Wire { what: format!("EtherCAT on {iface} (a raw socket needs CAP_NET_RAW)"), source })?;
                (None, Some(raw), EthercatWire::new(4711))
            }
            None => {
                let (l, w) = EthercatWire::start(&args.run_dir, 4711)?;
                (Some(l), None, w)
            }
        };
        // The world's bodies are rigid bodies of Motive's, by their names: the set's client
        // finds the task's workpieces among them.
        let bodies: Vec<(&str, [f64; 3], [f64; 4])> = res.scenario.bodies.iter().map(|b| (b.name.as_str(), b.position_w_m, b.q_wp)).collect();
        let natnet = NatNetServer::start(&args.run_dir, args.natnet_device(), &bodies)?;
        let (arm_line, arm) = match args.dynamixel_device() {
            Some(_) if matches!(omav_models::Arm::new(&res.arm).kind, omav_models::ArmKind::Stick(_)) => {
                return Err(ServiceError::Peer("plant: --device dynamixel:serial: names the arm's servos' bus, and the task's tool is the stick (no joints)".into()))
            }
            Some((path, _)) => (Some(device_pty(&DeviceSpec::tty_path(path, &args.run_dir), "the arm's servos")?), Some(DynamixelServos::new(&omav_drivers::arm_bus::ARM_SERVO_IDS))),
            None => (None, None),
        };
        Ok((
            WireLinks { fc, fc_line, arm_line, ecat_udp, ecat_raw },
            Self {
                mav: MavEndpoint::new(COMP_FC, omav_kit::wire::signing(args, omav_kit::wire::LINK_ID_FC)?),
                deframer: StreamDeframer::new(),
                line_short_writes: 0,
                peers: Vec::with_capacity(2),
                imu_peer: None,
                hb_at: 0,
                hb_mode: u8::MAX,
                ecat,
                natnet,
                arm,
                rejections: 0,
                arm_commands: 0,
                mode_commands: 0,
                unsupported_commands: 0,
                hold_offset: [0.0; 3],
                noise: false,
                noise_rng: 0x9E37_79B9,
                noise_bytes: 0,
            },
        ))
    }
}

/// Pins the companions whose address files have appeared since the last call.
fn pin_peers(peers: &mut Vec<Peer>, run_dir: &std::path::Path) -> Result<(), RuntimeError> {
    for (file, component_id) in [(IMU_DRIVER_MAVLINK, COMP_IMU_DRIVER), (BRIDGE_MAVLINK, COMP_BRIDGE)] {
        if peers.iter().any(|p| p.component_id == component_id) {
            continue;
        }
        if let Some(addr) = try_addr(run_dir, file).map_err(|e| RuntimeError::Io { topic: "mavlink", reason: e.to_string() })? {
            peers.push(Peer { addr, system_id: SYSTEM_ID, component_id });
        }
    }
    Ok(())
}

impl Wire {
    /// Answers the requests and frames that arrived; applies the actuator frames.
    fn serve(&mut self, links: &WireLinks, run_dir: &std::path::Path, plant: &mut Plant, hist: &mut omav_runtime::Histogram) -> Result<(), RuntimeError> {
        self.natnet.serve()?;
        if let Some(l) = &links.ecat_udp {
            self.ecat.serve(l, run_dir)?;
        }
        if let Some(r) = &links.ecat_raw {
            self.ecat.serve_raw(r)?;
        }
        if let (Some(arm), Some(line)) = (self.arm.as_mut(), links.arm_line.as_ref()) {
            // The servos with their torque on move to their goals; limp, the arm stays.
            if let Some(goals) = arm.serve(line)? {
                plant.set_arm_joint_targets(&goals);
            }
        }
        loop {
            let (h, m, from) = match (&links.fc, &links.fc_line) {
                (Some(fc), _) => match self.mav.recv_learning(fc, &mut self.peers, |p| pin_peers(p, run_dir))? {
                    Some((h, m, i)) => (h, m, Some(self.peers[i].addr)),
                    None => break,
                },
                (None, Some(line)) => match self.line_frame(line)? {
                    Some((h, m)) => (h, m, None),
                    None => break,
                },
                (None, None) => break,
            };
            if let Some(a) = mav::actuators_from_mavlink(&m) {
                // The same checks the topic's subscriber makes: a NaN never reaches the rotors.
                if a.validate().is_err() {
                    self.rejections += 1;
                    continue;
                }
                self.hold_offset = a.hold_offset_w_m;
                fly(plant, &a, hist);
            } else if let Some(c) = mav::fc_command_of(&m) {
                // Answered as a flight controller answers: COMMAND_ACK with the result.
                let (id, result) = match c {
                    // Arming travels in the setpoint's `armed` too (the flight controller
                    // arms on the frame that asks for it); counted.
                    Ok(mav::FcCommand::Arm(_)) => {
                        self.arm_commands += 1;
                        (mav::MAV_CMD_COMPONENT_ARM_DISARM, mav::MAV_RESULT_ACCEPTED)
                    }
                    Ok(mav::FcCommand::SetMode(mode)) => {
                        self.mode_commands += 1;
                        plant.fc_command(mode, &self.hold_offset);
                        (mav::MAV_CMD_DO_SET_MODE, mav::MAV_RESULT_ACCEPTED)
                    }
                    Err(id) => {
                        self.unsupported_commands += 1;
                        (id, mav::MAV_RESULT_UNSUPPORTED)
                    }
                };
                let to = self.imu_peer;
                self.send_fc(links, &mav::command_ack(id, result), to);
            } else if h.component_id == COMP_IMU_DRIVER {
                self.imu_peer = from; // its heartbeat: the telemetry may go
            }
        }
        Ok(())
    }

    /// The next frame from a companion on the pseudo-terminal: a line has no sender
    /// address, so the ids are the pin (the IMU driver's and the bridge's).
    fn line_frame(&mut self, line: &SerialLink) -> Result<Option<(mav::MavHeader, mav::MavMessage)>, RuntimeError> {
        loop {
            if let Some((h, m)) = self.mav.next_in(&mut self.deframer) {
                if h.system_id != SYSTEM_ID || (h.component_id != COMP_IMU_DRIVER && h.component_id != COMP_BRIDGE) {
                    self.mav.foreign += 1;
                    continue;
                }
                return Ok(Some((h, m)));
            }
            match line.read(self.deframer.space()).map_err(|e| RuntimeError::Io { topic: "mavlink pty", reason: e.to_string() })? {
                LineRead::Bytes(n) => self.deframer.filled(n),
                // The master keeps its slave open: it never hangs up.
                LineRead::Empty | LineRead::HungUp => return Ok(None),
            }
        }
    }

    /// Sends a frame of the flight controller's on its link.
    fn send_fc(&mut self, links: &WireLinks, msg: &mav::MavMessage, to: Option<std::net::SocketAddr>) {
        match (&links.fc, &links.fc_line, to) {
            (Some(fc), _, Some(to)) => self.mav.send(fc, msg, to),
            (None, Some(line), _) => {
                if self.noise {
                    let mut junk = [0u8; NOISE_BYTES_PER_FRAME];
                    for b in junk.iter_mut() {
                        // xorshift: what a receiver at the wrong rate reads is as good as random,
                        // start bytes included.
                        self.noise_rng ^= self.noise_rng << 13;
                        self.noise_rng ^= self.noise_rng >> 17;
                        self.noise_rng ^= self.noise_rng << 5;
                        *b = (self.noise_rng >> 8) as u8;
                    }
                    if let Ok(n) = line.write(&junk) {
                        self.noise_bytes += n as u64;
                    }
                }
                let (len, wrote) = {
                    let f = self.mav.frame(msg);
                    (f.len(), line.write(f))
                };
                if !matches!(wrote, Ok(n) if n == len) {
                    self.line_short_writes += 1;
                    self.mav.send_errors += 1;
                }
            }
            _ => {}
        }
    }

    /// The flight controller's telemetry of this tick: HIGHRES_IMU, and its heartbeat.
    fn telemetry(&mut self, links: &WireLinks, imu: Option<&omav_messages::HwImu>, fc_mode: u8, origin: u64) {
        // On UDP, no companion has said where yet; a serial line has one place to send to.
        let to = self.imu_peer;
        if to.is_none() && links.fc_line.is_none() {
            return;
        }
        if let Some(m) = imu {
            self.send_fc(links, &mav::imu_to_mavlink(m), to);
        }
        if fc_mode != self.hb_mode || origin.saturating_sub(self.hb_at) >= FC_HEARTBEAT_NS {
            self.hb_mode = fc_mode;
            self.hb_at = origin;
            self.send_fc(links, &mav::heartbeat(fc_mode, true), to);
        }
    }
}

/// A device's end (`what`: whose) of a new pseudo-terminal pair, its slave linked at `at`
/// (the tty the set's services open). A link that is there already (a planted one, a dead
/// run's) is refused: the set must open this run's line. (The rig removes its own link when
/// it unplugs the device.)
fn device_pty(at: &std::path::Path, what: &str) -> Result<SerialLink, ServiceError> {
    let (master, slave) = SerialLink::pty().map_err(|e| ServiceError::Wire { what: format!("{what}'s pseudo-terminal"), source: std::io::Error::other(e) })?;
    std::os::unix::fs::symlink(&slave, at).map_err(|source| ServiceError::File { path: at.to_path_buf(), source })?;
    tracing::info!(tty = %slave.display(), link = %at.display(), "{what} on a pseudo-terminal");
    Ok(master)
}

/// Applies an actuator frame; frames the flight controller flies with a new sample behind
/// them are timed ([`HwActuators::timed_origin_ns`]: before the estimator runs, on a held
/// estimate, or in a failsafe there is no sample a frame answers).
fn fly(plant: &mut Plant, h: &HwActuators, hist: &mut omav_runtime::Histogram) {
    if let Some(origin) = h.timed_origin_ns() {
        hist.add_ns(monotonic_ns().saturating_sub(origin));
    }
    plant.set_actuators(h);
}

pub fn run(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = Service::Plant.name();
    let (p, wake) = open(args, me)?;
    let mut plant = Plant::new(&plant_config(res, args.seed)).map_err(|e| ServiceError::core(Service::Plant, e))?;
    let mut o_clock = Out::new(&p, &t::SIM_CLOCK, &TOPIC_QOS, false, me)?;
    let mut o_ft = Out::new(&p, &t::HW_FT, &TOPIC_QOS, false, me)?;
    let mut o_imu = Out::new(&p, &t::HW_IMU, &TOPIC_QOS, false, me)?;
    let mut o_mocap = Out::new(&p, &t::HW_MOCAP, &TOPIC_QOS, false, me)?;
    let mut o_truth = Out::new(&p, &t::SIM_TRUTH, &TOPIC_QOS, false, me)?;
    let mut o_js = Out::new(&p, &t::ARM_JOINT_STATE, &TOPIC_QOS, false, me)?;
    let mut s_ack = p.subscriber(&t::SIM_ACK, &ACK_QOS)?;
    let mut s_hw = p.subscriber(&t::HW_ACTUATORS, &TOPIC_QOS)?;
    let mut s_sp = p.subscriber(&t::REFERENCE_SETPOINT, &TOPIC_QOS)?;
    let (wire_links, mut wire) = match args.source.wired() {
        true => Wire::start(res, args).map(|(l, w)| (Some(l), Some(w)))?,
        false => (None, None),
    };
    let arm = omav_models::Arm::new(&res.arm);
    let period = control_period(res);
    let n = (args.duration_s.unwrap_or(res.scenario.duration_s) * res.plant.integration.rate_hz).round() as u64;
    let schedule = res.scenario.virtual_disturbance.clone();
    let all_ready =
        [ServiceId::FtDriver, ServiceId::ImuDriver, ServiceId::MocapDriver, ServiceId::Ekf, ServiceId::Trajectory, ServiceId::Controller, ServiceId::Bridge, ServiceId::Recorder, ServiceId::Collector]
            .iter()
            .fold(0, |a, s| a | s.bit());
    let mut ready = 0u32;
    let supervisor = omav_runtime::parent_pid();
    let mut hist = omav_runtime::Histogram::new();
    let mut clock = TickClock::new((1e9 / res.plant.integration.rate_hz).round() as u64);
    let mut arm_rejections = 0u64;
    let mut tally = counters::TruthTally::default();
    let mut sp_last: Option<ReferenceSetpoint> = None;
    // The rig's unplugs, in order: the next one to begin, and the ones under way.
    let mut unplugs: Vec<(RigFault, bool)> = args.rig_faults.iter().map(|u| (*u, false)).collect();
    let mut unplugged: Vec<counters::RigFaultDone> = Vec::with_capacity(unplugs.len());
    let mut fc_loss_ns: Vec<u64> = Vec::with_capacity(counters::MAX_FC_LOSS_TIMES);
    let fc_tty = match args.mavlink_device() {
        Some(DeviceSpec::MavlinkSerial { path, .. }) => Some(DeviceSpec::tty_path(path, &args.run_dir)),
        _ => None,
    };
    let mut wire_links = wire_links;
    let timer = omav_runtime::TickTimer::new().map_err(|e| RuntimeError::Io { topic: "timer", reason: e.to_string() })?;
    let end = loop {
        // The flight controller's line unplugged or put back: the loop is rebuilt without or
        // with it (its WaitSet holds the line's descriptor).
        let mut replug: Option<bool> = None;
        // The NatNet command socket is read at each wake-up (its requests are rare); only the
        // flight controller's link and the EtherCAT wire wake the plant.
        let links: Vec<&UdpLink> = wire_links.iter().flat_map(|l| l.fc.iter().chain(l.ecat_udp.iter())).collect();
        let raw = wire_links.as_ref().and_then(|l| l.ecat_raw.as_ref());
        let serial: Vec<&SerialLink> = wire_links.iter().flat_map(|l| l.fc_line.iter().chain(l.arm_line.iter())).collect();
        let end = omav_runtime::run_loop_on(&wake, omav_runtime::IoSources { udp: &links, raw, serial: &serial, timer: Some(&timer), doorbell: None }, PLANT_INTERVAL, || {
            if let (Some(w), Some(l)) = (wire.as_mut(), wire_links.as_ref()) {
                w.serve(l, &args.run_dir, &mut plant, &mut hist)?;
            }
            drain(&mut s_ack, |a| {
                if a.tick == READY_TICK {
                    ready |= 1u32.checked_shl(a.service as u32).unwrap_or(0)
                }
            })?;
            if !args.rig && ready & all_ready != all_ready {
                // The supervisor (its collector is one of the acks) died before the run began:
                // nobody will start it, and the set would wait for ever. The plant ends; the
                // others follow it (omav_kit's orphan rule).
                if omav_runtime::parent_pid() != supervisor {
                    tracing::error!(service = me, "the supervisor died before the run began: ending");
                    return Ok(false);
                }
                return Ok(true);
            }
            // What arrived: the latest actuator frame is applied at the next tick.
            drain(&mut s_hw, |h| fly(&mut plant, &h, &mut hist))?;
            drain(&mut s_sp, |s| sp_last = Some(s))?;
            while clock.due(monotonic_ns()) {
                let k = clock.k;
                let t = tick_time(res, k);
                for (u, active) in unplugs.iter_mut() {
                    let (begins, ends) = (!*active && t >= u.at_s && t < u.at_s + u.for_s, *active && t >= u.at_s + u.for_s);
                    if !(begins || ends) {
                        continue;
                    }
                    *active = begins;
                    let (fault, device) = (u.to_arg(), u.device.name());
                    if begins {
                        tracing::warn!(fault, at_s = t, "rig: fault begins");
                        unplugged.push(counters::RigFaultDone { fault, device: device.into(), from_s: t, to_s: None, from_ns: monotonic_ns(), to_ns: None });
                    } else {
                        tracing::warn!(fault, at_s = t, "rig: fault ends");
                        if let Some(x) = unplugged.iter_mut().rev().find(|x| x.fault == fault && x.to_s.is_none()) {
                            x.to_s = Some(t);
                            x.to_ns = Some(monotonic_ns());
                        }
                    }
                    let Some(w) = wire.as_mut() else { continue };
                    match (u.action, u.device) {
                        (RigAction::Unplug, RigDevice::Fc) => {
                            replug = Some(ends);
                            return Ok(false);
                        }
                        (RigAction::Unplug, RigDevice::Mocap) => w.natnet.paused = begins,
                        (RigAction::Unplug, RigDevice::Ft) => w.ecat.unplugged = begins,
                        (RigAction::Noise, _) => w.noise = begins,
                    }
                }
                if let Some(arm) = wire.as_mut().and_then(|w| w.arm.as_mut()) {
                    // The servos' encoders (the plant models no joint rates: 0).
                    arm.set_present(&plant.joint_encoders_rad(), &[0.0; 3]);
                }
                let out = plant.outputs();
                let stamp = out.clock.header.stamp_ns;
                let origin = monotonic_ns();
                let with_origin = |mut h: Header| {
                    h.origin_ns = origin;
                    h
                };
                if let Some(mut m) = out.ft {
                    m.header = with_origin(m.header);
                    match wire.as_mut() {
                        Some(w) => w.ecat.set_reading(&m),
                        None => o_ft.send(m)?,
                    }
                }
                let imu = out.imu.map(|mut m| {
                    m.header = with_origin(m.header);
                    m
                });
                match (wire.as_mut(), wire_links.as_ref(), imu) {
                    (Some(w), Some(l), imu) => w.telemetry(l, imu.as_ref(), plant.fc.mode, origin),
                    (None, _, Some(m)) => o_imu.send(m)?,
                    _ => {}
                }
                if let Some(mut m) = out.mocap {
                    m.header = with_origin(m.header);
                    match wire.as_mut() {
                        Some(w) => w.natnet.send(&m, origin),
                        None => o_mocap.send(m)?,
                    }
                }
                let mut tr = out.truth;
                tally.add(&tr, 1.0 / res.plant.integration.rate_hz);
                tr.header = with_origin(tr.header);
                o_truth.send(tr)?;
                if k.is_multiple_of(period) {
                    let mut js = joint_state(&plant, k / period + 1, stamp);
                    js.header = with_origin(js.header);
                    o_js.send(js)?;
                    let (d_v, tau_v) = flight::virtual_at(&schedule, tick_time(res, k));
                    if let Some(sp) = &sp_last {
                        arm_rejections += plant_control_inputs(&mut plant, &arm, sp, &d_v, &tau_v) as u64;
                    }
                }
                let mut c = out.clock;
                c.header = with_origin(c.header);
                o_clock.send(c)?;
                let losses = plant.fc.offboard_losses;
                plant.advance();
                if plant.fc.offboard_losses != losses && fc_loss_ns.len() < counters::MAX_FC_LOSS_TIMES {
                    fc_loss_ns.push(monotonic_ns());
                }
                clock.advance();
                if clock.k >= n {
                    return Ok(false);
                }
            }
            timer.arm_at(clock.due_ns()).map_err(|e| RuntimeError::Io { topic: "timer", reason: e.to_string() })?;
            Ok(true)
        })?;
        match (replug, fc_tty.as_ref(), wire_links.as_mut()) {
            (Some(false), Some(at), Some(l)) => {
                // Unplugged: the rig's end closes (the set's ends hang up) and the tty's name
                // goes, as a USB device's does.
                l.fc_line = None;
                let _ = std::fs::remove_file(at);
            }
            (Some(true), Some(at), Some(l)) => l.fc_line = Some(device_pty(at, "the flight controller")?),
            (Some(_), _, _) => {} // not on a serial line: nothing to unplug
            (None, _, _) => break end,
        }
    };
    let l = |q| hist.quantile_us(q);
    let w = wire.as_ref();
    counters::write(
        args,
        Service::Plant,
        &counters::Plant {
            arm_rejections,
            ticks: clock.k,
            wall_s: 0.0,
            late_ticks: clock.late_ticks,
            latency_e2e_us: Some(counters::Latency { p50: l(0.5), p90: l(0.9), p99: l(0.99), p999: l(0.999), max: hist.max_us(), samples: hist.n() }),
            collisions: plant.outputs().truth.collisions,
            fc_offboard_losses: plant.fc.offboard_losses,
            fc_offboard_loss_ns: fc_loss_ns,
            mavlink: w.map(|w| counters::Mavlink {
                serial: wire_links.as_ref().and_then(|l| l.fc_line.as_ref()).map(|_| counters::SerialLine {
                    opens: 1,
                    skipped_bytes: w.deframer.skipped_bytes,
                    split_frames: w.deframer.split_frames,
                    short_writes: w.line_short_writes,
                    ..Default::default()
                }),
                ..w.mav.counters()
            }),
            wire_rejections: w.map_or(0, |w| w.rejections),
            fc_arm_commands: w.map_or(0, |w| w.arm_commands),
            fc_mode_commands: w.map_or(0, |w| w.mode_commands),
            fc_unsupported_commands: w.map_or(0, |w| w.unsupported_commands),
            natnet: w.map(|w| counters::NatNetServer { frames_sent: w.natnet.frames_sent, request_errors: w.natnet.errors, clients: w.natnet.clients() as u64, refused: w.natnet.refused }),
            ethercat_subdevice: w.map(|w| counters::Subdevice { link_errors: w.ecat.link_errors, ..counters::Subdevice::of(&w.ecat.device, w.ecat.foreign) }),
            dynamixel_servos: w.and_then(|w| w.arm.as_ref()).map(|a| a.counters()),
            rig_faults: unplugged,
            noise_bytes: w.map_or(0, |w| w.noise_bytes),
            truth: tally.summary(),
        },
    )?;
    Ok(end)
}
