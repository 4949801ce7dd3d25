//! What the EKF and the controller share: the arm's configuration from its encoders and the
//! mass properties that follow, and the messages' header.

use crate::scenario::Resolved;
use omav_messages::ArmJointState;
use omav_messages::Header;
use omav_models::math::M3;
use omav_models::vehicle::airframe_inertia;
use omav_models::{mass_properties, Arm, ArmConfig, ArmKind, VehicleParams};

pub(crate) fn hdr(seq: u64, stamp_ns: u64, origin_ns: u64) -> Header {
    Header { seq, stamp_ns, origin_ns, publish_ns: stamp_ns }
}

/// The arm's configuration from its joint encoders, and what follows from it for the models.
#[derive(Debug, Clone)]
pub(crate) struct ArmModel {
    pub(crate) arm: Arm,
    pub(crate) cfg: ArmConfig,
    vehicle: VehicleParams,
    af_inertia: M3,
}

impl ArmModel {
    pub(crate) fn new(res: &Resolved, joints: &[f64; 3]) -> Self {
        let arm = Arm::new(&res.arm);
        let cfg = arm.config(joints).unwrap_or_else(|_| arm.home());
        Self { arm, cfg, vehicle: res.vehicle.clone(), af_inertia: airframe_inertia(&res.vehicle) }
    }

    /// Takes the encoders' reading; true when the configuration changed (the stick never does).
    pub(crate) fn update(&mut self, js: &ArmJointState) -> bool {
        if matches!(self.arm.kind, ArmKind::Stick(_)) || js.joint_rad == self.cfg.joints_rad {
            return false;
        }
        match self.arm.config(&js.joint_rad) {
            Ok(c) => {
                self.cfg = c;
                true
            }
            Err(_) => false,
        }
    }

    pub(crate) fn mass(&self) -> omav_models::MassProperties {
        mass_properties(&self.vehicle, &self.af_inertia, &self.arm, &self.cfg)
    }
}

/// The delta arm's joints for the task's first tool target (the stick: none).
pub fn initial_joints(res: &Resolved) -> Option<[f64; 3]> {
    Arm::new(&res.arm).joints_for_tip(&res.reference.sample(0.0).tool_b).ok()
}

/// The joints the plant starts with: [`initial_joints`], or the arm's home.
pub(crate) fn start_joints(res: &Resolved) -> [f64; 3] {
    initial_joints(res).unwrap_or_else(|| Arm::new(&res.arm).home().joints_rad)
}
