//! Wind disturbance: mean + gust steps (with linear ramps) + turbulence as first-order
//! Gauss–Markov processes per axis (the first-order Dryden form), force in the world frame and
//! torque in the body frame. The turbulence is discretised exactly: x ← a x + σ √(1−a²) n,
//! a = exp(−dt/τ), so its stationary deviation is σ at any step size.

use crate::params::{GustSpec, WindParams, MAX_GUSTS};
use crate::rng::{Noise, Stream};
use omav_models::math::V3;

#[derive(Debug, Clone)]
pub struct Wind {
    mean_f: V3,
    mean_t: V3,
    gusts: [Option<GustSpec>; MAX_GUSTS],
    sigma_f: f64,
    sigma_t: f64,
    tau: f64,
    turb_f: V3,
    turb_t: V3,
    noise: Noise,
    /// (dt, a, √(1−a²)) of the last step: the step size is fixed, so exp runs once.
    coeff: (f64, f64, f64),
}

impl Wind {
    pub fn new(p: &WindParams, seed: u64) -> Self {
        let mut gusts: [Option<GustSpec>; MAX_GUSTS] = Default::default();
        for (slot, g) in gusts.iter_mut().zip(p.gust.iter()) {
            *slot = Some(g.clone());
        }
        let mut noise = Noise::new(seed, Stream::Wind);
        // Start the turbulence in its stationary distribution, not at zero.
        let mut draw = |s: f64| V3::new(s * noise.gauss(), s * noise.gauss(), s * noise.gauss());
        let turb_f = draw(p.turbulence_force_sigma_n);
        let turb_t = draw(p.turbulence_torque_sigma_nm);
        Self {
            mean_f: omav_models::math::v3(&p.mean_force_w_n),
            mean_t: omav_models::math::v3(&p.mean_torque_b_nm),
            gusts,
            sigma_f: p.turbulence_force_sigma_n,
            sigma_t: p.turbulence_torque_sigma_nm,
            tau: p.turbulence_tau_s,
            turb_f,
            turb_t,
            noise,
            coeff: (0.0, 0.0, 0.0),
        }
    }

    /// Advances the turbulence by `dt`.
    pub fn step(&mut self, dt: f64) {
        if self.tau <= 0.0 {
            return;
        }
        if self.coeff.0 != dt {
            let a = (-dt / self.tau).exp();
            self.coeff = (dt, a, (1.0 - a * a).sqrt());
        }
        let (_, a, b) = self.coeff;
        for i in 0..3 {
            self.turb_f[i] = a * self.turb_f[i] + self.sigma_f * b * self.noise.gauss();
            self.turb_t[i] = a * self.turb_t[i] + self.sigma_t * b * self.noise.gauss();
        }
    }

    /// The gusts' envelope sum at time t: (force_w, torque_b).
    fn gusts_at(&self, t: f64) -> (V3, V3) {
        let mut f = V3::zeros();
        let mut tq = V3::zeros();
        for g in self.gusts.iter().flatten() {
            let u = t - g.start_s;
            if u < 0.0 || u > g.duration_s {
                continue;
            }
            let env = if g.rise_s <= 0.0 { 1.0 } else { (u / g.rise_s).min(1.0).min((g.duration_s - u) / g.rise_s) };
            f += omav_models::math::v3(&g.force_w_n) * env;
            tq += omav_models::math::v3(&g.torque_b_nm) * env;
        }
        (f, tq)
    }

    /// Force (world) and torque (body) at time t.
    pub fn wrench(&self, t: f64) -> (V3, V3) {
        let (gf, gt) = self.gusts_at(t);
        (self.mean_f + gf + self.turb_f, self.mean_t + gt + self.turb_t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gust_envelope_and_stationary_turbulence() {
        let p = WindParams {
            mean_force_w_n: [1.0, 0.0, 0.0],
            gust: vec![GustSpec { start_s: 1.0, duration_s: 2.0, rise_s: 0.5, force_w_n: [0.0, 2.0, 0.0], torque_b_nm: [0.0; 3] }],
            ..Default::default()
        };
        let w = Wind::new(&p, 1);
        assert_eq!(w.wrench(0.5).0, V3::new(1.0, 0.0, 0.0));
        assert!((w.wrench(1.25).0.y - 1.0).abs() < 1e-12);
        assert!((w.wrench(2.0).0.y - 2.0).abs() < 1e-12);
        assert!((w.wrench(2.75).0.y - 1.0).abs() < 1e-12);
        assert_eq!(w.wrench(3.5).0.y, 0.0);

        let p = WindParams { turbulence_force_sigma_n: 0.5, turbulence_tau_s: 0.2, ..Default::default() };
        let mut w = Wind::new(&p, 2);
        let (mut s2, n) = (0.0, 200_000);
        for _ in 0..n {
            w.step(0.001);
            s2 += w.wrench(0.0).0.x.powi(2);
        }
        let sd = (s2 / n as f64).sqrt();
        assert!((sd - 0.5).abs() < 0.05, "{sd}");
    }
}
