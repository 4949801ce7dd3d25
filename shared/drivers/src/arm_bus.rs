//! The arm driver's core: the master of the delta arm's Dynamixel bus. It brings the three
//! joint servos up (a broadcast ping that finds each one, a read of where they stand, their
//! goals set to it, then the torque on, one servo at a time), then every round writes the
//! joints' goals in one sync write and reads their positions and velocities in one sync read.
//! No IO: the shell gives it time, packets and the target, and writes what it asks for.
//!
//! A bus has one master and half-duplex answers, so one instruction waits for answers at a
//! time (a sync read's answers come in turn, id by id). A round whose answers are not all in
//! by the next round is lost (counted); [`LOST_AFTER_ROUNDS`] in a row and the bus is taken
//! as gone (a cable out, a servo rebooting with its torque off): it is brought up again from
//! the ping, and the joints' goals are held off until it is.

use omav_wire::dynamixel::{self as dxl, inst, table, Packet};

/// The delta arm's servos' ids on the bus, joint 0 first.
pub const ARM_SERVO_IDS: [u8; 3] = [1, 2, 3];
/// Rounds in a row without every answer before the bus is brought up again (each lost round
/// is followed by a period's wait for its late answers: 5 rounds are 50 ms at 200 Hz).
pub const LOST_AFTER_ROUNDS: u32 = 5;
/// How long a bring-up instruction waits for its answers (ns).
pub const BRING_UP_TIMEOUT_NS: u64 = 20_000_000;

/// Where the bus's bring-up stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// A broadcast ping: every servo of [`ARM_SERVO_IDS`] must answer.
    Ping,
    /// Where they stand (their goals are set to it before the torque comes on).
    Align,
    /// The torque on, servo by servo (index of the next one).
    Torque(usize),
    /// Goals and readings, a round every period.
    Run,
}

/// What the bus has done, for `system/link` and the run's counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BusStats {
    /// Instructions sent, and answers taken.
    pub requests: u64,
    pub answers: u64,
    /// Rounds with every servo's reading (the link's frames).
    pub rounds: u64,
    /// Rounds (and bring-up instructions) whose answers did not all come.
    pub timeouts: u64,
    /// Answers with an error byte (a refused instruction, a hardware alert).
    pub servo_errors: u64,
    /// Answers nobody asked for (another id, a second answer, a stray status).
    pub unexpected: u64,
    /// Answers that came after their instruction was given up on (dropped; the next
    /// instruction waits for them, a period at most, so none is taken for its answers).
    pub late: u64,
    /// Sync writes of the goals.
    pub goal_writes: u64,
    /// Times the bus was brought up (1 when it never dropped).
    pub bring_ups: u64,
}

/// One round's reading: each joint's angle (rad, 0 at the horn's centre) and rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointReading {
    pub joint_rad: [f64; 3],
    pub joint_rate_radps: [f64; 3],
}

/// The master of the arm's bus.
#[derive(Debug, Clone)]
pub struct ArmBus {
    pub phase: Phase,
    period_ns: u64,
    next_round_ns: u64,
    /// The instruction waiting for answers: when it went, and whose answers are still due.
    waiting: Option<(u64, u8)>,
    due: [bool; 3],
    /// The answers of an instruction given up on, which may still come, and until when the
    /// bus waits for them.
    late: [bool; 3],
    drain_until_ns: u64,
    /// This round's answers (position count, velocity in the servo's unit).
    got: [(i32, i32); 3],
    /// The servos' model numbers, from the ping.
    pub models: [u16; 3],
    lost_in_row: u32,
    pub stats: BusStats,
}

impl ArmBus {
    /// A master that reads and writes the servos every `period_ns`.
    pub fn new(period_ns: u64) -> Self {
        Self {
            phase: Phase::Ping,
            period_ns: period_ns.max(1),
            next_round_ns: 0,
            waiting: None,
            due: [false; 3],
            late: [false; 3],
            drain_until_ns: 0,
            got: [(0, 0); 3],
            models: [0; 3],
            lost_in_row: 0,
            stats: BusStats::default(),
        }
    }

    /// Whether the servos are up and holding their goals.
    pub fn running(&self) -> bool {
        self.phase == Phase::Run
    }

    fn expect(&mut self, now_ns: u64, instruction: u8, ids: &[bool; 3]) {
        self.waiting = Some((now_ns, instruction));
        self.due = *ids;
        self.stats.requests += 1;
    }

    /// The line went down: what waits is given up, and the bus is brought up again when it
    /// returns (the servos may have lost power with it).
    pub fn line_down(&mut self) {
        self.waiting = None;
        self.late = [false; 3];
        if self.phase != Phase::Ping {
            self.phase = Phase::Ping;
        }
    }

    /// Time has come to `now_ns`: what waits too long is given up, and the next instruction
    /// is appended to `out` (the goals `goal_rad`, if any, go in the round's sync write).
    pub fn step(&mut self, now_ns: u64, goal_rad: Option<&[f64; 3]>, out: &mut Vec<u8>) {
        if let Some((at, _)) = self.waiting {
            let limit = if self.phase == Phase::Run { self.period_ns } else { BRING_UP_TIMEOUT_NS };
            if now_ns.saturating_sub(at) < limit {
                return;
            }
            self.stats.timeouts += 1;
            self.waiting = None;
            // Its answers may still come: the bus waits for them (or a period more) before the
            // next instruction, so that no late answer is ever taken for the next one's.
            self.late = self.due;
            self.drain_until_ns = now_ns + self.period_ns;
            if self.phase == Phase::Run {
                self.lost_in_row += 1;
                if self.lost_in_row >= LOST_AFTER_ROUNDS {
                    self.phase = Phase::Ping;
                }
            } else {
                self.phase = Phase::Ping;
            }
        }
        if self.late.iter().any(|&l| l) {
            if now_ns < self.drain_until_ns {
                return;
            }
            // Never came: gone for good (counted in the timeout already).
            self.late = [false; 3];
        }
        let all = [true; 3];
        match self.phase {
            Phase::Ping => {
                dxl::encode_ping(out, dxl::BROADCAST_ID);
                self.expect(now_ns, inst::PING, &all);
            }
            Phase::Align => {
                dxl::encode_sync_read(out, table::PRESENT_POSITION, 4, &ARM_SERVO_IDS);
                self.expect(now_ns, inst::SYNC_READ, &all);
            }
            Phase::Torque(k) => {
                if k == 0 {
                    // Each goal where its servo stands: the torque holds the arm there.
                    let v = [0, 1, 2].map(|j| (ARM_SERVO_IDS[j], self.got[j].0));
                    dxl::encode_sync_write_u32(out, table::GOAL_POSITION, &v);
                }
                dxl::encode_write(out, ARM_SERVO_IDS[k], table::TORQUE_ENABLE, &[1]);
                let mut one = [false; 3];
                one[k] = true;
                self.expect(now_ns, inst::WRITE, &one);
            }
            Phase::Run => {
                if now_ns < self.next_round_ns {
                    return;
                }
                // The rounds keep their period; one that is late by more than a period starts
                // the count again from now (no burst to catch up).
                self.next_round_ns = if now_ns - self.next_round_ns > self.period_ns { now_ns } else { self.next_round_ns } + self.period_ns;
                if let Some(g) = goal_rad {
                    let v = [0, 1, 2].map(|k| (ARM_SERVO_IDS[k], dxl::count_of_rad(g[k]).clamp(0, table::COUNTS_PER_REV - 1)));
                    dxl::encode_sync_write_u32(out, table::GOAL_POSITION, &v);
                    self.stats.goal_writes += 1;
                }
                // Velocity (128) and position (132) in one read.
                dxl::encode_sync_read(out, table::PRESENT_VELOCITY, 8, &ARM_SERVO_IDS);
                self.expect(now_ns, inst::SYNC_READ, &all);
            }
        }
    }

    /// An answer from the bus; a round's reading once its last answer is in. An answer that
    /// completes a bring-up instruction moves the bring-up on (the shell calls
    /// [`Self::step`] after it, which sends the next one at once).
    pub fn take(&mut self, p: &Packet) -> Option<JointReading> {
        if let Some(k) = ARM_SERVO_IDS.iter().position(|&id| id == p.id).filter(|&k| self.late[k] && p.instruction == inst::STATUS) {
            self.late[k] = false;
            self.stats.late += 1;
            return None;
        }
        let Some((_, instruction)) = self.waiting else {
            self.stats.unexpected += 1;
            return None;
        };
        let Some(k) = ARM_SERVO_IDS.iter().position(|&id| id == p.id).filter(|&k| self.due[k]) else {
            self.stats.unexpected += 1;
            return None;
        };
        if p.instruction != inst::STATUS {
            self.stats.unexpected += 1;
            return None;
        }
        self.stats.answers += 1;
        self.due[k] = false;
        if p.error != 0 {
            self.stats.servo_errors += 1;
            // A servo that refuses or alerts is brought up again (an alert turns its torque off).
            self.waiting = None;
            self.phase = Phase::Ping;
            return None;
        }
        let prm = p.params();
        match (self.phase, instruction) {
            (Phase::Ping, inst::PING) => match p.ping_answer() {
                Some((model, _)) => self.models[k] = model,
                None => self.stats.unexpected += 1,
            },
            (Phase::Align, inst::SYNC_READ) if prm.len() == 4 => self.got[k].0 = i32::from_le_bytes([prm[0], prm[1], prm[2], prm[3]]),
            (Phase::Run, inst::SYNC_READ) if prm.len() == 8 => {
                self.got[k] = (i32::from_le_bytes([prm[4], prm[5], prm[6], prm[7]]), i32::from_le_bytes([prm[0], prm[1], prm[2], prm[3]]));
            }
            (Phase::Torque(_), inst::WRITE) => {}
            _ => self.stats.unexpected += 1,
        }
        if self.due.iter().any(|&d| d) {
            return None;
        }
        self.waiting = None;
        match self.phase {
            Phase::Ping => self.phase = Phase::Align,
            Phase::Align => self.phase = Phase::Torque(0),
            Phase::Torque(k) if k + 1 < ARM_SERVO_IDS.len() => self.phase = Phase::Torque(k + 1),
            Phase::Torque(_) => {
                self.phase = Phase::Run;
                self.stats.bring_ups += 1;
                self.lost_in_row = 0;
                self.next_round_ns = 0;
            }
            Phase::Run => {
                self.stats.rounds += 1;
                self.lost_in_row = 0;
                return Some(JointReading { joint_rad: self.got.map(|(c, _)| dxl::rad_of_count(c)), joint_rate_radps: self.got.map(|(_, v)| v as f64 * table::VELOCITY_UNIT_RADPS) });
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The bus and an emulated chain on one wire: what the master sends the chain answers.
    fn exchange(bus: &mut ArmBus, chain: &mut dxl::Chain, now: u64, goal: Option<&[f64; 3]>) -> Option<JointReading> {
        let mut out = Vec::new();
        bus.step(now, goal, &mut out);
        let mut d = dxl::Deframer::new();
        d.push(&out);
        let mut answers = Vec::new();
        while let Some(p) = d.next() {
            chain.handle(&p, &mut answers);
        }
        let mut d = dxl::Deframer::new();
        d.push(&answers);
        let mut r = None;
        while let Some(p) = d.next() {
            r = bus.take(&p).or(r);
        }
        r
    }

    #[test]
    fn the_bus_comes_up_holding_where_the_servos_stand_then_reads_and_writes_every_round() {
        let mut chain = dxl::Chain::new(&ARM_SERVO_IDS);
        for (k, s) in chain.servos.iter_mut().enumerate() {
            s.set_present(dxl::count_of_rad(0.1 * (k as f64 + 1.0)), 0.0);
        }
        let mut bus = ArmBus::new(5_000_000);
        let mut t = 0;
        while !bus.running() {
            assert!(exchange(&mut bus, &mut chain, t, None).is_none());
            t += 100_000;
            assert!(t < 10_000_000, "the bring-up takes five instructions");
        }
        assert_eq!(bus.models, [table::MODEL_XM430_W350; 3]);
        assert!(chain.servos.iter().all(|s| s.torque_on()));
        // Before any goal: the servos hold where they stood.
        let r = exchange(&mut bus, &mut chain, t, None).expect("a round's reading");
        assert!((r.joint_rad[2] - 0.3).abs() < 1e-3);
        assert_eq!(chain.stats.goals, 0);
        // A goal goes in the next round's sync write; not before the period is up.
        assert!(exchange(&mut bus, &mut chain, t + 1_000_000, Some(&[0.2, 0.2, 0.2])).is_none());
        exchange(&mut bus, &mut chain, t + 5_000_000, Some(&[0.2, 0.2, 0.2])).expect("a reading");
        assert_eq!(chain.servos.iter().map(|s| s.goal_position()).collect::<Vec<_>>(), [dxl::count_of_rad(0.2); 3]);
        assert_eq!((bus.stats.timeouts, bus.stats.servo_errors, bus.stats.unexpected, bus.stats.bring_ups), (0, 0, 0, 1));
    }

    #[test]
    fn a_silent_bus_is_lost_after_its_rounds_and_brought_up_again() {
        let mut chain = dxl::Chain::new(&ARM_SERVO_IDS);
        let mut bus = ArmBus::new(5_000_000);
        let mut t = 0;
        while !bus.running() {
            exchange(&mut bus, &mut chain, t, None);
            t += 100_000;
        }
        // Nobody answers any more (the cable is out).
        let mut out = Vec::new();
        // Each lost round, then a period's wait for its late answers.
        for _ in 0..2 * LOST_AFTER_ROUNDS {
            out.clear();
            bus.step(t, None, &mut out);
            t += 5_000_000;
        }
        assert_eq!(bus.phase, Phase::Ping, "the bus is brought up again");
        assert_eq!(bus.stats.timeouts, LOST_AFTER_ROUNDS as u64);
        // A servo that answers twice, or one that was not asked: counted, not taken.
        let mut a = Vec::new();
        dxl::encode(&mut a, 9, inst::STATUS, Some(0), &[0, 0, 0]);
        let mut d = dxl::Deframer::new();
        d.push(&a);
        assert!(bus.take(&d.next().unwrap()).is_none());
        assert_eq!(bus.stats.unexpected, 1);
    }

    #[test]
    fn answers_after_their_round_was_given_up_are_late_and_the_next_round_waits_for_them() {
        let mut chain = dxl::Chain::new(&ARM_SERVO_IDS);
        let mut bus = ArmBus::new(5_000_000);
        let mut t = 0;
        while !bus.running() {
            exchange(&mut bus, &mut chain, t, None);
            t += 100_000;
        }
        let answer = |chain: &mut dxl::Chain, request: &[u8]| {
            let mut d = dxl::Deframer::new();
            d.push(request);
            let mut a = Vec::new();
            while let Some(p) = d.next() {
                chain.handle(&p, &mut a);
            }
            a
        };
        let take = |bus: &mut ArmBus, bytes: &[u8]| {
            let mut d = dxl::Deframer::new();
            d.push(bytes);
            let mut got = None;
            while let Some(p) = d.next() {
                got = bus.take(&p).or(got);
            }
            got
        };
        // A round whose answers are held up past the next round's time (a stalled machine).
        let mut out = Vec::new();
        bus.step(t, None, &mut out);
        let held_up = answer(&mut chain, &out);
        let mut next = Vec::new();
        bus.step(t + 5_000_000, None, &mut next);
        assert!(next.is_empty(), "no instruction while the late answers may still come");
        // They come: late, dropped; the next round goes out and is read whole, its own values.
        assert!(take(&mut bus, &held_up).is_none());
        for s in chain.servos.iter_mut() {
            s.set_present(dxl::count_of_rad(0.25), 0.0);
        }
        bus.step(t + 6_000_000, None, &mut next);
        assert!(!next.is_empty());
        let r = take(&mut bus, &answer(&mut chain, &next)).expect("the next round's reading");
        assert!(r.joint_rad.iter().all(|j| (j - 0.25).abs() < 1e-3), "{r:?}");
        assert_eq!((bus.stats.timeouts, bus.stats.late, bus.stats.unexpected), (1, 3, 0));
        // Answers that never come: after a period more the rounds go on.
        let mut out = Vec::new();
        bus.step(t + 20_000_000, None, &mut out);
        let mut silent = Vec::new();
        bus.step(t + 25_000_000, None, &mut silent);
        assert!(silent.is_empty());
        bus.step(t + 30_000_000, None, &mut silent);
        assert!(!silent.is_empty(), "the drain ends after a period");
        assert_eq!(bus.stats.timeouts, 2);
    }

    #[test]
    fn a_servo_that_refuses_brings_the_bus_up_again() {
        let mut bus = ArmBus::new(5_000_000);
        let mut out = Vec::new();
        bus.step(0, None, &mut out);
        let mut a = Vec::new();
        dxl::encode(&mut a, 1, inst::STATUS, Some(dxl::err::ALERT), &[0xFC, 0x03, 46]);
        let mut d = dxl::Deframer::new();
        d.push(&a);
        assert!(bus.take(&d.next().unwrap()).is_none());
        assert_eq!((bus.stats.servo_errors, bus.phase), (1, Phase::Ping));
    }
}
