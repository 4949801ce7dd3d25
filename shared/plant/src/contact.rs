//! Point contact with finite rectangles: penalty normal force (no adhesion) and regularised
//! Coulomb friction; and sphere-against-rectangle tests for collision detection.

use crate::params::{ContactParams, WorkpieceSpec};
use omav_models::math::{quat_from_wxyz, Quat, M3, V3};

/// A rectangle in the world: frame P, outward normal z_P, extents ±half along x_P, y_P.
#[derive(Debug, Clone, PartialEq)]
pub struct Surface {
    pub origin_w: V3,
    pub q_wp: Quat,
    /// R_WPᵀ, cached: every contact evaluation maps points into the surface frame.
    r_pw: M3,
    pub half: [f64; 2],
    pub params: ContactParams,
}

/// The contact force on a point and what it took to produce it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ContactForce {
    /// Force on the point, world frame.
    pub force_w: V3,
    /// Penetration depth (m), 0 when apart.
    pub depth_m: f64,
    pub normal_n: f64,
    pub touching: bool,
}

impl Surface {
    pub fn new(origin_w: V3, q_wp: Quat, half: [f64; 2], params: &ContactParams) -> Self {
        let r_pw = q_wp.to_rotation_matrix().matrix().transpose();
        Self { origin_w, q_wp, r_pw, half, params: params.clone() }
    }

    pub fn from_spec(s: &WorkpieceSpec, params: &ContactParams) -> Self {
        Self::new(V3::new(s.position_w_m[0], s.position_w_m[1], s.position_w_m[2]), quat_from_wxyz(&s.q_wp), s.half_size_m, &s.contact(params))
    }

    /// The ground: a large horizontal rectangle at z = 0.
    pub fn ground(params: &ContactParams) -> Self {
        Self::new(V3::zeros(), Quat::identity(), [1e3, 1e3], params)
    }

    pub fn normal_w(&self) -> V3 {
        self.r_pw.row(2).transpose()
    }

    /// A world point in the surface frame.
    pub fn to_local(&self, x_w: &V3) -> V3 {
        self.r_pw * (x_w - self.origin_w)
    }

    /// Contact force on a point at `x_w` moving at `v_w`.
    pub fn contact(&self, x_w: &V3, v_w: &V3) -> ContactForce {
        let l = self.to_local(x_w);
        let p = &self.params;
        if l.x.abs() > self.half[0] || l.y.abs() > self.half[1] || l.z >= 0.0 || l.z < -p.detect_depth_m {
            return ContactForce::default();
        }
        let n = self.normal_w();
        let depth = -l.z;
        let depth_rate = -v_w.dot(&n);
        // No adhesion: a separating point with high damping must not be pulled back.
        let fn_ = (p.stiffness_n_per_m * depth + p.damping_ns_per_m * depth_rate).max(0.0);
        let vt = v_w - n * v_w.dot(&n);
        let ft = -vt * (p.friction_mu * fn_ / (vt.norm_squared() + p.friction_reg_mps.powi(2)).sqrt());
        ContactForce { force_w: n * fn_ + ft, depth_m: depth, normal_n: fn_, touching: true }
    }

    /// True when a sphere of radius `r` at `x_w` touches the workpiece, taken as a slab of
    /// the rectangle's extent and `detect_depth_m` thick behind its face.
    pub fn sphere_touches(&self, x_w: &V3, r: f64) -> bool {
        let l = self.to_local(x_w);
        let cx = l.x.clamp(-self.half[0], self.half[0]);
        let cy = l.y.clamp(-self.half[1], self.half[1]);
        let cz = l.z.clamp(-self.params.detect_depth_m, 0.0);
        (l.x - cx).powi(2) + (l.y - cy).powi(2) + (l.z - cz).powi(2) <= r * r
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::PlantParams;

    fn table() -> Surface {
        Surface::new(V3::zeros(), Quat::identity(), [0.5, 0.5], &PlantParams::default().contact)
    }

    #[test]
    fn no_force_when_apart_or_outside() {
        let s = table();
        assert!(!s.contact(&V3::new(0.0, 0.0, 0.01), &V3::zeros()).touching);
        assert!(!s.contact(&V3::new(0.6, 0.0, -0.01), &V3::zeros()).touching);
        assert!(!s.contact(&V3::new(0.0, 0.0, -0.2), &V3::zeros()).touching); // behind
        assert_eq!(s.contact(&V3::new(0.0, 0.0, 0.01), &V3::zeros()).force_w, V3::zeros());
    }

    #[test]
    fn static_penetration_gives_k_d_and_no_adhesion() {
        let s = table();
        let c = s.contact(&V3::new(0.1, 0.1, -0.002), &V3::zeros());
        assert!((c.force_w.z - s.params.stiffness_n_per_m * 0.002).abs() < 1e-12);
        // Pulling away fast: damping would pull, the clamp keeps it at zero.
        let c = s.contact(&V3::new(0.1, 0.1, -0.0001), &V3::new(0.0, 0.0, 1.0));
        assert_eq!(c.normal_n, 0.0);
    }

    #[test]
    fn sliding_friction_is_mu_times_normal() {
        let s = table();
        let c = s.contact(&V3::new(0.0, 0.0, -0.002), &V3::new(0.3, 0.0, 0.0));
        let fn_ = c.force_w.z;
        let ratio = -c.force_w.x / fn_;
        // Regularised: μ v/√(v²+ε²) = μ · 0.99944 at 0.3 m/s with ε = 0.01 m/s.
        assert!((ratio - s.params.friction_mu).abs() < 1e-3 * s.params.friction_mu, "{ratio}");
        assert!(c.force_w.y.abs() < 1e-15);
    }

    #[test]
    fn tilted_surface_pushes_along_its_normal() {
        let q = Quat::from_axis_angle(&V3::y_axis(), -core::f64::consts::FRAC_PI_2); // z_P = −x_W
        let s = Surface::new(V3::zeros(), q, [0.5, 0.5], &PlantParams::default().contact);
        let n = s.normal_w();
        let x = n * -0.001;
        let c = s.contact(&x, &V3::zeros());
        assert!((c.force_w - n * (s.params.stiffness_n_per_m * 0.001)).norm() < 1e-9);
    }

    #[test]
    fn sphere_collision() {
        let s = table();
        assert!(s.sphere_touches(&V3::new(0.0, 0.0, 0.05), 0.06));
        assert!(!s.sphere_touches(&V3::new(0.0, 0.0, 0.07), 0.06));
        assert!(s.sphere_touches(&V3::new(0.54, 0.0, 0.0), 0.06)); // over the edge
        assert!(!s.sphere_touches(&V3::new(0.6, 0.0, 0.0), 0.06));
        assert!(!s.sphere_touches(&V3::new(0.0, 0.0, -0.5), 0.06)); // far behind
    }
}
