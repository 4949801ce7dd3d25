//! Estimation for the OMAV: the paper's unified EKF (§4, eq. 38–74), which separates the
//! interaction force at the tool tip from the disturbance wrench, and the momentum-based
//! observer of eq. 77 beside it on the same inputs. Pure step functions, allocation-free after
//! construction; docs/estimation.md maps every equation to code.
// A NaN must fail a gate: `!(x <= gate)` is true for NaN where `x > gate` is not.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod contact_point;
pub mod ekf;
pub mod ft_comp;
pub mod momentum;
pub mod service;

pub use ekf::{Ekf, EkfModel, EkfNoise, State};
pub use momentum::MomentumObserver;
pub use service::{Estimator, FtSetup, Meas, ObserverSpec};

use omav_models::params::{positive, within, Check, KeyError};
use serde::Deserialize;

/// `deploy/params/ekf.toml`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EstimationParams {
    pub ekf: EkfNoise,
    pub input: InputParams,
    pub ft: FtCompParams,
    pub momentum: MomentumParams,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputParams {
    /// Nominal first-order lag of the actuators applied to the commanded wrench (s); 0 off.
    pub lag_s: f64,
    /// Duration of the in-flight thrust calibration (s); 0 off.
    pub thrust_calibration_s: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FtCompParams {
    /// Tare duration at start-up (s), at the FT rate.
    pub tare_s: f64,
    /// Re-tare window out of contact (s): while the controller is in free flight, each window
    /// of this length re-tares the bias to its mean (the sensor's thermal drift); 0 = off.
    pub retare_s: f64,
    /// The sensor's bias drift as its data sheet (or a bench test) gives it, per axis (N and
    /// N m per √s): how uncertain the bias is a time after the last tare, which the contact
    /// point's tolerance at the tip allows for (contact_point::BIAS_SIGMAS).
    pub bias_rw_n_sqrt_s: f64,
    pub bias_rw_nm_sqrt_s: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MomentumParams {
    /// The published observer's gain K_I (1/s), the same on all six axes.
    pub gain_per_s: f64,
    /// The velocity and body rate the observer's momentum is taken from.
    pub velocity: VelocitySource,
}

/// Where a momentum observer reads the vehicle's velocity and body rate from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VelocitySource {
    /// The EKF's own velocity and body rate: the best the vehicle has (the filter fuses
    /// mocap, gyro and accelerometer), so a comparison of the two estimators is not one of
    /// their inputs.
    Ekf,
    /// The mocap driver's differentiated velocity and the raw gyro: what the paper fed its
    /// observer (§5.5).
    Mocap,
}

impl VelocitySource {
    /// The name the parameter files and the JSON use.
    pub fn name(self) -> &'static str {
        match self {
            VelocitySource::Ekf => "ekf",
            VelocitySource::Mocap => "mocap",
        }
    }
}

impl Check for EstimationParams {
    fn check(&self) -> Result<(), KeyError> {
        let e = &self.ekf;
        let k = |x: KeyError| x.within("ekf");
        for (name, v) in [
            ("thrust_n", e.thrust_n),
            ("torque_nm", e.torque_nm),
            ("f_i_rw", e.f_i_rw),
            ("f_d_rw", e.f_d_rw),
            ("tau_d_rw", e.tau_d_rw),
            ("pos_m", e.pos_m),
            ("att_rad", e.att_rad),
            ("vel_mps", e.vel_mps),
            ("gyro_radps", e.gyro_radps),
            ("ft_force_n", e.ft_force_n),
            ("accel_mps2 (0 = off)", if e.accel_mps2 == 0.0 { 1.0 } else { e.accel_mps2 }),
            ("ft_torque_nm", e.ft_torque_nm),
            ("init_pos_m", e.init_pos_m),
            ("init_att_rad", e.init_att_rad),
            ("init_vel_mps", e.init_vel_mps),
            ("init_rate_radps", e.init_rate_radps),
            ("init_force_n", e.init_force_n),
            ("init_torque_nm", e.init_torque_nm),
            ("gyro_bias_rw", e.gyro_bias_rw),
            ("accel_bias_rw", e.accel_bias_rw),
            ("init_gyro_bias_radps", e.init_gyro_bias_radps),
            ("init_accel_bias_mps2", e.init_accel_bias_mps2),
            ("gate_motion", e.gate_motion),
            ("gate_ft", e.gate_ft),
        ] {
            positive(name, v).map_err(k)?;
        }
        within("lag_s", self.input.lag_s, 0.0, 1.0).map_err(|x| x.within("input"))?;
        within("thrust_calibration_s", self.input.thrust_calibration_s, 0.0, 60.0).map_err(|x| x.within("input"))?;
        within("tare_s", self.ft.tare_s, 0.001, 60.0).map_err(|x| x.within("ft"))?;
        within("bias_rw_n_sqrt_s", self.ft.bias_rw_n_sqrt_s, 0.0, 1.0).map_err(|x| x.within("ft"))?;
        within("bias_rw_nm_sqrt_s", self.ft.bias_rw_nm_sqrt_s, 0.0, 0.1).map_err(|x| x.within("ft"))?;
        if self.ft.retare_s != 0.0 {
            within("retare_s (0 = off)", self.ft.retare_s, 0.05, 60.0).map_err(|x| x.within("ft"))?;
        }
        within("gain_per_s", self.momentum.gain_per_s, 0.01, 1000.0).map_err(|x| x.within("momentum"))?;
        Ok(())
    }
}
