//! `clock`: the set's time on the vehicle. In simulation the plant's ticks are the set's clock
//! (`sim/clock`, 1 kHz, the estimator's and the trajectory's control ticks among them); on
//! the vehicle no plant runs, and this service publishes the same ticks on CLOCK_MONOTONIC
//! from the set's epoch (`run.source = "hardware"`). The epoch is kept in the run directory,
//! so a restarted clock goes on with the set's time instead of starting it again (the
//! estimator would see time run backwards); the ticks it was dead for are not played. It ends
//! after `--duration`, else when the supervisor stops the set: the vehicle's task does not end
//! the set, the operator's `land` and the unit's stop do.

use omav_experiment::Resolved;
use omav_kit::clock::TickClock;
use omav_kit::{Out, Service, ServiceArgs, ServiceError, TOPIC_QOS};
use omav_messages::topics as t;
use omav_messages::{Header, SimClock};
use omav_runtime::{monotonic_ns, LoopEnd};
use std::path::Path;

/// The loop's backstop wake (its heartbeat and a stop are seen at least this often): the
/// ticks themselves wake it by a timer armed at the next one's time (`omav_runtime::TickTimer`;
/// the WaitSet's own interval is whole milliseconds, and with a 100 µs interval the ticks
/// left up to a period late, 4.6–5.7 % by more than a period on the rig).
pub const CLOCK_INTERVAL: core::time::Duration = core::time::Duration::from_millis(50);

/// The file in the run directory that holds the set's epoch (monotonic ns of tick 0).
pub const EPOCH_FILE: &str = "clock-epoch";

/// The set's epoch: the one a first start writes, or the one a restart finds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Epoch {
    /// This start set the epoch (now).
    Started(u64),
    /// A restart: the set's epoch, written by the first start.
    Resumed(u64),
}

impl Epoch {
    /// The epoch in `run_dir` if there is one (a restart must find it), else a new one at
    /// `now_ns`, written there.
    pub fn of_run(run_dir: &Path, restart: u32, now_ns: u64) -> Result<Epoch, ServiceError> {
        let path = run_dir.join(EPOCH_FILE);
        if restart > 0 {
            let text = std::fs::read_to_string(&path).map_err(|source| ServiceError::File { path: path.clone(), source })?;
            let ns = text.trim().parse::<u64>().map_err(|e| ServiceError::File { path: path.clone(), source: std::io::Error::new(std::io::ErrorKind::InvalidData, e) })?;
            return Ok(Epoch::Resumed(ns));
        }
        omav_kit::files::write_private(&path, now_ns.to_string().as_bytes()).map_err(|source| ServiceError::File { path, source })?;
        Ok(Epoch::Started(now_ns))
    }

    pub fn ns(self) -> u64 {
        match self {
            Epoch::Started(n) | Epoch::Resumed(n) => n,
        }
    }
}

/// The clock's message for its current tick, left at monotonic `now_ns`.
pub fn tick_message(clock: &TickClock, dt_ns: u64, now_ns: u64) -> SimClock {
    SimClock { header: Header { seq: 0, stamp_ns: clock.stamp_ns(), origin_ns: now_ns, publish_ns: now_ns }, tick: clock.k, dt_ns }
}

pub fn run(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = Service::Clock.name();
    if args.lockstep || args.source != omav_kit::SourceKind::Hardware {
        return Err(ServiceError::Peer(format!("{me}: the vehicle's clock runs in real time on `run.source = \"hardware\"` only (in simulation the plant keeps the set's time)")));
    }
    let (p, wake) = omav_kit::open(args, me)?;
    let mut o_clock = Out::new(&p, &t::SIM_CLOCK, &TOPIC_QOS, false, me)?;
    let dt_ns = (1e9 / res.plant.integration.rate_hz).round() as u64;
    let now = monotonic_ns();
    let epoch = Epoch::of_run(&args.run_dir, args.restart, now)?;
    let mut clock = TickClock::resumed(dt_ns, epoch.ns(), now);
    tracing::info!(service = me, epoch_ns = epoch.ns(), tick = clock.k, resumed = matches!(epoch, Epoch::Resumed(_)), "the set's clock runs");
    let end_tick = args.duration_s.map(|d| (d * res.plant.integration.rate_hz).round() as u64);
    let timer = omav_runtime::TickTimer::new().map_err(|e| ServiceError::Peer(format!("{me}: timerfd: {e}")))?;
    let io = omav_runtime::IoSources { timer: Some(&timer), ..Default::default() };
    let end = omav_runtime::run_loop_on(&wake, io, CLOCK_INTERVAL, || {
        let now = monotonic_ns();
        while clock.due(now) {
            if end_tick.is_some_and(|n| clock.k >= n) {
                return Ok(false);
            }
            o_clock.send(tick_message(&clock, dt_ns, now))?;
            clock.advance();
        }
        timer.arm_at(clock.due_ns()).map_err(|e| omav_runtime::RuntimeError::Io { topic: "timer", reason: e.to_string() })?;
        Ok(true)
    })?;
    if clock.late_ticks > 0 {
        tracing::warn!(service = me, late_ticks = clock.late_ticks, ticks = clock.k, "ticks left more than a period late");
    }
    omav_kit::counters::write(args, Service::Clock, &omav_kit::counters::Clock { ticks: clock.k, late_ticks: clock.late_ticks, epoch_ns: epoch.ns() })?;
    Ok(end)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_restart_resumes_the_sets_epoch_and_a_first_start_sets_it() {
        let dir = std::env::temp_dir().join(format!("omav-clock-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        assert!(Epoch::of_run(&dir, 1, 5).is_err(), "a restart without the first start's epoch is an error, not a new time");
        assert_eq!(Epoch::of_run(&dir, 0, 1_000).unwrap(), Epoch::Started(1_000));
        assert_eq!(Epoch::of_run(&dir, 2, 9_999).unwrap(), Epoch::Resumed(1_000));
        std::fs::write(dir.join(EPOCH_FILE), "not a number").unwrap();
        assert!(Epoch::of_run(&dir, 1, 5).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn ticks_carry_the_sets_time_from_the_epoch() {
        let mut c = TickClock::resumed(1_000_000, 10_000_000, 12_500_000);
        assert!(c.due(13_000_000));
        let m = tick_message(&c, 1_000_000, 13_000_100);
        assert_eq!((m.tick, m.header.stamp_ns, m.dt_ns), (3, 3_000_000, 1_000_000));
        c.advance();
        assert!(!c.due(13_999_999));
    }
}
