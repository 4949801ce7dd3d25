//! Latency histogram (to be replaced by omav_runtime::histogram).

/// Latencies in 1 µs buckets up to 100 ms (one more bucket holds everything slower),
/// allocated once.
pub struct Histogram {
    counts: Vec<u32>,
    max_us: u64,
    n: u64,
}

impl Histogram {
    pub const BUCKETS: usize = 100_000;

    pub fn new() -> Self {
        Self { counts: vec![0; Self::BUCKETS + 1], max_us: 0, n: 0 }
    }

    pub fn add_ns(&mut self, ns: u64) {
        let us = ns / 1000;
        self.counts[(us as usize).min(Self::BUCKETS)] += 1;
        self.max_us = self.max_us.max(us);
        self.n += 1;
    }

    pub fn max_us(&self) -> u64 {
        self.max_us
    }

    pub fn n(&self) -> u64 {
        self.n
    }

    /// The q-quantile (µs), 0 when empty.
    pub fn quantile_us(&self, q: f64) -> u64 {
        if self.n == 0 {
            return 0;
        }
        let target = ((self.n as f64) * q).ceil().max(1.0) as u64;
        let mut acc = 0u64;
        for (i, c) in self.counts.iter().enumerate() {
            acc += *c as u64;
            if acc >= target {
                return i as u64;
            }
        }
        self.max_us
    }

    /// The counts per 1 µs bucket up to the largest sample (for plotting).
    pub fn buckets(&self) -> &[u32] {
        &self.counts[..=(self.max_us as usize).min(Self::BUCKETS)]
    }

    pub fn json(&self) -> serde_json::Value {
        serde_json::json!({"p50": self.quantile_us(0.5), "p90": self.quantile_us(0.9), "p99": self.quantile_us(0.99), "p999": self.quantile_us(0.999), "max": self.max_us, "samples": self.n})
    }
}

impl Default for Histogram {
    fn default() -> Self {
        Self::new()
    }
}

