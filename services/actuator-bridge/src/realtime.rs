//! Real time: each wrench is allocated at once (`step_guarded` raises its safety with the
//! supervisor's view); [`Watchdog`] says when the controller's silence calls for a failsafe
//! frame (`timeout`). Frames go on `hw/actuators`, or on the wire as MAVLink to the flight
//! controller, with an arming or failsafe command at each change of what is asked.

use crate::shell::Watchdog;
use omav_flight::BridgeCore;
use omav_flight::Resolved;
use omav_kit::wire::{bind_local, publish_addr, wait_addr, MavEndpoint, BRIDGE_MAVLINK, COMP_BRIDGE, FC_MAVLINK};
use omav_kit::{counters, drain, open, tick_time, Acks, Out, Ready, Service, ServiceArgs, ServiceError, TOPIC_QOS};
use omav_messages::topics as t;
use omav_messages::HwActuators;
use omav_runtime::{monotonic_ns, run_loop, LoopEnd, RuntimeError, UdpLink};
use std::net::SocketAddr;

/// How often the bridge wakes without an event to check the controller's silence: a fifth
/// of the failsafe's 20 ms bound.
pub const WATCH_INTERVAL: core::time::Duration = core::time::Duration::from_millis(2);

/// Where the frames go. One per process, built once: boxing the endpoint would buy nothing.
#[allow(clippy::large_enum_variant)]
enum Sink {
    Topic(Out<HwActuators>),
    /// The flight controller's MAVLink end, and the (armed, mode) last asked of it.
    Mavlink {
        link: UdpLink,
        fc: SocketAddr,
        mav: MavEndpoint,
        asked: (u8, u8),
    },
}

impl Sink {
    fn send(&mut self, hw: HwActuators) -> Result<(), RuntimeError> {
        match self {
            Sink::Topic(o) => o.send(hw),
            Sink::Mavlink { link, fc, mav, asked } => {
                if (hw.armed, hw.fc_mode) != *asked {
                    *asked = (hw.armed, hw.fc_mode);
                    mav.send(link, &omav_wire::mavlink::fc_command(hw.header.stamp_ns, hw.armed == 1, hw.fc_mode, &hw.hold_offset_w_m), *fc);
                }
                let mut h = hw;
                h.header.publish_ns = monotonic_ns();
                mav.send(link, &omav_wire::mavlink::actuators_to_mavlink(&h), *fc);
                Ok(())
            }
        }
    }
}

pub fn run(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = Service::ActuatorBridge.name();
    let (p, wake) = open(args, me)?;
    let mut core = BridgeCore::new(res);
    let mut s_cw = p.subscriber(&t::CONTROL_WRENCH, &TOPIC_QOS)?;
    let mut s_mode = p.subscriber(&t::SYSTEM_MODE, &TOPIC_QOS)?;
    let mut sink = if args.source.wired() {
        let link = bind_local()?;
        // The flight controller takes setpoints from this socket only.
        publish_addr(&args.run_dir, BRIDGE_MAVLINK, link.local_addr()?)?;
        Sink::Mavlink { link, fc: wait_addr(&args.run_dir, FC_MAVLINK)?, mav: MavEndpoint::new(COMP_BRIDGE, omav_kit::wire::signing(args, omav_kit::wire::LINK_ID_BRIDGE)?), asked: (u8::MAX, u8::MAX) }
    } else {
        Sink::Topic(Out::new(&p, &t::HW_ACTUATORS, &TOPIC_QOS, false, me)?)
    };
    let mut o_cmd = Out::new(&p, &t::ACTUATORS_COMMAND, &TOPIC_QOS, false, me)?;
    let mut acks = Acks::new(&p, Service::ActuatorBridge.id(), me)?;
    let mut ready = Ready::default();
    let dt_ns = (1e9 / res.plant.integration.rate_hz).round() as u64;
    let mut dog = Watchdog::new((1e9 / res.scenario.control_rate_hz).round() as u64);
    let mut safety = 0u8;
    let end = run_loop(&wake, WATCH_INTERVAL, || {
        ready.poke(&mut acks)?;
        drain(&mut s_mode, |m| dog.on_mode(m.reason))?;
        let now = monotonic_ns();
        let mut got = false;
        while let Some(cw) = s_cw.receive()? {
            ready.seen = true;
            got = true;
            dog.on_wrench(cw.header.stamp_ns, now);
            let b = core.step_guarded(tick_time(res, cw.header.stamp_ns / dt_ns), cw.header.stamp_ns, &cw, dog.supervisor_lost);
            if let Some(hw) = b.hw {
                sink.send(hw)?;
            }
            o_cmd.send(b.command)?;
            note_safety(&mut safety, b.command.safety);
        }
        // The controller silent past its timeout, or the supervisor says it is gone: the
        // flight controller holds, frame by frame at the control rate.
        if let Some(stamp) = dog.poll(now, got) {
            if let Some(b) = core.timeout(tick_time(res, stamp / dt_ns), stamp, dog.supervisor_lost) {
                if let Some(hw) = b.hw {
                    sink.send(hw)?;
                }
                o_cmd.send(b.command)?;
                note_safety(&mut safety, b.command.safety);
            }
        }
        Ok(true)
    })?;
    let mavlink = match &sink {
        Sink::Mavlink { mav, .. } => Some(mav.counters()),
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
