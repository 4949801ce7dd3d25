//! The force loop's linear model, for its design (docs/control.md "The force loop").
//!
//! Along the force-controlled axis the vehicle is a mass on the contact's spring and damper,
//! driven by rotors that lag and by a control chain that delays. With x the tool's
//! penetration, F = (k + c s) x the contact force, u the commanded force and
//! A(s) = e^{−sT} / (τ s + 1) the rotors and the chain:
//!
//!   m s² x = A(s) u − F,   u = p_ref + C(s) (p_ref − F) − d m s x,   C(s) = k_p + k_i / s,
//!
//! so the loop, broken at u, is
//!
//!   L(s) = A(s) [C(s) (k + c s) + d m s] / (m s² + c s + k).
//!
//! At low frequency |k / (m s² + c s + k)| = 1 whatever the stiffness, which is why force
//! control on a stiff surface can work at all; at the contact's resonance √(k/m) it peaks by
//! √(k m) / c, and whatever the loop feeds back there arrives late by the rotor lag. The model
//! leaves out what the EKF's disturbance estimate adds (eq. 37): with the actuators modelled
//! exactly it cancels from the loop and acts as a feed-forward of the disturbance; its part in
//! the loop is the mismatch of the modelled and the true rotors. The simulator, not this model,
//! is where the design is judged (`omav montecarlo`); the model says why it behaves as it does.

use nalgebra::Complex;

/// One operating point of the force loop. Units in the names; gains as in `ForceGains`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ForceLoop {
    /// The vehicle's mass as the tool feels it along the push (kg): the whole mass when the
    /// push is along the tool (σ_p), J / r² in series with it when it is made by torque (σ_r).
    pub mass_kg: f64,
    pub stiffness_n_per_m: f64,
    pub damping_ns_per_m: f64,
    /// The rotors' first-order lag (s): the slower of spin-up and spin-down for the worst case.
    pub rotor_tau_s: f64,
    /// Dead time of the control chain (s): half a control period of hold, one of computation.
    pub delay_s: f64,
    pub k_p: f64,
    pub k_i: f64,
    /// The velocity damping of `ForceGains::damping_per_s` (1/s, times the mass).
    pub damping_per_s: f64,
}

/// Stability margins of a loop, the worst over all its crossings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Margins {
    /// 180° + the phase where |L| = 1 (deg); +∞ when |L| never reaches 1.
    pub phase_deg: f64,
    pub gain_crossover_hz: f64,
    /// −20 log10 |L| where the phase crosses −180° (dB); +∞ when it never does.
    pub gain_db: f64,
    pub phase_crossover_hz: f64,
}

impl Margins {
    /// Both margins positive: for this loop (open-loop stable but for the integrator, no
    /// right-half-plane zeros) the closed loop is then stable.
    pub fn stable(&self) -> bool {
        self.phase_deg > 0.0 && self.gain_db > 0.0
    }
}

/// The frequency grid the margins are searched on (Hz): 0.01 Hz to 1 kHz, 400 points a decade.
pub const GRID_FROM_HZ: f64 = 0.01;
pub const GRID_DECADES: u32 = 5;
pub const GRID_PER_DECADE: u32 = 400;

impl ForceLoop {
    /// L(jω), ω in rad/s.
    pub fn open_loop(&self, w: f64) -> Complex<f64> {
        let s = Complex::new(0.0, w);
        let a = Complex::from_polar(1.0, -w * self.delay_s) / (s * self.rotor_tau_s + 1.0);
        let c = Complex::new(self.k_p, 0.0) + if self.k_i > 0.0 { Complex::new(self.k_i, 0.0) / s } else { Complex::new(0.0, 0.0) };
        let (m, k, d) = (self.mass_kg, self.stiffness_n_per_m, self.damping_ns_per_m);
        a * (c * (s * d + k) + s * (self.damping_per_s * m)) / (s * s * m + s * d + k)
    }

    /// The contact's own resonance, √(k/m) (Hz).
    pub fn contact_resonance_hz(&self) -> f64 {
        (self.stiffness_n_per_m / self.mass_kg).sqrt() / std::f64::consts::TAU
    }

    /// (frequency Hz, |L| dB, phase deg unwrapped from the lowest frequency) on the grid.
    pub fn bode(&self) -> Vec<(f64, f64, f64)> {
        let n = GRID_DECADES * GRID_PER_DECADE;
        let mut out = Vec::with_capacity(n as usize + 1);
        let mut prev: Option<f64> = None;
        for i in 0..=n {
            let f = GRID_FROM_HZ * 10f64.powf(i as f64 / GRID_PER_DECADE as f64);
            let l = self.open_loop(std::f64::consts::TAU * f);
            let mut ph = l.arg().to_degrees();
            if let Some(p) = prev {
                // Unwrap: the step between neighbours on a fine grid is far below 180°.
                while ph - p > 180.0 {
                    ph -= 360.0;
                }
                while ph - p < -180.0 {
                    ph += 360.0;
                }
            }
            prev = Some(ph);
            out.push((f, 20.0 * l.norm().log10(), ph));
        }
        out
    }

    /// The worst margins over every crossing on the grid, each crossing placed by linear
    /// interpolation between its neighbours.
    pub fn margins(&self) -> Margins {
        let b = self.bode();
        let mut m = Margins { phase_deg: f64::INFINITY, gain_crossover_hz: f64::NAN, gain_db: f64::INFINITY, phase_crossover_hz: f64::NAN };
        for w in b.windows(2) {
            let ((f0, g0, p0), (f1, g1, p1)) = (w[0], w[1]);
            if (g0 >= 0.0) != (g1 >= 0.0) {
                let t = g0 / (g0 - g1);
                let ph = p0 + t * (p1 - p0);
                // The distance to −180° modulo a turn: the margin however the phase has wound.
                let pm = (ph + 180.0).rem_euclid(360.0);
                let pm = if pm > 180.0 { pm - 360.0 } else { pm };
                if pm < m.phase_deg {
                    m.phase_deg = pm;
                    m.gain_crossover_hz = f0 + t * (f1 - f0);
                }
            }
            // Crossings of −180° + k 360°.
            let (q0, q1) = ((p0 + 180.0) / 360.0, (p1 + 180.0) / 360.0);
            if q0.floor() != q1.floor() {
                let target = q0.floor().max(q1.floor()) * 360.0 - 180.0;
                let t = (target - p0) / (p1 - p0);
                let gm = -(g0 + t * (g1 - g0));
                if gm < m.gain_db {
                    m.gain_db = gm;
                    m.phase_crossover_hz = f0 + t * (f1 - f0);
                }
            }
        }
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn delta_on(k: f64, k_p: f64, k_i: f64, d: f64) -> ForceLoop {
        ForceLoop { mass_kg: 5.0, stiffness_n_per_m: k, damping_ns_per_m: 30.0, rotor_tau_s: 0.025, delay_s: 0.0075, k_p, k_i, damping_per_s: d }
    }

    #[test]
    fn a_pure_integrator_on_a_rigid_static_plant_has_its_textbook_margins() {
        // No lag, no delay, a very stiff contact: L ≈ k_i / s, crossover at k_i rad/s, 90°.
        let l = ForceLoop { mass_kg: 1e-6, stiffness_n_per_m: 1e9, damping_ns_per_m: 0.0, rotor_tau_s: 0.0, delay_s: 0.0, k_p: 0.0, k_i: 2.0, damping_per_s: 0.0 };
        let m = l.margins();
        assert!((m.gain_crossover_hz - 2.0 / std::f64::consts::TAU).abs() < 2e-3, "{m:?}");
        assert!((m.phase_deg - 90.0).abs() < 0.5, "{m:?}");
        assert!(m.gain_db.is_infinite());
        // A pure delay then takes ω_c T of phase.
        let m = ForceLoop { delay_s: 0.1, ..l }.margins();
        assert!((m.phase_deg - (90.0 - (2.0 * 0.1f64).to_degrees())).abs() < 0.5, "{m:?}");
    }

    #[test]
    fn the_old_gains_ring_near_5_hz_on_the_soft_table_and_fail_on_a_stiff_one() {
        // k_p 0.5, k_i 4, d 8: the sim's l_slide rang at 4.9–5.4 Hz (issue 19).
        let old = delta_on(3000.0, 0.5, 4.0, 8.0).margins();
        assert!(old.stable() && old.phase_deg < 25.0, "a lightly damped ring: {old:?}");
        assert!((4.0..6.0).contains(&old.gain_crossover_hz), "{old:?}");
        for k in [10_000.0, 30_000.0, 100_000.0] {
            assert!(!delta_on(k, 0.5, 4.0, 8.0).margins().stable(), "k = {k}");
        }
    }

    #[test]
    fn the_design_keeps_both_margins_from_3_to_100_kn_per_m_and_either_mass() {
        for k in [3000.0, 10_000.0, 30_000.0, 100_000.0] {
            for mass in [5.0, 0.35] {
                let m = ForceLoop { mass_kg: mass, ..delta_on(k, 0.0, 0.5, 0.0) }.margins();
                assert!(m.phase_deg > 60.0 && m.gain_db > 6.0, "k = {k}, m = {mass}: {m:?}");
            }
        }
    }
}
