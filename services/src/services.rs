//! One function per service: build the ports, then the WaitSet loop around the core. In
//! lockstep each one processes tick k exactly as `omav experiment` does and acknowledges it;
//! in real time each reacts to what arrives.

use crate::{drain, tick_time, Source, write_counters, Acks, Out, ServiceArgs, ServiceError, ServiceId, ACK_QOS, IDLE_INTERVAL, READY_TICK, TOPIC_QOS};
use omav_estimation::Meas;
use omav_experiment::flight::{self, BridgeCore, ControllerCore, EkfCore, TrajectoryCore};
use omav_experiment::{control_period, joint_state, n_ticks, plant_config, plant_control_inputs, Resolved};
use omav_messages::topics as t;
use omav_messages::*;
use omav_models::Arm;
use omav_plant::Plant;
use omav_runtime::{run_loop, LoopEnd, Ports};
use std::collections::VecDeque;

/// Clock ticks a consumer may have queued before it works through them.
const CLOCK_BACKLOG: usize = 64;

fn ports(args: &ServiceArgs, me: &str) -> Result<Ports, ServiceError> {
    Ok(Ports::new(&format!("omav-{me}"), &args.namespace)?)
}

/// Sends readiness until the first clock is seen: the plant starts only when every service's
/// ports are connected, so nothing of tick 0 is lost.
struct Ready {
    seen_clock: bool,
}

impl Ready {
    fn poke(&mut self, acks: &mut Acks) -> Result<(), omav_runtime::RuntimeError> {
        if !self.seen_clock {
            acks.ack(READY_TICK)?;
        }
        Ok(())
    }
}

/// Expected acknowledgements as a bit set of `ServiceId`s.
fn bit(id: ServiceId) -> u32 {
    1 << id as u32
}

/// `plant`: the simulator standing in for the vehicle.
pub fn plant(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    if !args.lockstep {
        return crate::realtime::plant(res, args);
    }
    let me = "plant";
    let p = ports(args, me)?;
    let wake = p.wake_listener(me)?;
    let mut plant = Plant::new(&plant_config(res, args.seed)).map_err(ServiceError::Plant)?;
    assert_eq!(plant.dt_s(), 1.0 / res.plant.integration.rate_hz, "the services compute tick times as the plant does");
    let ls = args.lockstep;
    let mut o_clock = Out::new(&p, &t::SIM_CLOCK, &TOPIC_QOS, ls, me)?;
    let mut o_ft = Out::new(&p, &t::HW_FT, &TOPIC_QOS, ls, me)?;
    let mut o_imu = Out::new(&p, &t::HW_IMU, &TOPIC_QOS, ls, me)?;
    let mut o_mocap = Out::new(&p, &t::HW_MOCAP, &TOPIC_QOS, ls, me)?;
    let mut o_truth = Out::new(&p, &t::SIM_TRUTH, &TOPIC_QOS, ls, me)?;
    let mut o_js = Out::new(&p, &t::ARM_JOINT_STATE, &TOPIC_QOS, ls, me)?;
    let mut o_mode = Out::new(&p, &t::SYSTEM_MODE, &TOPIC_QOS, ls, me)?;
    let mut s_ack = p.subscriber(&t::SIM_ACK, &ACK_QOS)?;
    let mut s_cmd = p.subscriber(&t::ACTUATORS_COMMAND, &TOPIC_QOS)?;
    let mut s_hw = p.subscriber(&t::HW_ACTUATORS, &TOPIC_QOS)?;
    let mut s_sp = p.subscriber(&t::REFERENCE_SETPOINT, &TOPIC_QOS)?;
    let arm = Arm::new(&res.arm);
    let period = control_period(res);
    let n = n_ticks(res);
    let schedule = res.scenario.virtual_disturbance.clone();
    let every_tick = bit(ServiceId::FtDriver) | bit(ServiceId::ImuDriver) | bit(ServiceId::MocapDriver) | bit(ServiceId::Ekf) | bit(ServiceId::Recorder) | bit(ServiceId::Collector);
    let all_ready = every_tick | bit(ServiceId::Trajectory) | bit(ServiceId::EkfStep) | bit(ServiceId::Controller) | bit(ServiceId::Bridge);
    let (mut ready, mut acks) = (0u32, 0u32);
    let (mut k, mut published, mut now) = (0u64, false, 0u64);
    let (mut cmd_in, mut sp_in, mut hw_in): (bool, Option<ReferenceSetpoint>, Option<HwActuators>) = (false, None, None);
    let mut arm_rejections = 0u64;
    let start = omav_runtime::monotonic_ns();
    let end = run_loop(&wake, IDLE_INTERVAL, || {
        loop {
            drain(&mut s_ack, |a| {
                if a.tick == READY_TICK {
                    ready |= 1 << a.service;
                } else if a.tick == k {
                    acks |= 1 << a.service;
                }
            })?;
            if ready & all_ready != all_ready {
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
                    o_mode.send(SystemMode { header: Header { seq: 1, stamp_ns: now, origin_ns: now, publish_ns: now }, mode: 0, reason: 0 })?;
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
            let need = if control { every_tick | bit(ServiceId::Trajectory) } else { every_tick };
            if acks & need != need || (control && (!cmd_in || sp_in.is_none())) {
                return Ok(true);
            }
            if control {
                let time = tick_time(res, k);
                let (d_v, tau_v) = flight::virtual_at(&schedule, time);
                if let Some(sp) = &sp_in {
                    arm_rejections += plant_control_inputs(&mut plant, &arm, sp, &d_v, &tau_v) as u64;
                }
                if let Some(h) = &hw_in {
                    plant.set_actuators(h);
                }
            }
            plant.advance();
            k += 1;
            (published, acks, cmd_in, sp_in, hw_in) = (false, 0, false, None, None);
            if k == n {
                return Ok(false);
            }
        }
    })?;
    let wall_s = (omav_runtime::monotonic_ns() - start) as f64 * 1e-9;
    let truth = plant.outputs().truth;
    write_counters(args, me, serde_json::json!({"arm_rejections": arm_rejections, "ticks": k, "wall_s": wall_s, "collisions": truth.collisions}))?;
    Ok(end)
}

/// The three drivers differ only in their core and topics.
macro_rules! driver_service {
    ($fn_name:ident, $name:literal, $id:expr, $core:ty, $hw_topic:expr, $s_topic:expr) => {
        pub fn $fn_name(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
            if !args.lockstep {
                if $name == "imu-driver" && crate::wire::wired(&args.source) {
                    return crate::realtime::imu_driver_wire(res, args);
                }
                if $name == "ft-driver" && crate::wire::wired(&args.source) {
                    return crate::realtime::ft_driver_wire(res, args);
                }
                if $name == "mocap-driver" && crate::wire::wired(&args.source) {
                    return crate::realtime::mocap_driver_wire(res, args);
                }
                return crate::realtime::$fn_name(res, args);
            }
            let me = $name;
            let p = ports(args, me)?;
            let wake = p.wake_listener(me)?;
            let mut core = <$core>::default();
            let mut s_clock = p.subscriber(&t::SIM_CLOCK, &TOPIC_QOS)?;
            let mut s_hw = p.subscriber(&$hw_topic, &TOPIC_QOS)?;
            let mut out = Out::new(&p, &$s_topic, &TOPIC_QOS, args.lockstep, me)?;
            let mut acks = Acks::new(&p, $id, me)?;
            let mut ready = Ready { seen_clock: false };
            let n = n_ticks(res);
            let mut rejections = 0u64;
            let mut last_tick = None;
            let end = run_loop(&wake, IDLE_INTERVAL, || {
                ready.poke(&mut acks)?;
                while let Some(c) = s_clock.receive()? {
                    ready.seen_clock = true;
                    // Every frame of this tick was sent before its clock.
                    while let Some(hw) = Source::next_frame(&mut s_hw)? {
                        match core.step(&hw, c.header.stamp_ns) {
                            Ok(s) => out.send(s)?,
                            Err(_) => rejections += 1,
                        }
                    }
                    acks.ack(c.tick)?;
                    last_tick = Some(c.tick);
                    if c.tick + 1 == n {
                        return Ok(false);
                    }
                }
                Ok(true)
            })?;
            write_counters(args, me, serde_json::json!({"rejections": rejections, "last_tick": last_tick}))?;
            Ok(end)
        }
    };
}

driver_service!(ft_driver, "ft-driver", ServiceId::FtDriver, omav_drivers::FtDriver, t::HW_FT, t::SENSORS_FT);
driver_service!(imu_driver, "imu-driver", ServiceId::ImuDriver, omav_drivers::ImuDriver, t::HW_IMU, t::SENSORS_IMU);
driver_service!(mocap_driver, "mocap-driver", ServiceId::MocapDriver, omav_drivers::MocapDriver, t::HW_MOCAP, t::SENSORS_MOCAP);

/// `ekf`: the unified EKF (and the momentum observers) on the drivers' output.
pub fn ekf(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    if !args.lockstep {
        return crate::realtime::ekf(res, args);
    }
    let me = "ekf";
    let p = ports(args, me)?;
    let wake = p.wake_listener(me)?;
    let mut core = EkfCore::new(res);
    let mut s_clock = p.subscriber(&t::SIM_CLOCK, &TOPIC_QOS)?;
    let mut s_ack = p.subscriber(&t::SIM_ACK, &ACK_QOS)?;
    let mut s_ft = p.subscriber(&t::SENSORS_FT, &TOPIC_QOS)?;
    let mut s_imu = p.subscriber(&t::SENSORS_IMU, &TOPIC_QOS)?;
    let mut s_mocap = p.subscriber(&t::SENSORS_MOCAP, &TOPIC_QOS)?;
    let mut s_js = p.subscriber(&t::ARM_JOINT_STATE, &TOPIC_QOS)?;
    let mut s_cw = p.subscriber(&t::CONTROL_WRENCH, &TOPIC_QOS)?;
    let mut o_est = Out::new(&p, &t::ESTIMATE_STATE, &TOPIC_QOS, args.lockstep, me)?;
    let mut acks_step = Acks::new(&p, ServiceId::EkfStep, me)?;
    let mut acks = Acks::new(&p, ServiceId::Ekf, me)?;
    let mut ready = Ready { seen_clock: false };
    let period = control_period(res);
    let n = n_ticks(res);
    let drivers = bit(ServiceId::FtDriver) | bit(ServiceId::ImuDriver) | bit(ServiceId::MocapDriver);
    let mut clocks: VecDeque<SimClock> = VecDeque::with_capacity(CLOCK_BACKLOG);
    let (mut got, mut waiting_wrench, mut js_last): (u32, bool, Option<ArmJointState>) = (0, false, None);
    let end = run_loop(&wake, IDLE_INTERVAL, || {
        ready.poke(&mut acks)?;
        if !ready.seen_clock {
            acks_step.ack(READY_TICK)?;
        }
        drain(&mut s_clock, |c| clocks.push_back(c))?;
        loop {
            let Some(c) = clocks.front().copied() else { return Ok(true) };
            ready.seen_clock = true;
            drain(&mut s_ack, |a| {
                if a.tick == c.tick {
                    got |= 1 << a.service;
                }
            })?;
            let now = c.header.stamp_ns;
            if !waiting_wrench {
                if got & drivers != drivers {
                    return Ok(true);
                }
                // The order `omav experiment` pushes in: FT, IMU, mocap.
                drain(&mut s_ft, |m| core.push(Meas::Ft(m)))?;
                drain(&mut s_imu, |m| core.push(Meas::Imu(m)))?;
                drain(&mut s_mocap, |m| core.push(Meas::Mocap(m)))?;
                if c.tick % period == 0 {
                    drain(&mut s_js, |j| js_last = Some(j))?;
                    if let Some(e) = core.step(now) {
                        o_est.send(e)?;
                    }
                    acks_step.ack(c.tick)?;
                    if let Some(j) = &js_last {
                        core.on_joint_state(j);
                    }
                    waiting_wrench = true;
                }
            }
            if waiting_wrench {
                let mut found = None;
                drain(&mut s_cw, |w| {
                    if w.header.stamp_ns == now {
                        found = Some(w)
                    }
                })?;
                match found {
                    Some(w) => core.on_wrench(&w),
                    None => return Ok(true),
                }
                waiting_wrench = false;
            }
            acks.ack(c.tick)?;
            clocks.pop_front();
            got = 0;
            if c.tick + 1 == n {
                return Ok(false);
            }
        }
    })?;
    let rejected = core.est.ekf.as_ref().map(|e| e.stats.rejected()).unwrap_or(0) + core.est.stats.invalid + core.est.stats.overflow;
    write_counters(args, me, serde_json::json!({"rejected": rejected}))?;
    Ok(end)
}

/// `trajectory`: samples the task file at the control rate into `reference/setpoint`.
pub fn trajectory(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    if !args.lockstep {
        return crate::realtime::trajectory(res, args);
    }
    let me = "trajectory";
    let p = ports(args, me)?;
    let wake = p.wake_listener(me)?;
    let mut core = TrajectoryCore::new(res);
    let mut s_clock = p.subscriber(&t::SIM_CLOCK, &TOPIC_QOS)?;
    let mut o_sp = Out::new(&p, &t::REFERENCE_SETPOINT, &TOPIC_QOS, args.lockstep, me)?;
    let mut o_arm = Out::new(&p, &t::ARM_COMMAND, &TOPIC_QOS, args.lockstep, me)?;
    let mut acks = Acks::new(&p, ServiceId::Trajectory, me)?;
    let mut ready = Ready { seen_clock: false };
    let moving_arm = !matches!(Arm::new(&res.arm).kind, omav_models::ArmKind::Stick(_));
    let period = control_period(res);
    let n = n_ticks(res);
    let end = run_loop(&wake, IDLE_INTERVAL, || {
        ready.poke(&mut acks)?;
        while let Some(c) = s_clock.receive()? {
            ready.seen_clock = true;
            if c.tick % period == 0 {
                let (spm, _) = core.step(tick_time(res, c.tick), c.header.stamp_ns);
                o_sp.send(spm)?;
                if moving_arm {
                    o_arm.send(ArmCommand { header: spm.header, tip_target_b_m: spm.tip_target_b_m })?;
                }
                acks.ack(c.tick)?;
            }
            if c.tick + 1 == n {
                return Ok(false);
            }
        }
        Ok(true)
    })?;
    Ok(end)
}

/// `controller`: the hybrid force-motion controller.
pub fn controller(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    if !args.lockstep {
        return crate::realtime::controller(res, args);
    }
    let me = "controller";
    let p = ports(args, me)?;
    let wake = p.wake_listener(me)?;
    let mut core = ControllerCore::new(res);
    let mut s_clock = p.subscriber(&t::SIM_CLOCK, &TOPIC_QOS)?;
    let mut s_ack = p.subscriber(&t::SIM_ACK, &ACK_QOS)?;
    let mut s_est = p.subscriber(&t::ESTIMATE_STATE, &TOPIC_QOS)?;
    let mut s_sp = p.subscriber(&t::REFERENCE_SETPOINT, &TOPIC_QOS)?;
    let mut s_truth = p.subscriber(&t::SIM_TRUTH, &TOPIC_QOS)?;
    let mut s_js = p.subscriber(&t::ARM_JOINT_STATE, &TOPIC_QOS)?;
    let mut o_cw = Out::new(&p, &t::CONTROL_WRENCH, &TOPIC_QOS, args.lockstep, me)?;
    let mut acks = Acks::new(&p, ServiceId::Controller, me)?;
    let mut ready = Ready { seen_clock: false };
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
            ready.seen_clock = true;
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

/// `actuator-bridge`: allocation, the last check, `hw/actuators`.
pub fn bridge(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    if !args.lockstep {
        return crate::realtime::bridge(res, args);
    }
    let me = "actuator-bridge";
    let p = ports(args, me)?;
    let wake = p.wake_listener(me)?;
    let mut core = BridgeCore::new(res);
    let mut s_cw = p.subscriber(&t::CONTROL_WRENCH, &TOPIC_QOS)?;
    let mut o_hw = Out::new(&p, &t::HW_ACTUATORS, &TOPIC_QOS, args.lockstep, me)?;
    let mut o_cmd = Out::new(&p, &t::ACTUATORS_COMMAND, &TOPIC_QOS, args.lockstep, me)?;
    let mut acks = Acks::new(&p, ServiceId::Bridge, me)?;
    let mut ready = Ready { seen_clock: false };
    let period = control_period(res);
    let last_control = (n_ticks(res) - 1) / period * period;
    let dt_ns = (1e9 / res.plant.integration.rate_hz).round() as u64;
    let end = run_loop(&wake, IDLE_INTERVAL, || {
        ready.poke(&mut acks)?;
        while let Some(cw) = s_cw.receive()? {
            ready.seen_clock = true;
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
    write_counters(args, me, serde_json::json!({"rejections": core.rejections}))?;
    Ok(end)
}

/// `recorder`: every topic to MCAP, with the encoding `omav experiment --log` uses.
pub fn recorder(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = "recorder";
    let p = ports(args, me)?;
    let wake = p.wake_listener(me)?;
    // A restarted recorder starts a new file: the first one stays whole.
    let path = if args.restart == 0 { args.run_dir.join("run.mcap") } else { args.run_dir.join(format!("run.{}.mcap", args.restart)) };
    let f = std::fs::File::create(&path)?;
    let mut mcap = omav_log::McapLog::new(std::io::BufWriter::new(f))?;
    for (name, pairs) in omav_experiment::run_metadata(res, args.seed, "process set") {
        mcap.metadata(&name, pairs)?;
    }
    macro_rules! sub {
        ($c:expr, $ty:ty) => {
            p.subscriber(&$c, if $c.name == "sim/ack" { &ACK_QOS } else if $c.name == "system/link" { &crate::LINK_QOS } else { &TOPIC_QOS })?
        };
    }
    // One subscriber per topic the set publishes (the acks are the lockstep's, not data).
    let mut s_clock = sub!(t::SIM_CLOCK, SimClock);
    let mut s_hw_ft = sub!(t::HW_FT, HwFt);
    let mut s_hw_imu = sub!(t::HW_IMU, HwImu);
    let mut s_hw_mocap = sub!(t::HW_MOCAP, HwMocap);
    let mut s_hw_act = sub!(t::HW_ACTUATORS, HwActuators);
    let mut s_ft = sub!(t::SENSORS_FT, SensorsFt);
    let mut s_imu = sub!(t::SENSORS_IMU, SensorsImu);
    let mut s_mocap = sub!(t::SENSORS_MOCAP, SensorsMocap);
    let mut s_js = sub!(t::ARM_JOINT_STATE, ArmJointState);
    let mut s_arm = sub!(t::ARM_COMMAND, ArmCommand);
    let mut s_sp = sub!(t::REFERENCE_SETPOINT, ReferenceSetpoint);
    let mut s_est = sub!(t::ESTIMATE_STATE, EstimateState);
    let mut s_cw = sub!(t::CONTROL_WRENCH, ControlWrench);
    let mut s_cmd = sub!(t::ACTUATORS_COMMAND, ActuatorsCommand);
    let mut s_mode = sub!(t::SYSTEM_MODE, SystemMode);
    let mut s_health = sub!(t::SYSTEM_HEALTH, SystemHealth);
    let mut s_link = sub!(t::SYSTEM_LINK, LinkStatus);
    let mut s_truth = sub!(t::SIM_TRUTH, SimTruth);
    let mut acks = Acks::new(&p, ServiceId::Recorder, me)?;
    let mut ready = Ready { seen_clock: false };
    let mut log_err = None;
    let mut pending_ack: Option<u64> = None;
    let mut body = |mcap: &mut omav_log::McapLog<_>| -> Result<bool, omav_runtime::RuntimeError> {
        ready.poke(&mut acks)?;
        macro_rules! rec {
            ($s:expr, $topic:expr) => {
                drain(&mut $s, |m| {
                    if let Err(e) = mcap.log(&$topic, &m) {
                        log_err.get_or_insert(e);
                    }
                })?;
            };
        }
        rec!(s_hw_ft, t::HW_FT);
        rec!(s_hw_imu, t::HW_IMU);
        rec!(s_hw_mocap, t::HW_MOCAP);
        rec!(s_ft, t::SENSORS_FT);
        rec!(s_imu, t::SENSORS_IMU);
        rec!(s_mocap, t::SENSORS_MOCAP);
        rec!(s_truth, t::SIM_TRUTH);
        rec!(s_mode, t::SYSTEM_MODE);
        rec!(s_health, t::SYSTEM_HEALTH);
        rec!(s_link, t::SYSTEM_LINK);
        rec!(s_js, t::ARM_JOINT_STATE);
        rec!(s_est, t::ESTIMATE_STATE);
        rec!(s_sp, t::REFERENCE_SETPOINT);
        rec!(s_arm, t::ARM_COMMAND);
        rec!(s_cw, t::CONTROL_WRENCH);
        rec!(s_hw_act, t::HW_ACTUATORS);
        rec!(s_cmd, t::ACTUATORS_COMMAND);
        // The clock last: everything of its tick was sent before it.
        drain(&mut s_clock, |c| {
            if let Err(e) = mcap.log(&t::SIM_CLOCK, &c) {
                log_err.get_or_insert(e);
            }
            pending_ack = Some(c.tick);
        })?;
        if let Some(k) = pending_ack.take() {
            ready.seen_clock = true;
            acks.ack(k)?;
        }
        Ok(true)
    };
    let end = run_loop(&wake, IDLE_INTERVAL, || body(&mut mcap))?;
    // Whatever arrived after the last wake.
    body(&mut mcap)?;
    if let Some(e) = log_err {
        return Err(e.into());
    }
    mcap.finish()?;
    Ok(end)
}
