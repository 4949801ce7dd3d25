//! Real time: every input is pushed as it arrives; a control clock makes a step due, and
//! [`FtWait`] says when it runs. The estimate goes out at once.

use crate::shell::{CalibrationStore, FtWait};
use omav_estimation::Meas;
use omav_flight::EkfCore;
use omav_flight::{control_period, Resolved};
use omav_kit::{drain, open, Acks, Out, Ready, Service, ServiceArgs, ServiceError, IDLE_INTERVAL, TOPIC_QOS};
use omav_messages::topics as t;
use omav_runtime::{monotonic_ns, run_loop_on, LoopEnd};

pub fn run(res: &Resolved, args: &ServiceArgs, core: &mut EkfCore) -> Result<LoopEnd, ServiceError> {
    let me = Service::Ekf.name();
    let (p, wake) = open(args, me)?;
    let mut s_clock = p.subscriber(&t::SIM_CLOCK, &TOPIC_QOS)?;
    let mut s_ft = p.subscriber(&t::SENSORS_FT, &TOPIC_QOS)?;
    let mut s_imu = p.subscriber(&t::SENSORS_IMU, &TOPIC_QOS)?;
    let mut s_mocap = p.subscriber(&t::SENSORS_MOCAP, &TOPIC_QOS)?;
    let mut s_js = p.subscriber(&t::ARM_JOINT_STATE, &TOPIC_QOS)?;
    let mut s_cw = p.subscriber(&t::CONTROL_WRENCH, &TOPIC_QOS)?;
    let mut o_est = Out::new(&p, &t::ESTIMATE_STATE, &TOPIC_QOS, false, me)?;
    let mut acks = Acks::new(&p, Service::Ekf.id(), me)?;
    let mut ready = Ready::default();
    let period = control_period(res);
    let mut cal = CalibrationStore::new(args.run_dir.join("ekf-calibration.json"));
    if args.restart > 0 {
        match cal.load() {
            Ok(Some(c)) => {
                core.est.restore(&c);
                tracing::info!(service = me, "restarted with the flight's calibration");
            }
            Ok(None) => tracing::warn!(service = me, "restarted without a calibration: the first run saved none"),
            Err(e) => tracing::warn!(service = me, error = %e, "restarted without a calibration"),
        }
    }
    let mut wait = FtWait::default();
    // Wakes the loop at a pending tick's FT_WAIT_NS when no FT sample comes first (the
    // WaitSet's interval is whole milliseconds: the step waited for the next tick).
    let timer = omav_runtime::TickTimer::new().map_err(|e| omav_runtime::RuntimeError::Io { topic: "timer", reason: e.to_string() })?;
    let io = omav_runtime::IoSources { timer: Some(&timer), ..Default::default() };
    let end = run_loop_on(&wake, io, IDLE_INTERVAL, || {
        ready.poke(&mut acks)?;
        drain(&mut s_cw, |w| core.on_wrench(&w))?;
        drain(&mut s_ft, |m| {
            wait.on_ft(m.header.stamp_ns);
            core.push(Meas::Ft(m))
        })?;
        drain(&mut s_imu, |m| core.push(Meas::Imu(m)))?;
        drain(&mut s_mocap, |m| core.push(Meas::Mocap(m)))?;
        drain(&mut s_js, |j| core.on_joint_state(&j))?;
        while let Some(c) = s_clock.receive()? {
            ready.seen = true;
            if c.tick % period == 0 {
                if let Some(stamp) = wait.on_control_clock(c.header.stamp_ns, monotonic_ns()) {
                    // A newer tick came before the sample: step the old one now.
                    if let Some(e) = core.step(stamp) {
                        o_est.send(e)?;
                        cal.offer(core.est.calibration());
                    }
                }
            }
        }
        if let Some(stamp) = wait.poll(monotonic_ns()) {
            if let Some(e) = core.step(stamp) {
                o_est.send(e)?;
                cal.offer(core.est.calibration());
            }
        }
        if let Some(by) = wait.deadline() {
            timer.arm_at(by).map_err(|e| omav_runtime::RuntimeError::Io { topic: "timer", reason: e.to_string() })?;
        }
        Ok(true)
    })?;
    if let Some(e) = cal.write_error.take() {
        tracing::warn!(service = me, error = %e, "the calibration could not be saved");
    }
    Ok(end)
}
