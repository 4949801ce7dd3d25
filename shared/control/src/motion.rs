//! The geometric PD motion controller of eq. 18–23 (Lee et al. 2010 errors, Bodie et al.
//! 2018), with COG compensation, and a bounded integral on the position and attitude errors.
//!
//! Differences from the paper, and why (docs/models.md):
//! - the body force is f_M = m R_WBᵀ(−k_r e_r − k_v e_v − k_i ∫e_r + v̇_ref − g_W): eq. 39
//!   makes this exact, so eq. 22's ω × R_WBᵀ v̇ term is left out;
//! - the integral terms (off when their gain is 0) absorb the constant part of the model
//!   mismatch (thrust constant ±10 %, COG ±1 cm) while no disturbance estimate is fed back;
//!   they are clamped (anti-windup), and the caller can freeze them (`integrate = false`).

use omav_models::math::{g_w, vee, Quat, M3, V3};
use omav_models::params::{positive, within, Check, KeyError};
use omav_models::Wrench;
use serde::Deserialize;

/// Gains of eq. 22–23 and of the integral extension (`deploy/params/controller.toml`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotionGains {
    /// Position and velocity gains (1/s², 1/s).
    pub k_r: f64,
    pub k_v: f64,
    /// Position integral gain (1/s³) and the clamp on its acceleration contribution (m/s²).
    pub k_ri: f64,
    pub ri_max_mps2: f64,
    /// Attitude and body-rate gains (1/s², 1/s).
    pub k_att: f64,
    pub k_omega: f64,
    /// Attitude integral gain (1/s³) and its clamp (rad/s²).
    pub k_atti: f64,
    pub atti_max_radps2: f64,
}

impl Default for MotionGains {
    fn default() -> Self {
        Self { k_r: 16.0, k_v: 8.0, k_ri: 8.0, ri_max_mps2: 3.0, k_att: 150.0, k_omega: 25.0, k_atti: 80.0, atti_max_radps2: 30.0 }
    }
}

impl Check for MotionGains {
    fn check(&self) -> Result<(), KeyError> {
        positive("k_r", self.k_r)?;
        positive("k_v", self.k_v)?;
        within("k_ri", self.k_ri, 0.0, self.k_r * self.k_v)?;
        if self.k_ri > 0.0 && self.k_ri >= self.k_r * self.k_v {
            // Routh: s³ + k_v s² + k_r s + k_ri is stable only for k_ri < k_r k_v.
            return Err(KeyError { key: "k_ri".into(), msg: format!("must be below k_r * k_v = {}", self.k_r * self.k_v) });
        }
        within("ri_max_mps2", self.ri_max_mps2, 0.0, 20.0)?;
        positive("k_att", self.k_att)?;
        positive("k_omega", self.k_omega)?;
        within("k_atti", self.k_atti, 0.0, self.k_att * self.k_omega)?;
        if self.k_atti > 0.0 && self.k_atti >= self.k_att * self.k_omega {
            return Err(KeyError { key: "k_atti".into(), msg: format!("must be below k_att * k_omega = {}", self.k_att * self.k_omega) });
        }
        within("atti_max_radps2", self.atti_max_radps2, 0.0, 500.0)?;
        Ok(())
    }
}

/// The vehicle's state as the controller sees it (true state or estimate).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidState {
    /// Body origin, world frame.
    pub position_w: V3,
    pub q_wb: Quat,
    pub velocity_w: V3,
    pub omega_b: V3,
}

/// One reference sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionReference {
    pub position_w: V3,
    pub q_wr: Quat,
    pub velocity_w: V3,
    /// Angular velocity of the reference frame, in the reference frame.
    pub omega_r: V3,
    pub accel_w: V3,
}

/// The nominal model the controller uses (never the plant's true one).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NominalModel {
    pub mass_kg: f64,
    pub inertia: M3,
    /// COG in the body frame (moves with the arm).
    pub cog_b: V3,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionOutput {
    /// w_M about the body origin, body frame.
    pub wrench_b: Wrench,
    /// The part of w_M that compensates gravity (m R_WBᵀ(−g_W) and its COG lever): the hybrid
    /// law keeps it whatever the selection, or a force-controlled vertical axis would drop.
    pub gravity_b: Wrench,
    pub e_r: V3,
    pub e_att: V3,
}

/// Eq. 18–23 with integral action; its only state is the two integrators.
#[derive(Debug, Clone)]
pub struct MotionController {
    pub gains: MotionGains,
    int_r: V3,
    int_att: V3,
}

impl MotionController {
    pub fn new(gains: MotionGains) -> Self {
        Self { gains, int_r: V3::zeros(), int_att: V3::zeros() }
    }

    /// Clears the integrators (a new flight, or a handover).
    pub fn reset(&mut self) {
        self.int_r = V3::zeros();
        self.int_att = V3::zeros();
    }

    /// One control step of `dt` seconds. `integrate` false freezes the integrators (on the
    /// ground, or while another loop owns an axis).
    pub fn step(&mut self, dt: f64, x: &RigidState, r: &MotionReference, m: &NominalModel, integrate: bool) -> MotionOutput {
        let g = &self.gains;
        let rot = x.q_wb.to_rotation_matrix();
        let rref = r.q_wr.to_rotation_matrix();
        let (rm, rrm) = (rot.matrix(), rref.matrix());
        // eq. 18–21
        let e_r = x.position_w - r.position_w;
        let e_v = x.velocity_w - r.velocity_w;
        let e_att = vee(&(rrm.transpose() * rm - rm.transpose() * rrm)) * 0.5;
        let e_w = x.omega_b - rm.transpose() * rrm * r.omega_r;

        if integrate {
            let lim_r = g.ri_max_mps2 / g.k_ri.max(1e-12);
            self.int_r = (self.int_r + e_r * dt).map(|v| v.clamp(-lim_r, lim_r));
            let lim_a = g.atti_max_radps2 / g.k_atti.max(1e-12);
            self.int_att = (self.int_att + e_att * dt).map(|v| v.clamp(-lim_a, lim_a));
        }

        // eq. 22 (see the module note on the ω× term)
        let a_des = -e_r * g.k_r - e_v * g.k_v - self.int_r * g.k_ri + r.accel_w - g_w();
        let f = rm.transpose() * a_des * m.mass_kg;
        // eq. 23: the thrust acts at the body origin; the COG term cancels its lever.
        let wb = x.omega_b;
        let tau = m.inertia * (-e_att * g.k_att - e_w * g.k_omega - self.int_att * g.k_atti) + wb.cross(&(m.inertia * wb)) + m.cog_b.cross(&f);
        let fg = rm.transpose() * (-g_w()) * m.mass_kg;
        let tg = m.cog_b.cross(&fg);
        MotionOutput { wrench_b: Wrench::new(f.x, f.y, f.z, tau.x, tau.y, tau.z), gravity_b: Wrench::new(fg.x, fg.y, fg.z, tg.x, tg.y, tg.z), e_r, e_att }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> NominalModel {
        NominalModel { mass_kg: 4.3, inertia: M3::from_diagonal(&V3::new(0.08, 0.085, 0.16)), cog_b: V3::new(0.014, 0.0, 0.0) }
    }

    fn at_rest(p: V3, q: Quat) -> RigidState {
        RigidState { position_w: p, q_wb: q, velocity_w: V3::zeros(), omega_b: V3::zeros() }
    }

    fn reference(p: V3, q: Quat) -> MotionReference {
        MotionReference { position_w: p, q_wr: q, velocity_w: V3::zeros(), omega_r: V3::zeros(), accel_w: V3::zeros() }
    }

    #[test]
    fn on_the_reference_it_commands_gravity_compensation_with_the_cog_lever() {
        let mut c = MotionController::new(MotionGains::default());
        let q = Quat::from_axis_angle(&V3::x_axis(), 0.4);
        let m = model();
        let o = c.step(0.005, &at_rest(V3::new(1.0, 2.0, 3.0), q), &reference(V3::new(1.0, 2.0, 3.0), q), &m, true);
        let f = V3::new(o.wrench_b[0], o.wrench_b[1], o.wrench_b[2]);
        // World force = +m g up, whatever the attitude.
        assert!((q * f - V3::new(0.0, 0.0, m.mass_kg * 9.81)).norm() < 1e-12);
        let t = V3::new(o.wrench_b[3], o.wrench_b[4], o.wrench_b[5]);
        assert!((t - m.cog_b.cross(&f)).norm() < 1e-12);
    }

    #[test]
    fn errors_push_back_and_signs_are_right() {
        let mut c = MotionController::new(MotionGains::default());
        let m = model();
        // 0.1 m too high: less thrust than hover.
        let o = c.step(0.005, &at_rest(V3::new(0.0, 0.0, 1.1), Quat::identity()), &reference(V3::new(0.0, 0.0, 1.0), Quat::identity()), &m, false);
        assert!(o.wrench_b[2] < m.mass_kg * 9.81);
        assert!((o.e_r.z - 0.1).abs() < 1e-15);
        // Yawed +0.1 rad beyond the reference: negative yaw torque.
        let o = c.step(0.005, &at_rest(V3::zeros(), Quat::from_axis_angle(&V3::z_axis(), 0.1)), &reference(V3::zeros(), Quat::identity()), &m, false);
        assert!(o.wrench_b[5] < 0.0);
        assert!((o.e_att.z - 0.1f64.sin()).abs() < 1e-12);
    }

    #[test]
    fn integrator_is_clamped() {
        let g = MotionGains::default();
        let mut c = MotionController::new(g.clone());
        let m = model();
        for _ in 0..100_000 {
            c.step(0.005, &at_rest(V3::new(0.0, 0.0, 0.0), Quat::identity()), &reference(V3::new(0.0, 0.0, 1.0), Quat::identity()), &m, true);
        }
        let o = c.step(0.005, &at_rest(V3::new(0.0, 0.0, 1.0), Quat::identity()), &reference(V3::new(0.0, 0.0, 1.0), Quat::identity()), &m, false);
        let extra = o.wrench_b[2] / m.mass_kg - 9.81;
        assert!((extra - g.ri_max_mps2).abs() < 1e-9, "{extra}");
    }
}
