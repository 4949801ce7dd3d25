//! The set's time in real time: the tick clock that drives `sim/clock` (the plant's in
//! simulation, the clock service's on the vehicle), and the mapping a driver stamps a device's
//! sample with when the device's own clock is not the set's ([`SetTime`]: on the vehicle a
//! flight controller counts from its boot and Motive from its start).

/// Real time: tick k is due at `start + k·dt` on CLOCK_MONOTONIC, from the first moment the
/// set was ready (the plant) or from the set's epoch (the clock service). A tick that starts
/// more than a period late is counted.
#[derive(Debug, Clone)]
pub struct TickClock {
    dt_ns: u64,
    start: Option<u64>,
    pub k: u64,
    pub late_ticks: u64,
}

impl TickClock {
    /// A clock that starts at the first call of [`TickClock::due`].
    pub fn new(dt_ns: u64) -> Self {
        Self { dt_ns, start: None, k: 0, late_ticks: 0 }
    }

    /// A clock whose tick 0 was at monotonic `start_ns`, resumed at the first tick not yet
    /// due at `now_ns` (a restarted clock service goes on with the set's epoch: the ticks it
    /// was dead for are not played, and not counted late).
    pub fn resumed(dt_ns: u64, start_ns: u64, now_ns: u64) -> Self {
        let k = now_ns.saturating_sub(start_ns).div_ceil(dt_ns);
        Self { dt_ns, start: Some(start_ns), k, late_ticks: 0 }
    }

    /// The monotonic time of tick 0, once started.
    pub fn start_ns(&self) -> Option<u64> {
        self.start
    }

    /// The set's time of tick k (ns since tick 0).
    pub fn stamp_ns(&self) -> u64 {
        self.k * self.dt_ns
    }

    /// Is tick k due at monotonic `now_ns`? (The first call starts a clock made by `new`.)
    pub fn due(&mut self, now_ns: u64) -> bool {
        let start = *self.start.get_or_insert(now_ns);
        let due = start + self.k * self.dt_ns;
        if now_ns < due {
            return false;
        }
        if now_ns > due + self.dt_ns {
            self.late_ticks += 1;
        }
        true
    }

    /// The monotonic time tick k falls due (now, for a clock not yet started).
    pub fn due_ns(&self) -> u64 {
        self.start.map_or_else(omav_runtime::monotonic_ns, |s| s + self.k * self.dt_ns)
    }

    /// Tick k was played.
    pub fn advance(&mut self) {
        self.k += 1;
    }
}

/// The set's time at a monotonic instant, learnt from `sim/clock` (each message's stamp is
/// the set's time, its publish time the monotonic time it left): what a driver stamps a
/// device's sample with on the vehicle, where the device's clock is its own.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SetTime {
    /// The set's time less the monotonic clock (ns), from the newest clock message.
    offset_ns: Option<i64>,
}

impl SetTime {
    /// A `sim/clock` message arrived.
    pub fn on_clock(&mut self, stamp_ns: u64, publish_ns: u64) {
        self.offset_ns = Some(stamp_ns as i64 - publish_ns as i64);
    }

    /// The set's time at monotonic `t_ns`; None before the first clock message (a sample
    /// then has no time in the set: the driver counts it and drops it).
    pub fn at(&self, t_ns: u64) -> Option<u64> {
        self.offset_ns.map(|d| (t_ns as i64 + d).max(0) as u64)
    }
}

/// What a driver stamps a device's sample with: in simulation the device's own stamp (the
/// plant's clock) but never before the newest tick seen; on the vehicle the set's time at the
/// sample's receipt ([`SetTime`]), a sample before the first tick counted and dropped.
#[derive(Debug, Clone, Copy, Default)]
pub struct Stamper {
    restamps: bool,
    set: SetTime,
    /// The newest tick's stamp (the set's time).
    pub now: u64,
    /// Samples that came before the set's first tick (the vehicle only).
    pub unclocked: u64,
}

impl Stamper {
    /// `restamps`: [`crate::SourceKind::restamps`] of the run.
    pub fn new(restamps: bool) -> Self {
        Self { restamps, ..Default::default() }
    }

    /// A `sim/clock` message arrived.
    pub fn on_clock(&mut self, c: &omav_messages::SimClock) {
        self.now = self.now.max(c.header.stamp_ns);
        self.set.on_clock(c.header.stamp_ns, c.header.publish_ns);
    }

    /// Restamps a sample the device stamped `*stamp_ns`, received at monotonic `receipt_ns`,
    /// and returns the time its freshness is judged at; None: drop it (counted in
    /// `unclocked`). In simulation the stamp stays the device's (the plant's clock).
    pub fn restamp(&mut self, stamp_ns: &mut u64, receipt_ns: u64) -> Option<u64> {
        let now = self.stamp(*stamp_ns, receipt_ns)?;
        if self.restamps {
            *stamp_ns = now;
        }
        Some(now)
    }

    /// The time a sample the device stamped `device_ns`, received at monotonic `receipt_ns`,
    /// is taken at; None: drop it (counted in `unclocked`).
    pub fn stamp(&mut self, device_ns: u64, receipt_ns: u64) -> Option<u64> {
        if !self.restamps {
            return Some(self.now.max(device_ns));
        }
        let s = self.set.at(receipt_ns);
        if s.is_none() {
            self.unclocked += 1;
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_fall_due_on_the_clock_and_late_ones_are_counted() {
        let mut c = TickClock::new(1000);
        assert!(c.due(50_000), "tick 0 at the start");
        c.advance();
        assert!(!c.due(50_999));
        assert!(c.due(51_000));
        assert_eq!(c.late_ticks, 0);
        c.advance();
        assert!(c.due(53_500), "tick 2 due at 52 000, started 1.5 periods late");
        assert_eq!(c.late_ticks, 1);
    }

    #[test]
    fn a_resumed_clock_goes_on_from_the_epoch_without_replaying_the_gap() {
        let mut c = TickClock::resumed(1000, 10_000, 25_500);
        assert_eq!(c.k, 16, "ticks 0..=15 were due before the restart");
        assert_eq!(c.stamp_ns(), 16_000);
        assert!(!c.due(25_999));
        assert!(c.due(26_000));
        assert_eq!(c.late_ticks, 0);
        assert_eq!(TickClock::resumed(1000, 10_000, 10_000).k, 0, "at the epoch itself: tick 0");
    }

    #[test]
    fn set_time_maps_a_receipt_onto_the_clock() {
        let mut s = SetTime::default();
        assert_eq!(s.at(5_000), None, "no clock seen: no time");
        s.on_clock(2_000, 1_000_000);
        assert_eq!(s.at(1_000_500), Some(2_500));
        assert_eq!(s.at(10), Some(0), "before the epoch is the epoch, never a wrapped u64");
    }

    #[test]
    fn the_vehicle_stamps_on_receipt_and_the_simulator_keeps_the_devices_stamp() {
        let clock = |stamp_ns, publish_ns| omav_messages::SimClock { header: omav_messages::Header { seq: 0, stamp_ns, origin_ns: 0, publish_ns }, tick: 0, dt_ns: 1 };
        let mut sim = Stamper::new(false);
        sim.on_clock(&clock(7_000, 1_000_000));
        assert_eq!(sim.stamp(9_000, 1_000_100), Some(9_000), "the plant's stamp");
        assert_eq!(sim.stamp(5_000, 1_000_100), Some(7_000), "never before the newest tick");
        let mut hw = Stamper::new(true);
        assert_eq!(hw.stamp(123_456_789, 50), None, "a flight controller's boot time is not the set's");
        assert_eq!(hw.unclocked, 1);
        hw.on_clock(&clock(2_000, 1_000_000));
        assert_eq!(hw.stamp(123_456_789, 1_000_300), Some(2_300), "the set's time at receipt");
        let mut s = 123_456_789;
        assert_eq!(hw.restamp(&mut s, 1_000_400), Some(2_400));
        assert_eq!(s, 2_400, "the sample carries the set's time");
        let mut s = 5_000;
        assert_eq!(sim.restamp(&mut s, 1_000_400), Some(7_000));
        assert_eq!(s, 5_000, "the simulator's sample keeps the plant's stamp");
    }
}
