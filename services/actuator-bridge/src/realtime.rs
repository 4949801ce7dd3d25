//! Real time: each wrench is allocated at once (`step_guarded` raises its safety with the
//! supervisor's view); [`Watchdog`] says when the controller's silence calls for a failsafe
//! frame (`timeout`). Frames go on `hw/actuators`, or on the wire as MAVLink to the flight
//! controller (UDP, or a serial line this process writes and nothing else reads from it),
//! with an arming or failsafe command at each change of what is asked.

use crate::shell::Watchdog;
use omav_flight::BridgeCore;
use omav_flight::Resolved;
use omav_kit::device::DeviceSpec;
use omav_kit::line::{run_on_line, MavLine};
use omav_kit::wire::{bind_local, publish_addr, wait_addr, MavEndpoint, BRIDGE_MAVLINK, COMP_BRIDGE, FC_MAVLINK};
use omav_kit::{counters, drain, open, tick_time, Acks, Out, Ready, Service, ServiceArgs, ServiceError, TOPIC_QOS};
use omav_messages::topics as t;
use omav_messages::HwActuators;
use omav_runtime::{monotonic_ns, run_loop, LineAccess, LoopEnd, RuntimeError, SerialLink, UdpLink};
use std::net::SocketAddr;

/// How often the bridge wakes without an event to check the controller's silence: a fifth
/// of the failsafe's 20 ms bound.
pub const WATCH_INTERVAL: core::time::Duration = core::time::Duration::from_millis(2);

/// Where the frames go. One per process, built once: boxing the endpoint would buy nothing.
#[allow(clippy::large_enum_variant)]
enum Sink {
    Topic(Out<HwActuators>),
    /// The flight controller's MAVLink end over UDP, and the (armed, mode) last asked of it.
    Mavlink {
        link: UdpLink,
        fc: SocketAddr,
        mav: MavEndpoint,
        asked: (u8, u8),
    },
    /// The flight controller on a serial line this process writes (`omav_kit::line`): the
    /// line's end is lent to each step by the loop. Also the companion's heartbeat, every
    /// [`COMPANION_HEARTBEAT_NS`] (the IMU driver only reads the line).
    Serial {
        mav: MavEndpoint,
        asked: (u8, u8),
        hb_at: u64,
    },
}

/// The flight controller's MAVLink system and component: where the commands go.
const FC_IDS: (u8, u8) = (omav_kit::wire::SYSTEM_ID as u8, omav_kit::wire::COMP_FC);

/// The companion's heartbeat period on a serial line (ns).
pub const COMPANION_HEARTBEAT_NS: u64 = 1_000_000_000;

/// A serial line's end for one step: the line if it is open, and its state.
type LineIo<'a> = Option<(Option<&'a SerialLink>, &'a mut MavLine)>;

impl Sink {
    fn send(&mut self, hw: HwActuators, io: &mut LineIo<'_>) -> Result<(), RuntimeError> {
        match self {
            Sink::Topic(o) => o.send(hw),
            Sink::Mavlink { link, fc, mav, asked } => {
                // The setpoint first: it carries the hold offset a mode change engages with.
                let mut h = hw;
                h.header.publish_ns = monotonic_ns();
                mav.send(link, &omav_wire::mavlink::actuators_to_mavlink(&h), *fc);
                for c in omav_wire::mavlink::commands_for(*asked, (hw.armed, hw.fc_mode)) {
                    mav.send(link, &omav_wire::mavlink::command_long(c, FC_IDS), *fc);
                }
                *asked = (hw.armed, hw.fc_mode);
                Ok(())
            }
            Sink::Serial { mav, asked, .. } => {
                let Some((Some(l), line)) = io else {
                    // The line is down: the frame is lost, counted.
                    mav.send_errors += 1;
                    return Ok(());
                };
                let mut h = hw;
                h.header.publish_ns = monotonic_ns();
                line.send(l, mav, &omav_wire::mavlink::actuators_to_mavlink(&h));
                for c in omav_wire::mavlink::commands_for(*asked, (hw.armed, hw.fc_mode)) {
                    line.send(l, mav, &omav_wire::mavlink::command_long(c, FC_IDS));
                }
                *asked = (hw.armed, hw.fc_mode);
                Ok(())
            }
        }
    }

    /// What a serial sink sends on its own: the companion's heartbeat; and after the line
    /// reopened, the (armed, mode) is asked again (the flight controller may have rebooted).
    fn housekeeping(&mut self, io: &mut LineIo<'_>, now: u64) {
        if let (Sink::Serial { mav, asked, hb_at }, Some((l, line))) = (self, io) {
            match l {
                Some(l) if now.saturating_sub(*hb_at) >= COMPANION_HEARTBEAT_NS => {
                    *hb_at = now;
                    line.send(l, mav, &omav_wire::mavlink::companion_heartbeat());
                }
                Some(_) => {}
                None => *asked = (u8::MAX, u8::MAX),
            }
        }
    }
}

pub fn run(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = Service::ActuatorBridge.name();
    let (p, wake) = open(args, me)?;
    let mut core = BridgeCore::new(res);
    core.operator = omav_kit::initial_operator_phase(args);
    let mut phase_known = !(args.operator && args.restart > 0);
    let mut s_cw = p.subscriber(&t::CONTROL_WRENCH, &TOPIC_QOS)?;
    let mut s_mode = p.subscriber(&t::SYSTEM_MODE, &TOPIC_QOS)?;
    let mut line = None;
    let mut sink = match (args.mavlink_device(), args.source.wired()) {
        (Some(DeviceSpec::MavlinkSerial { path, baud }), _) => {
            omav_kit::line::wait_for_rig_line(path, &args.run_dir)?;
            line = Some(MavLine::new(DeviceSpec::tty_path(path, &args.run_dir), *baud, LineAccess::Write));
            Sink::Serial { mav: MavEndpoint::new(COMP_BRIDGE, omav_kit::wire::signing(args, omav_kit::wire::LINK_ID_BRIDGE)?), asked: (u8::MAX, u8::MAX), hb_at: 0 }
        }
        (Some(DeviceSpec::MavlinkUdp { addr }), _) => {
            let link = omav_kit::wire::bind_towards(*addr)?;
            Sink::Mavlink { link, fc: *addr, mav: MavEndpoint::new(COMP_BRIDGE, omav_kit::wire::signing(args, omav_kit::wire::LINK_ID_BRIDGE)?), asked: (u8::MAX, u8::MAX) }
        }
        (_, true) => {
            let link = bind_local()?;
            // The flight controller takes setpoints from this socket only.
            publish_addr(&args.run_dir, BRIDGE_MAVLINK, link.local_addr()?)?;
            Sink::Mavlink {
                link,
                fc: wait_addr(&args.run_dir, FC_MAVLINK)?,
                mav: MavEndpoint::new(COMP_BRIDGE, omav_kit::wire::signing(args, omav_kit::wire::LINK_ID_BRIDGE)?),
                asked: (u8::MAX, u8::MAX),
            }
        }
        (_, false) => Sink::Topic(Out::new(&p, &t::HW_ACTUATORS, &TOPIC_QOS, false, me)?),
    };
    let mut o_cmd = Out::new(&p, &t::ACTUATORS_COMMAND, &TOPIC_QOS, false, me)?;
    let mut acks = Acks::new(&p, Service::ActuatorBridge.id(), me)?;
    let mut ready = Ready::default();
    let dt_ns = (1e9 / res.plant.integration.rate_hz).round() as u64;
    let mut dog = Watchdog::new((1e9 / res.scenario.control_rate_hz).round() as u64);
    let mut safety = 0u8;
    let mut body = |mut io: LineIo<'_>| -> Result<bool, RuntimeError> {
        ready.poke(&mut acks)?;
        drain(&mut s_mode, |m| {
            dog.on_mode(m.reason);
            core.operator = m.operator;
            phase_known = true;
        })?;
        if !phase_known {
            // Restarted in an operated set: on the ground (DISARMED) a frame would spin the
            // rotors, in the air none makes the flight controller hold (its offboard-loss
            // timeout, as for the bridge's death): nothing is sent until the next system/mode
            // says which (≤ 100 ms).
            while s_cw.receive()?.is_some() {}
            return Ok(true);
        }
        let now = monotonic_ns();
        sink.housekeeping(&mut io, now);
        let mut got = false;
        while let Some(cw) = s_cw.receive()? {
            ready.seen = true;
            got = true;
            dog.on_wrench(cw.header.stamp_ns, now);
            let b = core.step_guarded(tick_time(res, cw.header.stamp_ns / dt_ns), cw.header.stamp_ns, &cw, dog.supervisor_lost);
            if let Some(hw) = b.hw {
                sink.send(hw, &mut io)?;
            }
            o_cmd.send(b.command)?;
            note_safety(&mut safety, b.command.safety);
        }
        // The controller silent past its timeout, or the supervisor says it is gone: the
        // flight controller holds, frame by frame at the control rate.
        if let Some(stamp) = dog.poll(now, got) {
            if let Some(b) = core.timeout(tick_time(res, stamp / dt_ns), stamp, dog.supervisor_lost) {
                if let Some(hw) = b.hw {
                    sink.send(hw, &mut io)?;
                }
                o_cmd.send(b.command)?;
                note_safety(&mut safety, b.command.safety);
            }
        }
        Ok(true)
    };
    let end = match line.as_mut() {
        Some(line) => run_on_line(&wake, line, WATCH_INTERVAL, |l, line| body(Some((l, line))))?,
        None => run_loop(&wake, WATCH_INTERVAL, || body(None))?,
    };
    let mavlink = match &sink {
        Sink::Mavlink { mav, .. } => Some(mav.counters()),
        Sink::Serial { mav, .. } => Some(omav_kit::counters::Mavlink { serial: line.as_ref().map(|l| l.counters), ..mav.counters() }),
        Sink::Topic(_) => None,
    };
    counters::write(args, Service::ActuatorBridge, &counters::Bridge { rejections: core.rejections, mavlink })?;
    Ok(end)
}

/// Logs a change of the bridge's safety state (a transition: rare, never steady state).
fn note_safety(last: &mut u8, now: u8) {
    if *last != now {
        tracing::warn!(service = "actuator-bridge", from = *last, to = now, "bridge safety state {} -> {}", *last, now);
        *last = now;
    }
}
