//! Lockstep: tick k's outputs go out (the clock last), then the plant waits until the
//! [`Barrier`] says tick k is done and, on a control tick, the command and the setpoint of
//! tick k are in; then it applies them and advances.

use crate::shell::Barrier;
use omav_experiment::{control_period, flight, joint_state, n_ticks, plant_config, plant_control_inputs, Resolved};
use omav_kit::{counters, drain, open, tick_time, Out, Service, ServiceArgs, ServiceError, ACK_QOS, IDLE_INTERVAL, TOPIC_QOS};
use omav_messages::topics as t;
use omav_messages::{Header, HwActuators, ReferenceSetpoint, SystemMode};
use omav_plant::Plant;
use omav_runtime::{run_loop, LoopEnd};

pub fn run(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = Service::Plant.name();
    let (p, wake) = open(args, me)?;
    let mut plant = Plant::new(&plant_config(res, args.seed)).map_err(|e| ServiceError::core(Service::Plant, e))?;
    assert_eq!(plant.dt_s(), 1.0 / res.plant.integration.rate_hz, "the services compute tick times as the plant does");
    let mut o_clock = Out::new(&p, &t::SIM_CLOCK, &TOPIC_QOS, true, me)?;
    let mut o_ft = Out::new(&p, &t::HW_FT, &TOPIC_QOS, true, me)?;
    let mut o_imu = Out::new(&p, &t::HW_IMU, &TOPIC_QOS, true, me)?;
    let mut o_mocap = Out::new(&p, &t::HW_MOCAP, &TOPIC_QOS, true, me)?;
    let mut o_truth = Out::new(&p, &t::SIM_TRUTH, &TOPIC_QOS, true, me)?;
    let mut o_js = Out::new(&p, &t::ARM_JOINT_STATE, &TOPIC_QOS, true, me)?;
    let mut o_mode = Out::new(&p, &t::SYSTEM_MODE, &TOPIC_QOS, true, me)?;
    let mut s_ack = p.subscriber(&t::SIM_ACK, &ACK_QOS)?;
    let mut s_cmd = p.subscriber(&t::ACTUATORS_COMMAND, &TOPIC_QOS)?;
    let mut s_hw = p.subscriber(&t::HW_ACTUATORS, &TOPIC_QOS)?;
    let mut s_sp = p.subscriber(&t::REFERENCE_SETPOINT, &TOPIC_QOS)?;
    let arm = omav_models::Arm::new(&res.arm);
    let (period, n) = (control_period(res), n_ticks(res));
    let schedule = res.scenario.virtual_disturbance.clone();
    let mut barrier = Barrier::new();
    let (mut k, mut published, mut now) = (0u64, false, 0u64);
    let (mut cmd_in, mut sp_in, mut hw_in): (bool, Option<ReferenceSetpoint>, Option<HwActuators>) = (false, None, None);
    let mut arm_rejections = 0u64;
    let start = omav_runtime::monotonic_ns();
    let end = run_loop(&wake, IDLE_INTERVAL, || loop {
        drain(&mut s_ack, |a| barrier.on_ack(a.tick, a.service, k))?;
        if !barrier.all_ready() {
            return Ok(true);
        }
        let control = k % period == 0;
        if !published {
            let out = plant.outputs();
            now = out.clock.header.stamp_ns;
            if let Some(m) = out.ft {
                o_ft.send(m)?;
            }
            if let Some(m) = out.imu {
                o_imu.send(m)?;
            }
            if let Some(m) = out.mocap {
                o_mocap.send(m)?;
            }
            o_truth.send(out.truth)?;
            if k == 0 {
                o_mode.send(SystemMode { header: Header { seq: 1, stamp_ns: now, origin_ns: now, publish_ns: now }, mode: 0, reason: 0, ..Default::default() })?;
            }
            if control {
                o_js.send(joint_state(&plant, k / period + 1, now))?;
            }
            o_clock.send(out.clock)?;
            published = true;
        }
        if control {
            drain(&mut s_cmd, |c| cmd_in |= c.header.stamp_ns == now)?;
            drain(&mut s_hw, |h| {
                if h.header.stamp_ns == now {
                    hw_in = Some(h)
                }
            })?;
            drain(&mut s_sp, |s| {
                if s.header.stamp_ns == now {
                    sp_in = Some(s)
                }
            })?;
        }
        if !barrier.acknowledged(control) || (control && (!cmd_in || sp_in.is_none())) {
            return Ok(true);
        }
        if control {
            let (d_v, tau_v) = flight::virtual_at(&schedule, tick_time(res, k));
            if let Some(sp) = &sp_in {
                arm_rejections += plant_control_inputs(&mut plant, &arm, sp, &d_v, &tau_v) as u64;
            }
            if let Some(h) = &hw_in {
                plant.set_actuators(h);
            }
        }
        plant.advance();
        k += 1;
        barrier.next_tick();
        (published, cmd_in, sp_in, hw_in) = (false, false, None, None);
        if k == n {
            return Ok(false);
        }
    })?;
    let wall_s = (omav_runtime::monotonic_ns() - start) as f64 * 1e-9;
    let collisions = plant.outputs().truth.collisions;
    counters::write(args, Service::Plant, &counters::Plant { arm_rejections, ticks: k, wall_s, collisions, ..Default::default() })?;
    Ok(end)
}
