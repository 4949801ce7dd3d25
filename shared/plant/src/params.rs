//! The plant's own parameters (`deploy/params/plant.toml`) and the world a scenario puts it in
//! (workpieces, wind, initial pose).

use omav_models::params::{all_within, positive, within, Check, KeyError};
use serde::Deserialize;

/// Integration, contact and model-mismatch settings.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantParams {
    pub integration: IntegrationParams,
    pub contact: ContactParams,
    pub ground: ContactParams,
    pub mismatch: MismatchParams,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IntegrationParams {
    /// Plant tick rate (Hz): sensors are sampled on this grid, actuators read once per tick.
    pub rate_hz: f64,
    /// RK4 sub-steps per tick, for stiff contact.
    pub substeps: u32,
}

/// Penalty contact: normal force k d + c ḋ (never pulling), regularised Coulomb friction.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ContactParams {
    pub stiffness_n_per_m: f64,
    pub damping_ns_per_m: f64,
    pub friction_mu: f64,
    /// Friction reaches μ F_n over this sliding speed: F_t = −μ F_n v_t / √(|v_t|² + ε²) (m/s).
    pub friction_reg_mps: f64,
    /// A point counts as inside a surface up to this depth behind it (m): deeper is "behind".
    pub detect_depth_m: f64,
}

/// How far the plant strays from the nominal model, drawn per seed (DESIGN.md §5).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MismatchParams {
    /// Relative half-ranges of uniform draws.
    pub mass_frac: f64,
    pub k_f_frac: f64,
    pub inertia_frac: f64,
    /// The COG moves by a vector drawn uniformly in a ball of this radius (m).
    pub cog_offset_max_m: f64,
    /// Each of the 12 rotors' thrust constant differs from the vehicle's (`k_f_frac`) by a
    /// factor drawn uniformly within ±this (the spread of props and motors of one batch).
    pub rotor_k_f_spread_frac: f64,
}

impl Default for PlantParams {
    fn default() -> Self {
        Self {
            integration: IntegrationParams { rate_hz: 1000.0, substeps: 1 },
            contact: ContactParams { stiffness_n_per_m: 3000.0, damping_ns_per_m: 30.0, friction_mu: 0.3, friction_reg_mps: 0.01, detect_depth_m: 0.05 },
            ground: ContactParams { stiffness_n_per_m: 20000.0, damping_ns_per_m: 400.0, friction_mu: 0.8, friction_reg_mps: 0.01, detect_depth_m: 0.2 },
            mismatch: MismatchParams { mass_frac: 0.05, k_f_frac: 0.10, inertia_frac: 0.10, cog_offset_max_m: 0.01, rotor_k_f_spread_frac: 0.05 },
        }
    }
}

impl Check for ContactParams {
    fn check(&self) -> Result<(), KeyError> {
        positive("stiffness_n_per_m", self.stiffness_n_per_m)?;
        within("damping_ns_per_m", self.damping_ns_per_m, 0.0, 1e6)?;
        within("friction_mu", self.friction_mu, 0.0, 5.0)?;
        positive("friction_reg_mps", self.friction_reg_mps)?;
        positive("detect_depth_m", self.detect_depth_m)
    }
}

impl Check for PlantParams {
    fn check(&self) -> Result<(), KeyError> {
        let i = |e: KeyError| e.within("integration");
        within("rate_hz", self.integration.rate_hz, 100.0, 100_000.0).map_err(i)?;
        if self.integration.substeps == 0 || self.integration.substeps > 100 {
            return Err(KeyError { key: "integration.substeps".into(), msg: "must be within [1, 100]".into() });
        }
        if (1e9 / self.integration.rate_hz).fract() != 0.0 {
            return Err(KeyError { key: "integration.rate_hz".into(), msg: "must give a whole number of nanoseconds per tick".into() });
        }
        self.contact.check().map_err(|e| e.within("contact"))?;
        self.ground.check().map_err(|e| e.within("ground"))?;
        let m = |e: KeyError| e.within("mismatch");
        within("mass_frac", self.mismatch.mass_frac, 0.0, 0.5).map_err(m)?;
        within("k_f_frac", self.mismatch.k_f_frac, 0.0, 0.5).map_err(m)?;
        within("inertia_frac", self.mismatch.inertia_frac, 0.0, 0.5).map_err(m)?;
        within("cog_offset_max_m", self.mismatch.cog_offset_max_m, 0.0, 0.1).map_err(m)?;
        within("rotor_k_f_spread_frac", self.mismatch.rotor_k_f_spread_frac, 0.0, 0.3).map_err(m)?;
        Ok(())
    }
}

/// A finite rectangular workpiece: its frame P has the outward normal as z_P, the rectangle
/// spans ±half_size along x_P and y_P.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorkpieceSpec {
    /// Its name: the motion-capture rigid body's, and what a task finds it by.
    #[serde(default)]
    pub name: String,
    pub position_w_m: [f64; 3],
    /// Orientation q_WP, w first.
    pub q_wp: [f64; 4],
    pub half_size_m: [f64; 2],
    /// The workpiece's own contact stiffness (N/m), for one harder or softer than the
    /// `[contact]` default of plant.toml (a rubber tip on wood or aluminium: tens of kN/m).
    #[serde(default)]
    pub stiffness_n_per_m: Option<f64>,
    /// Its own contact damping (N s/m); the `[contact]` default when absent.
    #[serde(default)]
    pub damping_ns_per_m: Option<f64>,
}

/// The stiffest contact the plant integrates (N/m): at 1 kHz with one RK4 step, the lightest
/// tool-tip mass (≈ 0.3 kg, a sideways push through the body's inertia) rings at ω h ≈ 0.6
/// here, inside RK4's accurate range; stiffer needs `integration.substeps`.
pub const MAX_CONTACT_STIFFNESS_N_PER_M: f64 = 2.0e5;

impl WorkpieceSpec {
    /// The contact parameters of this workpiece: the defaults with its own values put in.
    pub fn contact(&self, defaults: &ContactParams) -> ContactParams {
        let mut c = defaults.clone();
        if let Some(k) = self.stiffness_n_per_m {
            c.stiffness_n_per_m = k;
        }
        if let Some(d) = self.damping_ns_per_m {
            c.damping_ns_per_m = d;
        }
        c
    }
}

impl Check for WorkpieceSpec {
    fn check(&self) -> Result<(), KeyError> {
        all_within("position_w_m", &self.position_w_m, -1e3, 1e3)?;
        let n = self.q_wp.iter().map(|v| v * v).sum::<f64>().sqrt();
        within("q_wp (norm)", n, 1.0 - 1e-6, 1.0 + 1e-6)?;
        all_within("half_size_m", &self.half_size_m, 1e-3, 100.0)?;
        if let Some(k) = self.stiffness_n_per_m {
            within("stiffness_n_per_m", k, 1.0, MAX_CONTACT_STIFFNESS_N_PER_M)?;
        }
        if let Some(d) = self.damping_ns_per_m {
            within("damping_ns_per_m", d, 0.0, 1e4)?;
        }
        Ok(())
    }
}

/// Wind: mean + gust steps + first-order (Dryden-style) turbulence, force in the world frame,
/// torque in the body frame (a floor fan: mostly torque and z force).
#[derive(Debug, Clone, PartialEq, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct WindParams {
    pub mean_force_w_n: [f64; 3],
    pub mean_torque_b_nm: [f64; 3],
    /// Stationary standard deviation of the turbulence per axis.
    pub turbulence_force_sigma_n: f64,
    pub turbulence_torque_sigma_nm: f64,
    /// Correlation time of the turbulence (s): the shaping filter's time constant.
    pub turbulence_tau_s: f64,
    #[serde(default)]
    pub gust: Vec<GustSpec>,
}

/// A gust: ramps up over `rise_s`, holds, ramps down over `rise_s`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GustSpec {
    pub start_s: f64,
    pub duration_s: f64,
    pub rise_s: f64,
    pub force_w_n: [f64; 3],
    pub torque_b_nm: [f64; 3],
}

/// Gusts a scenario may list (fixed so the plant allocates nothing per step).
pub const MAX_GUSTS: usize = 16;

impl Check for WindParams {
    fn check(&self) -> Result<(), KeyError> {
        all_within("mean_force_w_n", &self.mean_force_w_n, -100.0, 100.0)?;
        all_within("mean_torque_b_nm", &self.mean_torque_b_nm, -10.0, 10.0)?;
        within("turbulence_force_sigma_n", self.turbulence_force_sigma_n, 0.0, 50.0)?;
        within("turbulence_torque_sigma_nm", self.turbulence_torque_sigma_nm, 0.0, 5.0)?;
        if self.turbulence_force_sigma_n > 0.0 || self.turbulence_torque_sigma_nm > 0.0 {
            positive("turbulence_tau_s", self.turbulence_tau_s)?;
        }
        if self.gust.len() > MAX_GUSTS {
            return Err(KeyError { key: "gust".into(), msg: format!("at most {MAX_GUSTS} gusts") });
        }
        for (i, g) in self.gust.iter().enumerate() {
            let k = |e: KeyError| e.within(&format!("gust[{i}]"));
            within("start_s", g.start_s, 0.0, 1e6).map_err(k)?;
            positive("duration_s", g.duration_s).map_err(k)?;
            within("rise_s", g.rise_s, 0.0, g.duration_s / 2.0).map_err(k)?;
            all_within("force_w_n", &g.force_w_n, -100.0, 100.0).map_err(k)?;
            all_within("torque_b_nm", &g.torque_b_nm, -10.0, 10.0).map_err(k)?;
        }
        Ok(())
    }
}
