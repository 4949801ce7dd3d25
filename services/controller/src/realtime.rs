//! Real time: the inputs are taken as they arrive and [`Trigger`] says when to step; the
//! step is `step_guarded`, which holds (and asks the flight controller to hold) when an input
//! is lost. The loop also wakes every [`WATCH_INTERVAL`] to notice a silence.

use crate::shell::{Inputs, Trigger, ESTIMATE_TIMEOUT_NS, SETPOINT_TIMEOUT_NS};
use omav_flight::Resolved;
use omav_flight::{ControllerCore, Freshness};
use omav_kit::{drain, open, Acks, Out, Ready, Service, ServiceArgs, ServiceError, TOPIC_QOS};
use omav_messages::topics as t;
use omav_messages::{lost, EstimateState, ReferenceSetpoint, SimTruth};
use omav_runtime::{monotonic_ns, run_loop, LoopEnd};

/// How often the controller wakes without an event to check its inputs' age: a fifth of the
/// failsafe's 20 ms bound.
pub const WATCH_INTERVAL: core::time::Duration = core::time::Duration::from_millis(2);

pub fn run(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = Service::Controller.name();
    let (p, wake) = open(args, me)?;
    let mut core = ControllerCore::new(res);
    let mut s_est = p.subscriber(&t::ESTIMATE_STATE, &TOPIC_QOS)?;
    let mut s_sp = p.subscriber(&t::REFERENCE_SETPOINT, &TOPIC_QOS)?;
    let mut s_truth = p.subscriber(&t::SIM_TRUTH, &TOPIC_QOS)?;
    let mut s_js = p.subscriber(&t::ARM_JOINT_STATE, &TOPIC_QOS)?;
    let mut s_mode = p.subscriber(&t::SYSTEM_MODE, &TOPIC_QOS)?;
    let mut o_cw = Out::new(&p, &t::CONTROL_WRENCH, &TOPIC_QOS, false, me)?;
    let mut acks = Acks::new(&p, Service::Controller.id(), me)?;
    let mut ready = Ready::default();
    let (mut est, mut truth, mut sp): (Option<EstimateState>, Option<SimTruth>, Option<ReferenceSetpoint>) = (None, None, None);
    let mut trigger = Trigger::new((1e9 / res.scenario.control_rate_hz).round() as u64);
    // Arrival times (monotonic) of the newest estimate and setpoint.
    let (mut est_at, mut sp_at) = (None::<u64>, None::<u64>);
    let (mut supervisor_lost, mut safety) = (0u32, 0u8);
    let mut phase = omav_kit::initial_operator_phase(args);
    let end = run_loop(&wake, WATCH_INTERVAL, || {
        ready.seen = sp.is_some();
        ready.poke(&mut acks)?;
        let now = monotonic_ns();
        let mut new_sp = false;
        drain(&mut s_sp, |s| {
            sp = Some(s);
            new_sp = true;
            sp_at = Some(now);
        })?;
        let mut new_est = None;
        drain(&mut s_est, |e| new_est = Some(e))?;
        drain(&mut s_truth, |x| truth = Some(x))?;
        drain(&mut s_js, |j| core.on_joint_state(&j))?;
        let mut mode_changed = false;
        drain(&mut s_mode, |m| {
            mode_changed |= m.reason != supervisor_lost || m.operator != phase;
            supervisor_lost = m.reason;
            phase = m.operator;
        })?;
        if new_est.is_some() {
            est = new_est;
            est_at = Some(now);
        }
        let fresh = Freshness {
            now_mono_ns: now,
            estimate_stale: est_at.is_some_and(|a| now.saturating_sub(a) > ESTIMATE_TIMEOUT_NS),
            setpoint_stale: sp_at.is_some_and(|a| now.saturating_sub(a) > SETPOINT_TIMEOUT_NS),
            supervisor_lost,
            operator: phase,
        };
        let inputs = Inputs {
            now_ns: now,
            new_estimate: new_est.map(|e| e.header.stamp_ns),
            have_estimate: est.is_some(),
            setpoint: sp.map(|s| s.header.stamp_ns),
            new_setpoint: new_sp,
            estimate_lost: fresh.estimate_stale || supervisor_lost & lost::ESTIMATE != 0,
            setpoint_stale: fresh.setpoint_stale,
            mode_changed,
        };
        if let (Some(stamp), Some(s)) = (trigger.decide(&inputs), sp.as_ref()) {
            let (cw, _) = core.step_guarded(stamp, est.as_ref(), truth.as_ref(), s, &fresh);
            if cw.safety != safety {
                // A transition of the failsafe (rare): logged, never in steady state.
                tracing::warn!(service = me, safety = cw.safety, lost = cw.lost, "controller safety state {} -> {}", safety, cw.safety);
                safety = cw.safety;
            }
            o_cw.send(cw)?;
        }
        Ok(true)
    })?;
    Ok(end)
}
