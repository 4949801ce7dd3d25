//! The arms: a rigid stick and a 3-DOF delta. Both give the tool tip, the mass beyond the FT
//! sensor and its COG for a configuration, and so the arm's gravity wrench w_a of eq. 14.
//!
//! Delta kinematics (Clavel): three motors at angles φ_k = 0°, 120°, 240° about the base
//! axis, on a circle of radius R_b; joint angle θ_k = 0 is horizontal and positive turns the
//! upper arm down. With u_k = (cos φ_k, sin φ_k, 0), the elbow is
//!   E_k = (R_b + L_a cos θ_k) u_k − L_a sin θ_k e_z   (base frame, z up, the arm below),
//! and the effector centre e satisfies |E_k − R_e u_k − e| = L_b for each k: forward
//! kinematics intersects three spheres (the lower solution), inverse kinematics solves
//! A cos θ + B sin θ = C per leg (the elbow-out solution).

use crate::math::{skew, V3};
use crate::params::{ArmParams, DeltaParams, StickParams};
use crate::vehicle::Wrench;

/// Why a delta configuration could not be computed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum KinematicsError {
    /// The target lies outside the reachable workspace.
    Unreachable,
    /// A joint would leave its limits (the joint index).
    JointLimit(usize),
    /// The arm has no joints (the stick): its tip cannot be moved.
    NoJoints,
}

impl core::fmt::Display for KinematicsError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            KinematicsError::Unreachable => write!(f, "target outside the delta arm's workspace"),
            KinematicsError::JointLimit(k) => write!(f, "joint {k} would leave its limits"),
            KinematicsError::NoJoints => write!(f, "the stick arm has no joints to move its tip"),
        }
    }
}

impl std::error::Error for KinematicsError {}

/// The delta arm's geometry and masses.
#[derive(Debug, Clone, PartialEq)]
pub struct Delta {
    pub p: DeltaParams,
    u: [V3; 3],
}

impl Delta {
    pub fn new(p: &DeltaParams) -> Self {
        let u = core::array::from_fn(|k| {
            let phi = (120.0 * k as f64).to_radians();
            V3::new(phi.cos(), phi.sin(), 0.0)
        });
        Self { p: p.clone(), u }
    }

    fn base(&self) -> V3 {
        V3::new(self.p.base_position_b_m[0], self.p.base_position_b_m[1], self.p.base_position_b_m[2])
    }

    /// Elbow k in the base frame.
    fn elbow(&self, k: usize, th: f64) -> V3 {
        self.u[k] * (self.p.base_radius_m + self.p.upper_arm_m * th.cos()) - V3::z() * (self.p.upper_arm_m * th.sin())
    }

    /// Effector centre in the body frame for joint angles θ (rad).
    pub fn forward(&self, th: &[f64; 3]) -> Result<V3, KinematicsError> {
        // Sphere centres: elbows shifted inwards by the effector radius.
        let c: [V3; 3] = core::array::from_fn(|k| self.elbow(k, th[k]) - self.u[k] * self.p.effector_radius_m);
        let l = self.p.lower_arm_m;
        // Trilateration in a frame with c0 at the origin, c1 on the x axis.
        let ex = (c[1] - c[0]).normalize();
        let i = ex.dot(&(c[2] - c[0]));
        let ey = (c[2] - c[0] - ex * i).normalize();
        let ez = ex.cross(&ey);
        let d = (c[1] - c[0]).norm();
        let j = ey.dot(&(c[2] - c[0]));
        let x = d / 2.0; // equal radii
        let y = (i * i + j * j - 2.0 * i * x) / (2.0 * j);
        let z2 = l * l - x * x - y * y;
        if z2 < 0.0 {
            return Err(KinematicsError::Unreachable);
        }
        let z = z2.sqrt();
        let p1 = c[0] + ex * x + ey * y + ez * z;
        let p2 = c[0] + ex * x + ey * y - ez * z;
        let e = if p1.z < p2.z { p1 } else { p2 };
        Ok(e + self.base())
    }

    /// Joint angles that put the effector centre at `e_b` (body frame).
    pub fn inverse(&self, e_b: &V3) -> Result<[f64; 3], KinematicsError> {
        let e = e_b - self.base();
        let (la, lb) = (self.p.upper_arm_m, self.p.lower_arm_m);
        let r = self.p.base_radius_m - self.p.effector_radius_m;
        let mut th = [0.0; 3];
        for k in 0..3 {
            let w = V3::z().cross(&self.u[k]);
            let (a, b, z) = (e.dot(&self.u[k]), e.dot(&w), e.z);
            // |(r + la cosθ − a) u + (−b) w + (−la sinθ − z) e_z| = lb
            let ca = 2.0 * la * (r - a);
            let cb = 2.0 * la * z;
            let cc = lb * lb - la * la - b * b - (r - a).powi(2) - z * z;
            let m = ca.hypot(cb);
            if m < 1e-12 || (cc / m).abs() > 1.0 {
                return Err(KinematicsError::Unreachable);
            }
            let base = cb.atan2(ca);
            let off = (cc / m).acos();
            // The two solutions mirror each other across the line from the (shifted) base
            // joint J to the target T in the leg's plane; the elbow-out one has the elbow on
            // the outer side: (T − J) × (E − J) > 0 in (radial, vertical) coordinates.
            let (dr, dz) = (a - r, z);
            let out = |t: f64| dr * (-la * t.sin()) - dz * (la * t.cos()) > 0.0;
            let (s1, s2) = (base - off, base + off);
            let pick = if out(s1) { s1 } else { s2 };
            let pick = (pick + core::f64::consts::PI).rem_euclid(2.0 * core::f64::consts::PI) - core::f64::consts::PI;
            if pick < self.p.joint_min_rad || pick > self.p.joint_max_rad {
                return Err(KinematicsError::JointLimit(k));
            }
            th[k] = pick;
        }
        Ok(th)
    }

    /// Mass that moves with the joints (kg).
    pub fn moving_mass_kg(&self) -> f64 {
        3.0 * (self.p.upper_link_mass_kg + self.p.lower_link_mass_kg) + self.p.effector_mass_kg
    }

    /// Total arm mass (kg).
    pub fn mass_kg(&self) -> f64 {
        self.p.static_mass_kg + self.moving_mass_kg()
    }

    /// The arm's COG in the body frame for joint angles θ and effector centre e (which must
    /// agree: pass `forward(θ)`).
    pub fn cog_b(&self, th: &[f64; 3], e_b: &V3) -> V3 {
        let base = self.base();
        let mut s = base * self.p.static_mass_kg + e_b * self.p.effector_mass_kg;
        for k in 0..3 {
            let joint = base + self.u[k] * self.p.base_radius_m;
            let elbow = base + self.elbow(k, th[k]);
            let eff_joint = e_b + self.u[k] * self.p.effector_radius_m;
            s += (joint + elbow) * (0.5 * self.p.upper_link_mass_kg);
            s += (elbow + eff_joint) * (0.5 * self.p.lower_link_mass_kg);
        }
        s / self.mass_kg()
    }

    /// Tool tip for effector centre e.
    pub fn tip_b(&self, e_b: &V3) -> V3 {
        e_b - V3::z() * self.p.tool_length_m
    }

    /// A comfortable mid-workspace configuration: all joints at the same angle.
    pub fn home_joints(&self) -> [f64; 3] {
        let mid = 0.5 * (self.p.joint_min_rad + self.p.joint_max_rad);
        [mid.clamp(0.2, 0.6); 3]
    }
}

/// A fitted arm, its FT mount and its configuration-dependent quantities.
#[derive(Debug, Clone, PartialEq)]
pub enum ArmKind {
    Stick(StickParams),
    Delta(Delta),
}

/// The arm with its mount, as both the plant and the flight services use it.
#[derive(Debug, Clone, PartialEq)]
pub struct Arm {
    pub kind: ArmKind,
    pub ft_mass_kg: f64,
    /// FT sensor origin in the body frame.
    pub ft_pos_b: V3,
}

/// What the arm is doing right now, for a given joint configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmConfig {
    pub joints_rad: [f64; 3],
    /// Tool tip in the body frame.
    pub tip_b: V3,
    /// COG of the mass beyond the FT sensor, body frame.
    pub cog_b: V3,
}

impl Arm {
    pub fn new(p: &ArmParams) -> Self {
        let kind = match (&p.stick, &p.delta) {
            (Some(s), _) => ArmKind::Stick(s.clone()),
            (None, Some(d)) => ArmKind::Delta(Delta::new(d)),
            // ArmParams::check refuses a file with neither.
            (None, None) => unreachable!("ArmParams without an arm passed its check"),
        };
        let m = p.mount.ft_position_b_m;
        Self { kind, ft_mass_kg: p.mount.ft_mass_kg, ft_pos_b: V3::new(m[0], m[1], m[2]) }
    }

    /// Mass beyond the FT sensor (what the sensor carries) (kg).
    pub fn mass_kg(&self) -> f64 {
        match &self.kind {
            ArmKind::Stick(s) => s.mass_kg,
            ArmKind::Delta(d) => d.mass_kg(),
        }
    }

    /// The configuration for joint angles (ignored by the stick). A delta configuration
    /// outside the workspace is an error.
    pub fn config(&self, joints_rad: &[f64; 3]) -> Result<ArmConfig, KinematicsError> {
        match &self.kind {
            ArmKind::Stick(s) => {
                let d = V3::new(s.direction_b[0], s.direction_b[1], s.direction_b[2]);
                let tip = d * s.tip_distance_m;
                // Homogeneous stick from the sensor to the tip.
                let cog = (self.ft_pos_b + tip) * 0.5;
                Ok(ArmConfig { joints_rad: [0.0; 3], tip_b: tip, cog_b: cog })
            }
            ArmKind::Delta(d) => {
                let e = d.forward(joints_rad)?;
                Ok(ArmConfig { joints_rad: *joints_rad, tip_b: d.tip_b(&e), cog_b: d.cog_b(joints_rad, &e) })
            }
        }
    }

    /// Joint angles that put the tool tip at `tip_b` (inverse kinematics, elbow-out branch).
    pub fn joints_for_tip(&self, tip_b: &V3) -> Result<[f64; 3], KinematicsError> {
        match &self.kind {
            ArmKind::Stick(_) => Err(KinematicsError::NoJoints),
            ArmKind::Delta(d) => d.inverse(&(tip_b + V3::z() * d.p.tool_length_m)),
        }
    }

    /// The home configuration: the stick as mounted, the delta at mid-workspace.
    pub fn home(&self) -> ArmConfig {
        let j = match &self.kind {
            ArmKind::Stick(_) => [0.0; 3],
            ArmKind::Delta(d) => d.home_joints(),
        };
        self.config(&j).expect("home configuration is reachable")
    }

    /// The leading axis χ: unit vector from the body origin to the tool tip.
    pub fn leading_axis_b(&self, c: &ArmConfig) -> V3 {
        c.tip_b.normalize()
    }

    /// Eq. 14: the wrench the arm's gravity exerts, force and torque about `about_b` (body
    /// frame), for gravity `g_b` expressed in the body frame (R_WBᵀ g_W). The paper writes it
    /// about the body origin; the FT sensor measures it about its own origin.
    pub fn gravity_wrench(&self, c: &ArmConfig, g_b: &V3, about_b: &V3) -> Wrench {
        let f = g_b * self.mass_kg();
        let t = (c.cog_b - about_b).cross(&f);
        Wrench::new(f.x, f.y, f.z, t.x, t.y, t.z)
    }

    /// Torque about the sensor of a force at the tool tip: [r_FT]× f.
    pub fn tip_lever_b(&self, c: &ArmConfig) -> V3 {
        c.tip_b - self.ft_pos_b
    }

    /// The skew matrix [r_FT]× of eq. 60.
    pub fn tip_lever_skew(&self, c: &ArmConfig) -> crate::math::M3 {
        skew(&self.tip_lever_b(c))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::ArmParams;

    fn delta() -> Delta {
        Delta::new(ArmParams::default_delta().delta.as_ref().unwrap())
    }

    #[test]
    fn delta_forward_inverse_is_identity_across_the_workspace() {
        let d = delta();
        let mut n = 0;
        for a in 0..9 {
            for b in 0..9 {
                for c in 0..9 {
                    let th = [-0.5 + 0.2 * a as f64, -0.5 + 0.2 * b as f64, -0.5 + 0.2 * c as f64];
                    let Ok(e) = d.forward(&th) else { continue };
                    let back = d.inverse(&e).unwrap();
                    for k in 0..3 {
                        assert!((back[k] - th[k]).abs() < 1e-9, "{th:?} -> {e:?} -> {back:?}");
                    }
                    let e2 = d.forward(&back).unwrap();
                    assert!((e2 - e).norm() < 1e-12);
                    n += 1;
                }
            }
        }
        assert!(n > 500, "only {n} reachable samples");
    }

    #[test]
    fn delta_symmetric_configuration_is_on_the_axis() {
        let d = delta();
        let e = d.forward(&[0.3; 3]).unwrap();
        assert!(e.x.abs() < 1e-12 && e.y.abs() < 1e-12);
        // By hand: radial offset r = R_b − R_e + L_a cos θ, height from the lower arm.
        let p = &d.p;
        let r = p.base_radius_m - p.effector_radius_m + p.upper_arm_m * 0.3f64.cos();
        let z = -p.upper_arm_m * 0.3f64.sin() - (p.lower_arm_m.powi(2) - r * r).sqrt();
        assert!((e.z - (p.base_position_b_m[2] + z)).abs() < 1e-12);
        assert!(d.inverse(&V3::new(0.0, 0.0, 0.5)).is_err());
    }

    #[test]
    fn delta_cog_by_hand_for_the_symmetric_case() {
        let d = delta();
        let th = [0.3; 3];
        let e = d.forward(&th).unwrap();
        let c = d.cog_b(&th, &e);
        let p = &d.p;
        // Symmetric: on the axis. Height: mass-weighted mean of the bodies' heights.
        let zb = p.base_position_b_m[2];
        let ze = zb - p.upper_arm_m * 0.3f64.sin();
        let z = (zb * p.static_mass_kg + e.z * p.effector_mass_kg + 3.0 * p.upper_link_mass_kg * (zb + ze) / 2.0 + 3.0 * p.lower_link_mass_kg * (ze + e.z) / 2.0) / d.mass_kg();
        assert!(c.x.abs() < 1e-12 && c.y.abs() < 1e-12);
        assert!((c.z - z).abs() < 1e-12);
        assert!((d.moving_mass_kg() - 0.28).abs() < 1e-12);
        assert!((d.mass_kg() - 0.72).abs() < 1e-12);
    }

    #[test]
    fn gravity_wrench_by_hand() {
        let arm = Arm::new(&ArmParams::default_stick());
        let c = arm.home();
        // Stick along x from 0.16 to 0.555: COG at 0.3575. Level vehicle: g_b = (0,0,-9.81).
        let g = V3::new(0.0, 0.0, -9.81);
        let w = arm.gravity_wrench(&c, &g, &arm.ft_pos_b);
        let m = 0.0725;
        assert!((w[2] + m * 9.81).abs() < 1e-12);
        // τ = r × f = (0.1975,0,0) × (0,0,−m g) = (0, +0.1975 m g, 0)
        assert!((w[4] - (0.3575 - 0.16) * m * 9.81).abs() < 1e-12);
        assert!(w[3].abs() < 1e-15 && w[5].abs() < 1e-15);
        // Pitched 90° nose down: gravity along +x_B, no torque about the sensor.
        let w = arm.gravity_wrench(&c, &V3::new(9.81, 0.0, 0.0), &arm.ft_pos_b);
        assert!((w[0] - m * 9.81).abs() < 1e-12 && w.fixed_rows::<3>(3).norm() < 1e-15);
        // The paper's eq. 14, about the body origin.
        let w0 = arm.gravity_wrench(&c, &g, &V3::zeros());
        assert!((w0[4] - 0.3575 * m * 9.81).abs() < 1e-12);
    }

    #[test]
    fn stick_tip_and_leading_axis() {
        let arm = Arm::new(&ArmParams::default_stick());
        let c = arm.home();
        assert!((c.tip_b - V3::new(0.555, 0.0, 0.0)).norm() < 1e-15);
        assert!((arm.tip_lever_b(&c).norm() - 0.395).abs() < 1e-12);
        assert!((arm.leading_axis_b(&c) - V3::x()).norm() < 1e-15);
    }
}
