//! Seeded randomness for the plant: one ChaCha8 stream per purpose, so adding a sensor or a
//! draw in one place never shifts the numbers another place sees. ChaCha8's output is fixed by
//! its specification, so a seed means the same run on every machine and every build.

use rand_chacha::ChaCha8Rng;
use rand_core::{Rng, SeedableRng};

/// The independent streams of one run.
#[derive(Debug, Clone, Copy)]
pub enum Stream {
    Mismatch = 1,
    Mocap = 2,
    Imu = 3,
    Ft = 4,
    Wind = 5,
    Bias = 6,
    /// The rotors' thrust-constant spread (its own stream, so that adding it left every other
    /// draw of a seed as it was).
    RotorSpread = 7,
    /// The sensors' bias random walks (IMU and FT drift), stepped at each sample.
    Drift = 8,
}

/// A seeded source of uniform and Gaussian samples.
#[derive(Debug, Clone)]
pub struct Noise {
    rng: ChaCha8Rng,
    spare: Option<f64>,
}

impl Noise {
    pub fn new(seed: u64, stream: Stream) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(stream as u64);
        Self { rng, spare: None }
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [-a, a].
    pub fn symmetric(&mut self, a: f64) -> f64 {
        (2.0 * self.uniform() - 1.0) * a
    }

    /// Standard normal (Box–Muller; the second value of each pair is kept for the next call).
    pub fn gauss(&mut self) -> f64 {
        if let Some(s) = self.spare.take() {
            return s;
        }
        let u1 = 1.0 - self.uniform(); // (0, 1]: ln is finite
        let u2 = self.uniform();
        let r = (-2.0 * u1.ln()).sqrt();
        let th = 2.0 * core::f64::consts::PI * u2;
        self.spare = Some(r * th.sin());
        r * th.cos()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaussian_has_unit_moments_and_streams_differ() {
        let mut n = Noise::new(3, Stream::Imu);
        let k = 200_000;
        let (mut s, mut s2) = (0.0, 0.0);
        for _ in 0..k {
            let g = n.gauss();
            s += g;
            s2 += g * g;
        }
        let mean = s / k as f64;
        let var = s2 / k as f64 - mean * mean;
        assert!(mean.abs() < 0.01, "{mean}");
        assert!((var - 1.0).abs() < 0.02, "{var}");
        let a = Noise::new(3, Stream::Imu).uniform();
        let b = Noise::new(3, Stream::Ft).uniform();
        assert_ne!(a, b);
        assert_eq!(a, Noise::new(3, Stream::Imu).uniform());
    }
}
