//! `trajectory`: samples the task at the control rate into `reference/setpoint` (and, for a
//! moving arm, `arm/command`). Its one decision, which ticks are control ticks, is the clock's
//! arithmetic; both clock modes run the same loop: lockstep also acknowledges each control
//! tick and ends with the scenario, real time passes the clock's origin on.

use omav_flight::TrajectoryCore;
use omav_flight::{control_period, n_ticks, Resolved};
use omav_kit::{open, tick_time, Acks, Out, Ready, Service, ServiceArgs, ServiceError, IDLE_INTERVAL, TOPIC_QOS};
use omav_messages::topics as t;
use omav_messages::ArmCommand;
use omav_runtime::{run_loop, LoopEnd};

pub fn run(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = Service::Trajectory.name();
    let (p, wake) = open(args, me)?;
    let mut core = TrajectoryCore::new(res);
    let mut s_clock = p.subscriber(&t::SIM_CLOCK, &TOPIC_QOS)?;
    let mut o_sp = Out::new(&p, &t::REFERENCE_SETPOINT, &TOPIC_QOS, args.lockstep, me)?;
    let mut o_arm = Out::new(&p, &t::ARM_COMMAND, &TOPIC_QOS, args.lockstep, me)?;
    let mut acks = Acks::new(&p, Service::Trajectory.id(), me)?;
    let mut ready = Ready::default();
    let moving_arm = !matches!(omav_models::Arm::new(&res.arm).kind, omav_models::ArmKind::Stick(_));
    let (period, n, lockstep) = (control_period(res), n_ticks(res), args.lockstep);
    let end = run_loop(&wake, IDLE_INTERVAL, || {
        ready.poke(&mut acks)?;
        while let Some(c) = s_clock.receive()? {
            ready.seen = true;
            if c.tick % period == 0 {
                let (mut spm, _) = core.step(tick_time(res, c.tick), c.header.stamp_ns);
                if !lockstep {
                    spm.header.origin_ns = c.header.origin_ns;
                }
                o_sp.send(spm)?;
                if moving_arm {
                    o_arm.send(ArmCommand { header: spm.header, tip_target_b_m: spm.tip_target_b_m })?;
                }
                if lockstep {
                    acks.ack(c.tick)?;
                }
            }
            if lockstep && c.tick + 1 == n {
                return Ok(false);
            }
        }
        Ok(true)
    })?;
    Ok(end)
}
