//! Latency histograms for the services' reports: an HdrHistogram with 3 significant digits
//! over 1 µs..60 s, so every quantile is within 0.1 % at any latency (a fixed 1 µs bucket
//! array would cap at its last bucket), in a fixed ~150 KiB allocated once. Recording saturates
//! at 60 s (a stopped process's first sample after SIGCONT must not panic a flight loop); the
//! maximum is kept exactly beside it.

/// Latencies in microseconds. `add_ns` takes nanoseconds (the stack's clock) and truncates to
/// whole microseconds.
#[derive(Debug, Clone)]
pub struct Histogram {
    h: hdrhistogram::Histogram<u64>,
    /// The largest sample, exact (the HdrHistogram's own max is its bucket's upper bound, and
    /// a saturated sample would read 60 s).
    max_us: u64,
}

impl Histogram {
    /// The smallest latency told apart from zero, in µs.
    pub const LOW_US: u64 = 1;
    /// Samples above this (60 s, in µs) are counted as this.
    pub const HIGH_US: u64 = 60_000_000;
    /// Significant decimal digits of every recorded value (0.1 %).
    pub const SIGNIFICANT_DIGITS: u8 = 3;

    pub fn new() -> Self {
        // The bounds are constants that satisfy new_with_bounds's rules (low ≥ 1, high ≥ 2·low,
        // sigfig ≤ 5): it cannot fail, and a unit test builds one.
        let h = hdrhistogram::Histogram::new_with_bounds(Self::LOW_US, Self::HIGH_US, Self::SIGNIFICANT_DIGITS).expect("constant histogram bounds are valid");
        Self { h, max_us: 0 }
    }

    /// Records one latency in nanoseconds.
    pub fn add_ns(&mut self, ns: u64) {
        let us = ns / 1000;
        self.h.saturating_record(us);
        self.max_us = self.max_us.max(us);
    }

    /// The q-quantile (µs), 0 when empty: the smallest recorded value (to 0.1 %) that at least
    /// a fraction q of the samples do not exceed. Never above [`Self::max_us`].
    pub fn quantile_us(&self, q: f64) -> u64 {
        if self.h.is_empty() {
            return 0;
        }
        self.h.value_at_quantile(q).min(self.max_us)
    }

    /// The largest sample (µs), exact.
    pub fn max_us(&self) -> u64 {
        self.max_us
    }

    /// How many samples were recorded.
    pub fn n(&self) -> u64 {
        self.h.len()
    }

    /// Adds `other`'s samples to these, as if each had been recorded here.
    pub fn merge(&mut self, other: &Histogram) {
        // Both were built by `new` with the same bounds, so `add` has nothing it could refuse
        // (it fails only when the other's values exceed this one's range). Should it ever, the
        // values are recorded one bucket at a time (saturating) instead of being lost.
        if self.h.add(&other.h).is_err() {
            for v in other.h.iter_recorded() {
                self.h.saturating_record_n(v.value_iterated_to(), v.count_at_value());
            }
        }
        self.max_us = self.max_us.max(other.max_us);
    }

    /// The recorded values (µs, each bucket's upper bound) with their counts, in increasing
    /// order (for plotting).
    pub fn iter_recorded(&self) -> impl Iterator<Item = (u64, u64)> + '_ {
        self.h.iter_recorded().map(|v| (v.value_iterated_to(), v.count_at_value()))
    }

    /// {"p50","p90","p99","p999","max","samples"}, integers in µs.
    pub fn json(&self) -> serde_json::Value {
        serde_json::json!({"p50": self.quantile_us(0.5), "p90": self.quantile_us(0.9), "p99": self.quantile_us(0.99), "p999": self.quantile_us(0.999), "max": self.max_us, "samples": self.n()})
    }
}

impl Default for Histogram {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_empty_histogram_reads_zero() {
        let h = Histogram::new();
        assert_eq!((h.quantile_us(0.5), h.max_us(), h.n()), (0, 0, 0));
        assert_eq!(h.json(), serde_json::json!({"p50": 0, "p90": 0, "p99": 0, "p999": 0, "max": 0, "samples": 0}));
    }

    #[test]
    fn quantiles_of_one_to_a_thousand_microseconds_are_exact() {
        let mut h = Histogram::new();
        for us in 1..=1000u64 {
            h.add_ns(us * 1000 + 999); // truncated to whole µs
        }
        assert_eq!(h.n(), 1000);
        assert_eq!(h.quantile_us(0.5), 500);
        assert_eq!(h.quantile_us(0.9), 900);
        assert_eq!(h.quantile_us(0.99), 990);
        assert_eq!(h.quantile_us(0.999), 999);
        assert_eq!(h.quantile_us(1.0), 1000);
        assert_eq!(h.max_us(), 1000);
        assert_eq!(h.json(), serde_json::json!({"p50": 500, "p90": 900, "p99": 990, "p999": 999, "max": 1000, "samples": 1000}));
        let counted: u64 = h.iter_recorded().map(|(_, c)| c).sum();
        assert_eq!(counted, 1000);
        assert!(h.iter_recorded().all(|(v, c)| (1..=1000).contains(&v) && c == 1));
    }

    #[test]
    fn values_above_100_ms_are_within_a_tenth_of_a_percent() {
        let values_us = [100_001u64, 150_000, 333_333, 1_234_567, 9_999_999, 59_000_000];
        let mut h = Histogram::new();
        for v in values_us {
            h.add_ns(v * 1000);
        }
        for (i, v) in values_us.iter().enumerate() {
            let q = (i + 1) as f64 / values_us.len() as f64;
            let got = h.quantile_us(q);
            let err = (got as f64 - *v as f64).abs() / *v as f64;
            assert!(err <= 1e-3, "q {q}: {got} for {v} ({:.4} %)", err * 100.0);
        }
        assert_eq!(h.max_us(), 59_000_000);
    }

    #[test]
    fn a_huge_value_saturates_and_keeps_its_exact_max() {
        let mut h = Histogram::new();
        h.add_ns(u64::MAX);
        h.add_ns(5_000);
        assert_eq!(h.n(), 2);
        assert_eq!(h.max_us(), u64::MAX / 1000);
        assert_eq!(h.quantile_us(0.5), 5);
        let top = h.quantile_us(1.0);
        assert!(top >= Histogram::HIGH_US && (top as f64) <= Histogram::HIGH_US as f64 * 1.001, "{top}");
    }

    #[test]
    fn merging_equals_recording_both() {
        let mut a = Histogram::new();
        let mut b = Histogram::new();
        let mut both = Histogram::new();
        for i in 0..10_000u64 {
            // A spread from 1 µs to ~2 s, odd and even to different histograms.
            let ns = (i * i * 20_011) % 2_000_000_000 + 1_000;
            if i % 2 == 0 {
                a.add_ns(ns)
            } else {
                b.add_ns(ns)
            }
            both.add_ns(ns);
        }
        a.merge(&b);
        assert_eq!(a.n(), both.n());
        assert_eq!(a.max_us(), both.max_us());
        assert_eq!(a.json(), both.json());
        assert!(a.iter_recorded().eq(both.iter_recorded()));
    }
}
