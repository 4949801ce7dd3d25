//! The figures of a process-set run, gathered by the supervisor from the topics: the same
//! [`omav_experiment::Metrics`] `omav experiment` fills, fed with the same messages, so a
//! lockstep run's figures equal the in-process run's.

use crate::{drain, Acks, ServiceArgs, ServiceError, ServiceId, IDLE_INTERVAL, READY_TICK, TOPIC_QOS};
use omav_experiment::{control_period, n_ticks, plant_config, Metrics, Resolved};
use omav_messages::topics as t;
use omav_messages::*;
use omav_runtime::{run_loop, LoopEnd, Ports};

/// Runs until the scenario's last tick (lockstep), a signal or `abort`; returns the accumulated
/// figures, to be finished with the services' counters.
pub fn collect(res: &Resolved, args: &ServiceArgs, abort: &std::sync::atomic::AtomicBool) -> Result<(Metrics, LoopEnd), ServiceError> {
    let me = "collector";
    let p = Ports::new("omav-collector", &args.namespace)?;
    let wake = p.wake_listener(me)?;
    let plant = omav_plant::Plant::new(&plant_config(res, args.seed)).map_err(ServiceError::Plant)?;
    let mut metrics = Metrics::new(res, args.seed, &plant);
    let mut s_clock = p.subscriber(&t::SIM_CLOCK, &TOPIC_QOS)?;
    let mut s_truth = p.subscriber(&t::SIM_TRUTH, &TOPIC_QOS)?;
    let mut s_cmd = p.subscriber(&t::ACTUATORS_COMMAND, &TOPIC_QOS)?;
    let mut s_est = p.subscriber(&t::ESTIMATE_STATE, &TOPIC_QOS)?;
    let mut acks = Acks::new(&p, ServiceId::Collector, me)?;
    let period = control_period(res);
    let n = n_ticks(res);
    let mut seen_clock = false;
    let mut clock: Option<SimClock> = None;
    let mut truth: Option<SimTruth> = None;
    let mut est: Option<EstimateState> = None;
    let mut ticked = false;
    let end = run_loop(&wake, IDLE_INTERVAL, || {
        if abort.load(std::sync::atomic::Ordering::Relaxed) {
            // The supervisor saw a service fail.
            return Ok(false);
        }
        if !seen_clock {
            acks.ack(READY_TICK)?;
        }
        loop {
            if clock.is_none() {
                clock = s_clock.receive()?;
                ticked = false;
            }
            let Some(c) = clock else { return Ok(true) };
            seen_clock = true;
            let now = c.header.stamp_ns;
            // The truth of this tick was sent before its clock.
            drain(&mut s_truth, |x| {
                if x.header.stamp_ns == now {
                    truth = Some(x)
                }
            })?;
            let Some(tr) = truth else { return Ok(true) };
            if !ticked {
                metrics.tick(&tr);
                ticked = true;
            }
            if c.tick % period == 0 {
                drain(&mut s_est, |e| {
                    if e.header.stamp_ns == now {
                        est = Some(e)
                    }
                })?;
                let mut cmd = None;
                drain(&mut s_cmd, |m| {
                    if m.header.stamp_ns == now {
                        cmd = Some(m)
                    }
                })?;
                let Some(cmd) = cmd else { return Ok(true) };
                let time = c.tick as f64 * (1.0 / res.plant.integration.rate_hz);
                metrics.control(time, &tr, &cmd, est.filter(|e| e.header.stamp_ns == now).as_ref());
            }
            acks.ack(c.tick)?;
            (clock, truth) = (None, None);
            if c.tick + 1 == n {
                return Ok(false);
            }
        }
    })?;
    Ok((metrics, end))
}
