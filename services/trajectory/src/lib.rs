//! `trajectory`: samples the task at the control rate into `reference/setpoint` (and, for a
//! moving arm, `arm/command`). Its one decision, which ticks are control ticks, is the clock's
//! arithmetic; both clock modes run the same loop: lockstep also acknowledges each control
//! tick and ends with the scenario, real time passes the clock's origin on.

use omav_flight::trajectory::TaskClock;
use omav_flight::TrajectoryCore;
use omav_flight::{control_period, n_ticks, Resolved};
use omav_kit::{drain, open, tick_time, Acks, Out, Ready, Service, ServiceArgs, ServiceError, IDLE_INTERVAL, TOPIC_QOS};
use omav_messages::topics as t;
use omav_messages::ArmCommand;
use omav_runtime::{monotonic_ns, run_loop, LoopEnd};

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
    let mut s_mode = p.subscriber(&t::SYSTEM_MODE, &TOPIC_QOS)?;
    // Motion capture's workpieces (the vehicle's set, and the simulation's on the wire): read
    // at each wake-up, never woken by (they stand still).
    let mut s_workpieces = p.subscriber(&t::SENSORS_WORKPIECES, &TOPIC_QOS)?;
    // Operated: the task's clock follows the operator's phase (a restart's waits for the
    // supervisor's next system/mode: the controller holds meanwhile on its setpoint timeout).
    let operated = args.operator;
    let mut clock = (operated && args.restart == 0).then(|| TaskClock::on_the_ground(omav_flight::takeoff_end_s(res)));
    // The landing route, planned once when landing begins (from the task's time it left).
    let mut route: Option<(f64, omav_flight::trajectory::LandingRoute)> = None;
    let end = run_loop(&wake, IDLE_INTERVAL, || {
        ready.poke(&mut acks)?;
        let refused = core.refused;
        drain(&mut s_workpieces, |m| {
            if core.located == 0 && m.located_mask != 0 {
                tracing::info!(service = me, located_mask = m.located_mask, "workpieces located by motion capture");
            }
            core.locate(&m);
        })?;
        if core.refused > refused && refused == 0 {
            tracing::warn!(service = me, "a workpiece located farther from the task's frame than the tolerance: refused, the task's frame kept");
        }
        drain(&mut s_mode, |m| {
            if operated {
                clock.get_or_insert(TaskClock::on_the_ground(omav_flight::takeoff_end_s(res))).on_mode(&m);
            }
        })?;
        while let Some(c) = s_clock.receive()? {
            ready.seen = true;
            if c.tick % period == 0 {
                let now = monotonic_ns();
                let landing = clock.as_ref().and_then(|k| k.landing(now));
                let (t_task, runs) = match (operated, &clock) {
                    (false, _) => (tick_time(res, c.tick), true),
                    (true, Some(k)) => k.at(now),
                    (true, None) => continue,
                };
                let mut spm = match landing {
                    Some((route_s, from_s)) => {
                        if route.as_ref().is_none_or(|(f, _)| *f != from_s) {
                            route = omav_flight::trajectory::LandingRoute::plan(res, from_s).map(|r| (from_s, r));
                            tracing::warn!(service = me, from_task_s = from_s, duration_s = route.as_ref().map(|r| r.1.duration_s), "landing route planned");
                        }
                        match &route {
                            Some((_, r)) => core.step_landing(r, route_s, c.header.stamp_ns),
                            None => core.step(t_task, c.header.stamp_ns).0,
                        }
                    }
                    None => core.step(t_task, c.header.stamp_ns).0,
                };
                let runs = runs || landing.is_some();
                if !runs {
                    // The task's clock stands: so does the reference (the pose it is at,
                    // still), the force reference kept.
                    spm.velocity_w_mps = [0.0; 3];
                    spm.accel_w_mps2 = [0.0; 3];
                    spm.omega_r_radps = [0.0; 3];
                }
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
    omav_kit::counters::write(args, Service::Trajectory, &omav_kit::counters::Trajectory { workpieces_located: core.located, workpieces_refused: core.refused })?;
    Ok(end)
}
