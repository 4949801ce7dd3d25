//! `arm-driver`: the delta arm's three joint servos on their Dynamixel bus (Protocol 2.0 on
//! a serial line, `--device dynamixel:serial:PATH:BAUD`) into `arm/joint_state`, and the
//! trajectory's tool target (`arm/command`, through the arm's inverse kinematics) into their
//! goal positions. The bus's master is `omav_drivers::arm_bus::ArmBus`; this is its IO shell:
//! the line (lost and reopened as the flight controller's is, `omav_kit::line`), the ports,
//! the clock's stamps and the link's report (`system/link`, link 3).
//!
//! On the vehicle and the rig only: in simulation the plant publishes the joints. A stick
//! tool has no joints: with a stick task the driver opens no line and publishes the stick's
//! fixed tip at the control rate, so the estimator and the controller read the same topic
//! whichever tool is on.

use omav_drivers::arm_bus::ArmBus;
use omav_kit::line::{run_on_line, wait_for_rig_line, Line};
use omav_kit::{counters, drain, open, ClockIn, LinkOut, Out, Service, ServiceArgs, ServiceError, IDLE_INTERVAL, TOPIC_QOS};
use omav_messages::topics as t;
use omav_messages::{link, ArmCommand, ArmJointState, Header, Validate};
use omav_models::{Arm, ArmKind};
use omav_runtime::{monotonic_ns, LineAccess, LoopEnd, RuntimeError, TypedSubscriber};
use omav_wire::dynamixel as dxl;

/// The longest write a round asks for (a sync write and a sync read).
const ROUND_BYTES: usize = 2 * dxl::MAX_PACKET;

struct Shell {
    arm: Arm,
    clock: ClockIn,
    s_cmd: TypedSubscriber<ArmCommand>,
    out: Out<ArmJointState>,
    /// The joints the newest reachable target asks for.
    goal: Option<[f64; 3]>,
    unreachable: u64,
    rejected: u64,
    seq: u64,
}

impl Shell {
    /// The clock, readiness and the newest tool target, at every wake-up.
    fn tick(&mut self) -> Result<(), RuntimeError> {
        self.clock.tick()?;
        let mut newest = None;
        drain(&mut self.s_cmd, |c| newest = Some(c))?;
        if let Some(c) = newest {
            if c.validate().is_err() {
                self.rejected += 1;
                return Ok(());
            }
            let tip = omav_models::math::v3(&c.tip_target_b_m);
            match self.arm.joints_for_tip(&tip) {
                Ok(j) => self.goal = Some(j),
                Err(_) => self.unreachable += 1,
            }
        }
        Ok(())
    }

    /// Publishes the arm's state: its joints, and the tip they put the tool at.
    fn publish(&mut self, joint_rad: [f64; 3], joint_rate_radps: [f64; 3], receipt_ns: u64) -> Result<(), RuntimeError> {
        let Some(stamp) = self.clock.stamper.stamp(self.clock.stamper.now, receipt_ns) else { return Ok(()) };
        let tip = match self.arm.config(&joint_rad) {
            Ok(c) => c.tip_b,
            Err(_) => {
                // Joints the arm cannot have (a servo misread, an arm off its geometry).
                self.rejected += 1;
                return Ok(());
            }
        };
        self.seq += 1;
        let js =
            ArmJointState { header: Header { seq: self.seq, stamp_ns: stamp, origin_ns: receipt_ns, publish_ns: receipt_ns }, joint_rad, joint_rate_radps, tip_b_m: omav_models::math::arr3(&tip) };
        if js.validate().is_err() {
            self.rejected += 1;
            return Ok(());
        }
        self.out.send(js)
    }
}

pub fn run(res: &omav_flight::Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = Service::ArmDriver.name();
    let (p, wake) = open(args, me)?;
    let mut sh = Shell {
        arm: Arm::new(&res.arm),
        clock: ClockIn::new(&p, Service::ArmDriver, args)?,
        s_cmd: p.subscriber(&t::ARM_COMMAND, &TOPIC_QOS)?,
        out: Out::new(&p, &t::ARM_JOINT_STATE, &TOPIC_QOS, false, me)?,
        goal: None,
        unreachable: 0,
        rejected: 0,
        seq: 0,
    };
    let period_ns = (1e9 / res.scenario.control_rate_hz).round() as u64;
    if matches!(sh.arm.kind, ArmKind::Stick(_)) {
        return stick(args, &wake, &mut sh, period_ns);
    }
    let Some((path, baud)) = args.dynamixel_device() else {
        return Err(ServiceError::Peer(format!("{me}: the task's arm is the delta: its servos' bus is `--device dynamixel:serial:PATH:BAUD`")));
    };
    wait_for_rig_line(path, &args.run_dir)?;
    let mut line: Line<dxl::Deframer> = Line::new(omav_kit::device::DeviceSpec::tty_path(path, &args.run_dir), baud, LineAccess::ReadWrite);
    let mut bus = ArmBus::new(period_ns);
    let mut link_out = LinkOut::new(&p, link::DYNAMIXEL_ARM, me)?;
    let mut buf: Vec<u8> = Vec::with_capacity(ROUND_BYTES);
    let mut was_up = false;
    let end = run_on_line(&wake, &mut line, IDLE_INTERVAL, |l, line| {
        sh.tick()?;
        let now = monotonic_ns();
        match l {
            Some(l) => {
                loop {
                    while let Some(pkt) = line.deframer.next() {
                        if let Some(r) = bus.take(&pkt) {
                            sh.publish(r.joint_rad, r.joint_rate_radps, now)?;
                        }
                    }
                    if !line.fill(l)? {
                        break;
                    }
                }
                buf.clear();
                bus.step(now, sh.goal.as_ref(), &mut buf);
                if !buf.is_empty() && !line.write(l, &buf) {
                    bus.line_down();
                }
            }
            None => bus.line_down(),
        }
        if bus.running() != was_up {
            was_up = bus.running();
            tracing::info!(service = me, up = was_up, models = ?bus.models, "the arm's servos {}", if was_up { "are up, holding their goals" } else { "are being brought up" });
        }
        let state = if bus.running() { link::UP } else { link::CONNECTING };
        let d = &line.deframer;
        link_out.report(state, bus.stats.rounds, bus.stats.servo_errors + d.crc_errors + d.bad_lengths, bus.stats.timeouts, 0)?;
        Ok(true)
    })?;
    let (s, d) = (bus.stats, &line.deframer);
    let mut serial = line.counters;
    (serial.skipped_bytes, serial.split_frames) = (d.skipped_bytes, d.split_packets);
    let dynamixel = counters::Dynamixel {
        requests: s.requests,
        answers: s.answers,
        rounds: s.rounds,
        timeouts: s.timeouts,
        servo_errors: s.servo_errors,
        unexpected: s.unexpected,
        late: s.late,
        crc_errors: d.crc_errors,
        bad_lengths: d.bad_lengths,
        goal_writes: s.goal_writes,
        unreachable_targets: sh.unreachable,
        bring_ups: s.bring_ups,
        serial: Some(serial),
    };
    counters::write(args, Service::ArmDriver, &counters::Driver { rejections: sh.rejected, unclocked: sh.clock.stamper.unclocked, dynamixel: Some(dynamixel), ..Default::default() })?;
    Ok(end)
}

/// A stick tool: no bus; its fixed tip, at the control rate.
fn stick(args: &ServiceArgs, wake: &omav_runtime::Wake, sh: &mut Shell, period_ns: u64) -> Result<LoopEnd, ServiceError> {
    tracing::info!(service = Service::ArmDriver.name(), "the task's tool is the stick: no joints, no bus; its tip is published as it is");
    let joints = sh.arm.home().joints_rad;
    let mut next = 0u64;
    let end = omav_runtime::run_loop_on(wake, Default::default(), IDLE_INTERVAL, || {
        sh.tick()?;
        let now = monotonic_ns();
        if now >= next {
            next = now + period_ns;
            sh.publish(joints, [0.0; 3], now)?;
        }
        Ok(true)
    })?;
    counters::write(args, Service::ArmDriver, &counters::Driver { rejections: sh.rejected, unclocked: sh.clock.stamper.unclocked, ..Default::default() })?;
    Ok(end)
}
