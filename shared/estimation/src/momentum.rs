//! The momentum-based observer of eq. 77 (Ruggiero et al. 2014), with the FT-measured
//! interaction wrench subtracted as the paper did, so its output is the disturbance estimate.
//!
//! Translational part in the world frame, rotational part in the body frame about the COG:
//!   r_f = K (m v − m v₀ − ∫ (R f_act + R f_i,FT + m g + r_f) dt)
//!   r_τ = K (I ω − I ω₀ − ∫ (τ_act − c × f_act + τ_i,FT − ω × I ω + r_τ) dt)
//! Each component follows the true external wrench through a first-order lag K/(s + K).

use omav_models::math::{g_w, Quat, M3, V3};
use omav_models::Wrench;

#[derive(Debug, Clone)]
pub struct MomentumObserver {
    pub gain_per_s: f64,
    mass_kg: f64,
    inertia: M3,
    cog_b: V3,
    p0: Option<(V3, V3)>,
    int_f: V3,
    int_t: V3,
    pub force_w: V3,
    pub torque_b: V3,
}

impl MomentumObserver {
    pub fn new(gain_per_s: f64, mass_kg: f64, inertia: M3, cog_b: V3) -> Self {
        Self { gain_per_s, mass_kg, inertia, cog_b, p0: None, int_f: V3::zeros(), int_t: V3::zeros(), force_w: V3::zeros(), torque_b: V3::zeros() }
    }

    /// The vehicle's mass properties changed (the arm moved); the integrals carry on.
    pub fn set_model(&mut self, mass_kg: f64, inertia: M3, cog_b: V3) {
        self.mass_kg = mass_kg;
        self.inertia = inertia;
        self.cog_b = cog_b;
    }

    /// One step of `dt`: velocity (world), body rate, attitude, the actuation wrench (body,
    /// about the origin) and the FT interaction wrench (force body, torque about the COG).
    // Eq. 77 takes these eight quantities; a struct of them would only rename the equation.
    #[allow(clippy::too_many_arguments)]
    pub fn step(&mut self, dt: f64, v_w: &V3, w_b: &V3, q: &Quat, u: &Wrench, f_i_b: &V3, tau_i_b: &V3) {
        let k = self.gain_per_s;
        let pm = v_w * self.mass_kg;
        let lm = self.inertia * w_b;
        let (p0, l0) = *self.p0.get_or_insert((pm, lm));
        self.force_w = (pm - p0 - self.int_f) * k;
        self.torque_b = (lm - l0 - self.int_t) * k;
        let f_act = V3::new(u[0], u[1], u[2]);
        let t_act = V3::new(u[3], u[4], u[5]);
        let known_f = q * (f_act + f_i_b) + g_w() * self.mass_kg;
        let known_t = t_act - self.cog_b.cross(&f_act) + tau_i_b - w_b.cross(&lm);
        self.int_f += (known_f + self.force_w) * dt;
        self.int_t += (known_t + self.torque_b) * dt;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_response_is_first_order() {
        // A body in free space pushed by an unknown 5 N along x from t = 0: v = F t / m.
        let (m, k, dt) = (4.0, 10.0, 0.001);
        let mut o = MomentumObserver::new(k, m, M3::identity() * 0.1, V3::zeros());
        let hover = Wrench::new(0.0, 0.0, m * 9.81, 0.0, 0.0, 0.0);
        let f = 5.0;
        for i in 0..=2000 {
            let t = i as f64 * dt;
            let v = V3::new(f * t / m, 0.0, 0.0);
            o.step(dt, &v, &V3::zeros(), &Quat::identity(), &hover, &V3::zeros(), &V3::zeros());
            // Closed form of K/(s+K) to a step; the discrete observer (forward Euler at 1 kHz,
            // K dt = 0.01) stays within 0.5 % of the step.
            let expect = f * (1.0 - (-k * t).exp());
            assert!((o.force_w.x - expect).abs() < 0.005 * f, "t {t}: {} vs {expect}", o.force_w.x);
        }
        assert!((o.force_w.x - f).abs() < 1e-6);
        assert!(o.force_w.y.abs() < 1e-12 && o.force_w.z.abs() < 1e-9);
    }

    #[test]
    fn a_force_the_ft_measures_is_not_booked_as_disturbance() {
        // The body is pushed by 3 N along y, all of it through the tool and measured by the
        // FT (body frame, the body turned 90° about z: the FT reads it along −x_B). The
        // observer subtracts it: nothing is left for the disturbance.
        let (m, k, dt) = (4.0, 10.0, 0.001);
        let q = Quat::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let mut o = MomentumObserver::new(k, m, M3::identity() * 0.1, V3::zeros());
        let hover = Wrench::new(0.0, 0.0, m * 9.81, 0.0, 0.0, 0.0);
        let f_w = V3::new(0.0, 3.0, 0.0);
        let f_b = q.inverse() * f_w;
        assert!((f_b - V3::new(3.0, 0.0, 0.0)).norm() < 1e-12);
        for i in 0..=2000 {
            let v = f_w * (i as f64 * dt) / m;
            o.step(dt, &v, &V3::zeros(), &q, &hover, &f_b, &V3::zeros());
        }
        assert!(o.force_w.norm() < 1e-6, "{:?}", o.force_w);
        // Without the FT reading the same motion is all disturbance.
        let mut blind = MomentumObserver::new(k, m, M3::identity() * 0.1, V3::zeros());
        for i in 0..=2000 {
            let v = f_w * (i as f64 * dt) / m;
            blind.step(dt, &v, &V3::zeros(), &q, &hover, &V3::zeros(), &V3::zeros());
        }
        assert!((blind.force_w - f_w).norm() < 1e-3, "{:?}", blind.force_w);
    }

    #[test]
    fn a_torque_step_is_followed_first_order_about_the_cog() {
        // An unknown 0.4 N m about z_B spins the body up: I ω̇ = τ. The rotational part
        // follows K/(s + K), and the FT torque, when the push is measured, is subtracted.
        let (k, dt) = (10.0, 0.001);
        let inertia = M3::from_diagonal(&V3::new(0.1, 0.12, 0.2));
        let tau = V3::new(0.0, 0.0, 0.4);
        let mut o = MomentumObserver::new(k, 4.0, inertia, V3::zeros());
        let mut ft = MomentumObserver::new(k, 4.0, inertia, V3::zeros());
        let hover = Wrench::new(0.0, 0.0, 4.0 * 9.81, 0.0, 0.0, 0.0);
        for i in 0..=2000 {
            let t = i as f64 * dt;
            // About z the gyroscopic term ω × I ω vanishes (ω along a principal axis).
            let w = V3::new(0.0, 0.0, tau.z * t / inertia[(2, 2)]);
            o.step(dt, &V3::zeros(), &w, &Quat::identity(), &hover, &V3::zeros(), &V3::zeros());
            ft.step(dt, &V3::zeros(), &w, &Quat::identity(), &hover, &V3::zeros(), &tau);
            let expect = tau.z * (1.0 - (-k * t).exp());
            assert!((o.torque_b.z - expect).abs() < 0.005 * tau.z, "t {t}: {} vs {expect}", o.torque_b.z);
        }
        assert!(ft.torque_b.norm() < 1e-6, "{:?}", ft.torque_b);
        assert!(o.torque_b.x.abs() < 1e-12 && o.torque_b.y.abs() < 1e-12);
    }
}
