//! The bridge's watchdog, free of ports and clocks.

use omav_messages::lost;

/// The bridge takes the controller for lost past this silence (ns), then asks the flight
/// controller to hold: three control periods.
pub const CONTROL_TIMEOUT_NS: u64 = 15_000_000;

/// Watches the controller's wrenches and the supervisor's view. With the controller silent
/// past [`CONTROL_TIMEOUT_NS`], or the supervisor newly saying it is lost, a failsafe frame is
/// due, then one per control period (or per silence, if shorter) while the silence lasts. A
/// failsafe frame's stamp continues the last wrench's by the silence.
#[derive(Debug, Clone)]
pub struct Watchdog {
    period_ns: u64,
    /// The newest wrench's stamp and its arrival (monotonic).
    last_stamp: u64,
    last_at: Option<u64>,
    /// When the last failsafe frame was sent.
    failsafe_at: u64,
    /// The supervisor's lost bits, and whether the controller's loss is news since the last
    /// poll.
    pub supervisor_lost: u32,
    controller_lost_news: bool,
}

impl Watchdog {
    pub fn new(period_ns: u64) -> Self {
        Self { period_ns, last_stamp: 0, last_at: None, failsafe_at: 0, supervisor_lost: 0, controller_lost_news: false }
    }

    /// `system/mode` said these services are lost.
    pub fn on_mode(&mut self, reason: u32) {
        self.controller_lost_news |= reason & lost::CONTROL != 0 && self.supervisor_lost & lost::CONTROL == 0;
        self.supervisor_lost = reason;
    }

    /// A wrench of this stamp arrived at monotonic `now_ns`.
    pub fn on_wrench(&mut self, stamp_ns: u64, now_ns: u64) {
        self.last_stamp = stamp_ns;
        self.last_at = Some(now_ns);
    }

    /// At the end of a wake-up: the stamp of a failsafe frame due now, if one is. `got`: a
    /// wrench arrived in this wake-up (no failsafe then).
    pub fn poll(&mut self, now_ns: u64, got: bool) -> Option<u64> {
        let news = std::mem::take(&mut self.controller_lost_news);
        let at = self.last_at?;
        if got {
            return None;
        }
        let silent = now_ns.saturating_sub(at);
        if (silent > CONTROL_TIMEOUT_NS || news) && now_ns.saturating_sub(self.failsafe_at) >= self.period_ns.min(silent) {
            self.failsafe_at = now_ns;
            return Some(self.last_stamp + silent);
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: u64 = 5_000_000;
    const MS: u64 = 1_000_000;

    #[test]
    fn nothing_before_the_first_wrench_nor_while_they_flow() {
        let mut w = Watchdog::new(P);
        assert_eq!(w.poll(100 * MS, false), None, "no wrench yet: nothing to hold on");
        w.on_wrench(10 * MS, 100 * MS);
        assert_eq!(w.poll(100 * MS, true), None);
        assert_eq!(w.poll(100 * MS + CONTROL_TIMEOUT_NS, false), None, "at the timeout, not yet past it");
    }

    #[test]
    fn a_silent_controller_gets_failsafe_frames_one_period_apart() {
        let mut w = Watchdog::new(P);
        w.on_wrench(10 * MS, 100 * MS);
        let t1 = 100 * MS + CONTROL_TIMEOUT_NS + 1;
        assert_eq!(w.poll(t1, false), Some(10 * MS + CONTROL_TIMEOUT_NS + 1), "the stamp continues the last by the silence");
        assert_eq!(w.poll(t1 + P - 1, false), None);
        assert!(w.poll(t1 + P, false).is_some());
        w.on_wrench(50 * MS, t1 + P + 1);
        assert_eq!(w.poll(t1 + P + 1, true), None, "the controller is back");
    }

    #[test]
    fn the_supervisors_word_acts_before_the_timeout() {
        let mut w = Watchdog::new(P);
        w.on_wrench(10 * MS, 100 * MS);
        w.on_mode(lost::CONTROL);
        assert_eq!(w.poll(101 * MS, false), Some(11 * MS), "news of the controller's loss: at once");
        w.on_mode(lost::CONTROL);
        assert_eq!(w.poll(102 * MS, false), None, "the same loss again is no news");
        w.on_mode(0);
        w.on_mode(lost::CONTROL | lost::ESTIMATE);
        assert!(w.poll(107 * MS, false).is_some(), "lost, found, lost again is news");
    }
}
