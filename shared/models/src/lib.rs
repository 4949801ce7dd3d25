//! Models of the OMAV shared by the plant simulator (with perturbed parameters) and the flight
//! services (with nominal ones): the tilt-rotor airframe and its allocation, the stick and
//! delta arms, the FT sensor, and their typed, validated parameters.
//!
//! Everything here is pure and allocation-free after construction, so it can run in a
//! real-time loop and in the same form in-process and in the process set.
// Index loops over the three joints read as the kinematics equations do.
#![allow(clippy::needless_range_loop)]

pub mod arm;
pub mod ft;
pub mod math;
pub mod params;
pub mod vehicle;

pub use arm::{Arm, ArmConfig, ArmKind, Delta, KinematicsError};
pub use params::{ArmParams, Check, ParamError, SensorParams, VehicleParams};
pub use vehicle::{Airframe, Allocation, Wrench};

use math::{M3, V3};

/// Mass properties of the whole vehicle (airframe + FT sensor + arm) for an arm configuration:
/// what the controller's COG compensation and the plant's rigid body use.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MassProperties {
    pub mass_kg: f64,
    /// COG in the body frame.
    pub cog_b: V3,
    /// Inertia about the COG, body axes.
    pub inertia_cog: M3,
}

/// Combines the airframe (its mass at the body origin, its principal inertia) with the FT
/// sensor and the arm as point masses at their COGs (parallel-axis theorem).
pub fn mass_properties(v: &VehicleParams, airframe_inertia: &M3, arm: &Arm, c: &ArmConfig) -> MassProperties {
    let m0 = v.airframe_mass_kg();
    let parts = [(m0, V3::zeros()), (arm.ft_mass_kg, arm.ft_pos_b), (arm.mass_kg(), c.cog_b)];
    let m: f64 = parts.iter().map(|p| p.0).sum();
    let cog = parts.iter().fold(V3::zeros(), |s, p| s + p.1 * p.0) / m;
    let mut inertia = *airframe_inertia;
    for (mi, pi) in parts {
        let r = pi - cog;
        inertia += (M3::identity() * r.dot(&r) - r * r.transpose()) * mi;
    }
    MassProperties { mass_kg: m, cog_b: cog, inertia_cog: inertia }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn whole_vehicle_mass_and_cog() {
        let v = VehicleParams::default();
        let arm = Arm::new(&ArmParams::default_stick());
        let c = arm.home();
        let mp = mass_properties(&v, &vehicle::airframe_inertia(&v), &arm, &c);
        assert!((mp.mass_kg - (4.04 + 0.23 + 0.0725)).abs() < 1e-12);
        let x = (0.23 * 0.16 + 0.0725 * 0.3575) / mp.mass_kg;
        assert!((mp.cog_b - V3::new(x, 0.0, 0.0)).norm() < 1e-12);
        // Inertia about y grows by the parallel-axis terms; about x it does not change.
        assert!((mp.inertia_cog[(0, 0)] - 0.0784).abs() < 1e-12);
        assert!(mp.inertia_cog[(1, 1)] > 0.0818);
    }
}
