//! Lockstep: a control tick is stepped once the EKF has acknowledged its step of that tick
//! and the tick's setpoint is in; the estimate, truth and joints are the newest.

use omav_flight::ControllerCore;
use omav_flight::{control_period, n_ticks, Resolved};
use omav_kit::{drain, open, Acks, Out, Ready, Service, ServiceArgs, ServiceError, ServiceId, ACK_QOS, IDLE_INTERVAL, TOPIC_QOS};
use omav_messages::topics as t;
use omav_messages::*;
use omav_runtime::{run_loop, LoopEnd};
use std::collections::VecDeque;

/// Clock ticks the controller may have queued before it works through them.
const CLOCK_BACKLOG: usize = 64;

pub fn run(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = Service::Controller.name();
    let (p, wake) = open(args, me)?;
    let mut core = ControllerCore::new(res);
    let mut s_clock = p.subscriber(&t::SIM_CLOCK, &TOPIC_QOS)?;
    let mut s_ack = p.subscriber(&t::SIM_ACK, &ACK_QOS)?;
    let mut s_est = p.subscriber(&t::ESTIMATE_STATE, &TOPIC_QOS)?;
    let mut s_sp = p.subscriber(&t::REFERENCE_SETPOINT, &TOPIC_QOS)?;
    let mut s_truth = p.subscriber(&t::SIM_TRUTH, &TOPIC_QOS)?;
    let mut s_js = p.subscriber(&t::ARM_JOINT_STATE, &TOPIC_QOS)?;
    let mut o_cw = Out::new(&p, &t::CONTROL_WRENCH, &TOPIC_QOS, args.lockstep, me)?;
    let mut acks = Acks::new(&p, Service::Controller.id(), me)?;
    let mut ready = Ready::default();
    let period = control_period(res);
    let n = n_ticks(res);
    let mut clocks: VecDeque<SimClock> = VecDeque::with_capacity(CLOCK_BACKLOG);
    let (mut est, mut truth, mut js, mut sp): (Option<EstimateState>, Option<SimTruth>, Option<ArmJointState>, Option<ReferenceSetpoint>) = (None, None, None, None);
    let mut stepped = false;
    let end = run_loop(&wake, IDLE_INTERVAL, || {
        ready.poke(&mut acks)?;
        drain(&mut s_clock, |c| {
            if c.tick % period == 0 || c.tick + 1 == n {
                clocks.push_back(c)
            }
        })?;
        loop {
            let Some(c) = clocks.front().copied() else { return Ok(true) };
            ready.seen = true;
            let now = c.header.stamp_ns;
            drain(&mut s_ack, |a| stepped |= a.tick == c.tick && a.service == ServiceId::EkfStep as u8)?;
            drain(&mut s_sp, |s| sp = Some(s))?;
            if c.tick % period == 0 {
                if !stepped || sp.is_none_or(|s| s.header.stamp_ns != now) {
                    return Ok(true);
                }
                drain(&mut s_est, |e| est = Some(e))?;
                drain(&mut s_truth, |x| truth = Some(x))?;
                drain(&mut s_js, |j| js = Some(j))?;
                if let Some(j) = &js {
                    core.on_joint_state(j);
                }
                let (cw, _) = core.step(now, est.as_ref(), truth.as_ref(), sp.as_ref().expect("checked above"));
                o_cw.send(cw)?;
            }
            clocks.pop_front();
            stepped = false;
            if c.tick + 1 == n {
                return Ok(false);
            }
        }
    })?;
    Ok(end)
}
