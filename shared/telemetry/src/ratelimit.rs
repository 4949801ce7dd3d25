//! A token bucket for transition logs. A service logs when something changes (a link goes down,
//! a health flag flips); a flapping link changes thousands of times a second, and without a limit
//! it would fill the disk and drown the one line that matters. The bucket lets a burst through
//! (the first few transitions are the interesting ones), then a steady trickle, and counts what it
//! drops so the next line let through can say so.

use std::time::Duration;

/// What [`RateLimit::allow`] decided.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Allowed {
    /// Log this event; `suppressed` events were dropped since the last one logged.
    Log {
        /// Events dropped since the last one let through.
        suppressed: u64,
    },
    /// Drop this event; `suppressed` counts it and the others dropped since the last one logged.
    Suppress {
        /// Events dropped since the last one let through, this one included.
        suppressed: u64,
    },
}

impl Allowed {
    /// Whether to log.
    pub fn should_log(self) -> bool {
        matches!(self, Allowed::Log { .. })
    }
}

/// Lets through at most `burst` events at once and, after that, `burst` events per `per` on
/// average. Time is passed in (nanoseconds from any monotonic clock), so it is tested without
/// sleeping and costs no clock read of its own. Fixed size; nothing is allocated.
#[derive(Debug, Clone)]
pub struct RateLimit {
    /// Credit in nanoseconds: an event costs `cost_ns`, time adds to it up to `capacity_ns`.
    credit_ns: u64,
    cost_ns: u64,
    capacity_ns: u64,
    last_ns: Option<u64>,
    suppressed: u64,
}

impl RateLimit {
    /// `burst` events per `per` (a `burst` of 0 is taken as 1; a zero `per` never limits).
    pub fn new(burst: u32, per: Duration) -> Self {
        let burst = u64::from(burst.max(1));
        let per_ns = u64::try_from(per.as_nanos()).unwrap_or(u64::MAX);
        let cost_ns = per_ns / burst;
        let capacity_ns = cost_ns.saturating_mul(burst);
        Self { credit_ns: capacity_ns, cost_ns, capacity_ns, last_ns: None, suppressed: 0 }
    }

    /// Decides about one event at `now_ns`. The bucket starts full. A clock that steps back adds
    /// no credit (and is not an error: the next step forward counts from the earlier reading).
    pub fn allow(&mut self, now_ns: u64) -> Allowed {
        let elapsed = self.last_ns.map_or(0, |last| now_ns.saturating_sub(last));
        self.last_ns = Some(now_ns);
        self.credit_ns = self.credit_ns.saturating_add(elapsed).min(self.capacity_ns);
        if self.credit_ns >= self.cost_ns {
            self.credit_ns -= self.cost_ns;
            let suppressed = std::mem::take(&mut self.suppressed);
            Allowed::Log { suppressed }
        } else {
            self.suppressed = self.suppressed.saturating_add(1);
            Allowed::Suppress { suppressed: self.suppressed }
        }
    }

    /// Events dropped since the last one let through (to report at shutdown, say).
    pub fn suppressed(&self) -> u64 {
        self.suppressed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn burst_then_steady_rate_with_counts() {
        let mut r = RateLimit::new(3, Duration::from_millis(300));
        // The burst: three at once.
        for _ in 0..3 {
            assert_eq!(r.allow(0), Allowed::Log { suppressed: 0 });
        }
        // A flapping link: 1000 transitions within the next 99 ms are dropped and counted.
        for i in 0..1000u64 {
            assert_eq!(r.allow(i * 99 * MS / 1000), Allowed::Suppress { suppressed: i + 1 });
        }
        assert_eq!(r.suppressed(), 1000);
        // One token per 100 ms: the next one through says how many were dropped.
        assert_eq!(r.allow(100 * MS), Allowed::Log { suppressed: 1000 });
        assert_eq!(r.allow(150 * MS), Allowed::Suppress { suppressed: 1 });
        assert_eq!(r.allow(200 * MS), Allowed::Log { suppressed: 1 });
        assert_eq!(r.suppressed(), 0);
    }

    #[test]
    fn credit_is_capped_at_the_burst() {
        let mut r = RateLimit::new(2, Duration::from_secs(1));
        assert!(r.allow(0).should_log());
        // An hour of quiet refills only the burst, not an hour's worth.
        let t = 3600 * 1000 * MS;
        assert!(r.allow(t).should_log());
        assert!(r.allow(t).should_log());
        assert!(!r.allow(t).should_log());
    }

    #[test]
    fn clock_stepping_back_adds_nothing() {
        let mut r = RateLimit::new(1, Duration::from_secs(1));
        assert!(r.allow(5000 * MS).should_log());
        assert!(!r.allow(0).should_log());
        assert!(!r.allow(999 * MS).should_log());
        assert!(r.allow(1999 * MS).should_log());
    }

    #[test]
    fn degenerate_limits() {
        let mut never = RateLimit::new(5, Duration::ZERO);
        for _ in 0..100 {
            assert!(never.allow(0).should_log());
        }
        let mut one = RateLimit::new(0, Duration::from_secs(1));
        assert!(one.allow(0).should_log());
        assert!(!one.allow(0).should_log());
        let mut huge = RateLimit::new(u32::MAX, Duration::MAX);
        assert!(huge.allow(u64::MAX).should_log());
    }
}
