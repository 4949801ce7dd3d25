//! The controller shell's decision in real time: on which wake-up to step, and for which
//! stamp. Free of ports and clocks.

/// The controller takes its estimate for lost past this silence (ns): two control periods
/// and a margin for the real-time jitter.
pub const ESTIMATE_TIMEOUT_NS: u64 = 12_000_000;
/// ... and its setpoint.
pub const SETPOINT_TIMEOUT_NS: u64 = 12_000_000;

/// What one wake-up brought.
#[derive(Debug, Clone, Copy, Default)]
pub struct Inputs {
    /// Monotonic time of the wake-up.
    pub now_ns: u64,
    /// The stamp of a new estimate, if one arrived.
    pub new_estimate: Option<u64>,
    /// Some estimate has ever arrived.
    pub have_estimate: bool,
    /// The setpoint's stamp, if one has ever arrived.
    pub setpoint: Option<u64>,
    pub new_setpoint: bool,
    /// The estimate is stale (own timeout) or the supervisor says the EKF is lost.
    pub estimate_lost: bool,
    pub setpoint_stale: bool,
    /// `system/mode`'s lost bits changed.
    pub mode_changed: bool,
}

/// A new estimate triggers the step; before the estimator runs, the setpoint does. With the
/// estimate lost (or the setpoint stale), a new setpoint, a change of mode, or a control
/// period of silence does, on stamps one period apart, so that the failsafe acts without the
/// estimator. A stamp is stepped at most once.
#[derive(Debug, Clone)]
pub struct Trigger {
    period_ns: u64,
    last_stamp: Option<u64>,
    stepped_at: u64,
}

impl Trigger {
    pub fn new(period_ns: u64) -> Self {
        Self { period_ns, last_stamp: None, stepped_at: 0 }
    }

    /// The stamp to step for now, if any.
    pub fn decide(&mut self, i: &Inputs) -> Option<u64> {
        let silent = i.now_ns.saturating_sub(self.stepped_at) >= self.period_ns;
        let stamp = match (i.new_estimate, !i.have_estimate && i.new_setpoint) {
            (Some(e), _) if !i.estimate_lost => Some(e),
            (None, true) => i.setpoint,
            _ if i.have_estimate && (i.estimate_lost || i.setpoint_stale) && (i.new_setpoint || i.mode_changed || silent) => Some(self.last_stamp.map_or(0, |s| s + self.period_ns)),
            _ => None,
        }?;
        i.setpoint?;
        if self.last_stamp == Some(stamp) {
            return None;
        }
        self.last_stamp = Some(stamp);
        self.stepped_at = i.now_ns;
        Some(stamp)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: u64 = 5_000_000;

    fn base(now: u64) -> Inputs {
        Inputs { now_ns: now, have_estimate: true, setpoint: Some(0), ..Default::default() }
    }

    #[test]
    fn steps_on_each_new_estimate_once() {
        let mut t = Trigger::new(P);
        assert_eq!(t.decide(&Inputs { new_estimate: Some(5 * P), ..base(10) }), Some(5 * P));
        assert_eq!(t.decide(&Inputs { new_estimate: Some(5 * P), ..base(20) }), None, "the same stamp is not stepped twice");
        assert_eq!(t.decide(&base(30)), None, "nothing new, nothing lost: no step");
    }

    #[test]
    fn before_the_estimator_the_setpoint_triggers() {
        let mut t = Trigger::new(P);
        let i = Inputs { now_ns: 1, have_estimate: false, setpoint: Some(P), new_setpoint: true, ..Default::default() };
        assert_eq!(t.decide(&i), Some(P));
        let no_sp = Inputs { now_ns: 2, new_estimate: Some(2 * P), have_estimate: true, ..Default::default() };
        assert_eq!(t.decide(&no_sp), None, "no step without a setpoint");
    }

    #[test]
    fn with_the_estimate_lost_it_steps_on_its_own_one_period_apart() {
        let mut t = Trigger::new(P);
        assert_eq!(t.decide(&Inputs { new_estimate: Some(10 * P), ..base(1_000) }), Some(10 * P));
        let lost = |now| Inputs { estimate_lost: true, ..base(now) };
        assert_eq!(t.decide(&lost(1_000 + P / 2)), None, "within a period of the last step");
        assert_eq!(t.decide(&lost(1_000 + P)), Some(11 * P), "a period of silence steps the failsafe");
        assert_eq!(t.decide(&lost(1_000 + 2 * P)), Some(12 * P));
        // A late estimate from a lost estimator does not take over.
        assert_eq!(t.decide(&Inputs { new_estimate: Some(3 * P), estimate_lost: true, mode_changed: true, ..base(1_000 + 2 * P + 1) }), Some(13 * P));
    }

    #[test]
    fn a_mode_change_steps_at_once() {
        let mut t = Trigger::new(P);
        t.decide(&Inputs { new_estimate: Some(P), ..base(100) });
        assert_eq!(t.decide(&Inputs { estimate_lost: true, mode_changed: true, ..base(101) }), Some(2 * P));
    }
}
