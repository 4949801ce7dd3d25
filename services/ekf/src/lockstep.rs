//! Lockstep: the set's ports as the [`TickIo`] of the shell's [`Lockstep`] sequencing.

use crate::shell::{Lockstep, TickIo};
use omav_estimation::Meas;
use omav_flight::EkfCore;
use omav_flight::{control_period, n_ticks, Resolved};
use omav_kit::{drain, open, Acks, Out, Ready, Service, ServiceArgs, ServiceError, ServiceId, ACK_QOS, IDLE_INTERVAL, READY_TICK, TOPIC_QOS};
use omav_messages::topics as t;
use omav_messages::*;
use omav_runtime::{run_loop, LoopEnd, RuntimeError, TypedSubscriber};
use std::collections::VecDeque;

/// Clock ticks the EKF may have queued before it works through them.
const CLOCK_BACKLOG: usize = 64;

struct Ports {
    clocks: VecDeque<SimClock>,
    s_clock: TypedSubscriber<SimClock>,
    s_ack: TypedSubscriber<TickAck>,
    s_ft: TypedSubscriber<SensorsFt>,
    s_imu: TypedSubscriber<SensorsImu>,
    s_mocap: TypedSubscriber<SensorsMocap>,
    s_js: TypedSubscriber<ArmJointState>,
    s_cw: TypedSubscriber<ControlWrench>,
    o_est: Out<EstimateState>,
    acks_step: Acks,
    acks: Acks,
    /// The acknowledgements of the front clock's tick so far.
    got: u32,
}

impl TickIo for Ports {
    type Error = RuntimeError;
    fn front_clock(&mut self) -> Result<Option<SimClock>, RuntimeError> {
        Ok(self.clocks.front().copied())
    }
    fn pop_clock(&mut self) {
        self.clocks.pop_front();
        self.got = 0;
    }
    fn drivers_done(&mut self, tick: u64) -> Result<bool, RuntimeError> {
        let got = &mut self.got;
        drain(&mut self.s_ack, |a| {
            if a.tick == tick {
                *got |= 1u32.checked_shl(a.service as u32).unwrap_or(0);
            }
        })?;
        let drivers = ServiceId::FtDriver.bit() | ServiceId::ImuDriver.bit() | ServiceId::MocapDriver.bit();
        Ok(self.got & drivers == drivers)
    }
    fn samples(&mut self, push: &mut dyn FnMut(Meas)) -> Result<(), RuntimeError> {
        drain(&mut self.s_ft, |m| push(Meas::Ft(m)))?;
        drain(&mut self.s_imu, |m| push(Meas::Imu(m)))?;
        drain(&mut self.s_mocap, |m| push(Meas::Mocap(m)))
    }
    fn joint_state(&mut self) -> Result<Option<ArmJointState>, RuntimeError> {
        let mut last = None;
        drain(&mut self.s_js, |j| last = Some(j))?;
        Ok(last)
    }
    fn wrench(&mut self, stamp_ns: u64) -> Result<Option<ControlWrench>, RuntimeError> {
        let mut found = None;
        drain(&mut self.s_cw, |w| {
            if w.header.stamp_ns == stamp_ns {
                found = Some(w)
            }
        })?;
        Ok(found)
    }
    fn publish(&mut self, e: EstimateState) -> Result<(), RuntimeError> {
        self.o_est.send(e)
    }
    fn stepped(&mut self, tick: u64) -> Result<(), RuntimeError> {
        self.acks_step.ack(tick)
    }
    fn done(&mut self, tick: u64) -> Result<(), RuntimeError> {
        self.acks.ack(tick)
    }
}

pub fn run(res: &Resolved, args: &ServiceArgs, core: &mut EkfCore) -> Result<LoopEnd, ServiceError> {
    let me = Service::Ekf.name();
    let (p, wake) = open(args, me)?;
    let mut io = Ports {
        clocks: VecDeque::with_capacity(CLOCK_BACKLOG),
        s_clock: p.subscriber(&t::SIM_CLOCK, &TOPIC_QOS)?,
        s_ack: p.subscriber(&t::SIM_ACK, &ACK_QOS)?,
        s_ft: p.subscriber(&t::SENSORS_FT, &TOPIC_QOS)?,
        s_imu: p.subscriber(&t::SENSORS_IMU, &TOPIC_QOS)?,
        s_mocap: p.subscriber(&t::SENSORS_MOCAP, &TOPIC_QOS)?,
        s_js: p.subscriber(&t::ARM_JOINT_STATE, &TOPIC_QOS)?,
        s_cw: p.subscriber(&t::CONTROL_WRENCH, &TOPIC_QOS)?,
        o_est: Out::new(&p, &t::ESTIMATE_STATE, &TOPIC_QOS, true, me)?,
        acks_step: Acks::new(&p, ServiceId::EkfStep, me)?,
        acks: Acks::new(&p, ServiceId::Ekf, me)?,
        got: 0,
    };
    let mut ready = Ready::default();
    let mut seq = Lockstep::new(control_period(res), n_ticks(res));
    let end = run_loop(&wake, IDLE_INTERVAL, || {
        ready.poke(&mut io.acks)?;
        if !ready.seen {
            io.acks_step.ack(READY_TICK)?;
        }
        let clocks = &mut io.clocks;
        drain(&mut io.s_clock, |c| clocks.push_back(c))?;
        ready.seen |= !io.clocks.is_empty();
        seq.run(core, &mut io)
    })?;
    Ok(end)
}
