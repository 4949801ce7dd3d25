//! Lockstep: one frame per wrench (the `hw/actuators` frame first: the plant takes the
//! command's arrival as "everything is in"), ending at the scenario's last control tick.

use omav_flight::BridgeCore;
use omav_flight::{control_period, n_ticks, Resolved};
use omav_kit::{counters, open, tick_time, Acks, Out, Ready, Service, ServiceArgs, ServiceError, IDLE_INTERVAL, TOPIC_QOS};
use omav_messages::topics as t;
use omav_runtime::{run_loop, LoopEnd};

pub fn run(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = Service::ActuatorBridge.name();
    let (p, wake) = open(args, me)?;
    let mut core = BridgeCore::new(res);
    let mut s_cw = p.subscriber(&t::CONTROL_WRENCH, &TOPIC_QOS)?;
    let mut o_hw = Out::new(&p, &t::HW_ACTUATORS, &TOPIC_QOS, args.lockstep, me)?;
    let mut o_cmd = Out::new(&p, &t::ACTUATORS_COMMAND, &TOPIC_QOS, args.lockstep, me)?;
    let mut acks = Acks::new(&p, Service::ActuatorBridge.id(), me)?;
    let mut ready = Ready::default();
    let period = control_period(res);
    let last_control = (n_ticks(res) - 1) / period * period;
    let dt_ns = (1e9 / res.plant.integration.rate_hz).round() as u64;
    let end = run_loop(&wake, IDLE_INTERVAL, || {
        ready.poke(&mut acks)?;
        while let Some(cw) = s_cw.receive()? {
            ready.seen = true;
            let tick = cw.header.stamp_ns / dt_ns;
            let b = core.step(tick_time(res, tick), cw.header.stamp_ns, &cw);
            // The frame first: the plant takes the command's arrival as "everything is in".
            if let Some(hw) = b.hw {
                o_hw.send(hw)?;
            }
            o_cmd.send(b.command)?;
            if tick >= last_control {
                return Ok(false);
            }
        }
        Ok(true)
    })?;
    counters::write(args, Service::ActuatorBridge, &counters::Bridge { rejections: core.rejections, mavlink: None })?;
    Ok(end)
}
