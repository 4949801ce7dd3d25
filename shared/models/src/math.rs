//! Small geometry helpers shared by the models, the plant, the estimators and the controllers.
//!
//! Conventions (docs/conventions.md): Hamilton quaternions stored w first; `q_wb` rotates body
//! vectors into the world; gravity is `G_W = [0, 0, -9.81]`.

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};

pub type V3 = Vector3<f64>;
pub type M3 = Matrix3<f64>;
pub type Quat = UnitQuaternion<f64>;

/// Standard gravity (m/s²).
pub const GRAVITY_MPS2: f64 = 9.81;

/// Gravity acceleration in the world frame (z up).
pub fn g_w() -> V3 {
    V3::new(0.0, 0.0, -GRAVITY_MPS2)
}

/// The skew-symmetric matrix [v]× with [v]× u = v × u.
pub fn skew(v: &V3) -> M3 {
    M3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// The vee operator: inverse of [`skew`] on the skew part of `m`.
pub fn vee(m: &M3) -> V3 {
    V3::new(m[(2, 1)], m[(0, 2)], m[(1, 0)])
}

/// A unit quaternion from w-first storage (normalised: storage may carry round-off).
pub fn quat_from_wxyz(q: &[f64; 4]) -> Quat {
    UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
}

/// W-first storage of a unit quaternion.
pub fn quat_to_wxyz(q: &Quat) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

pub fn v3(a: &[f64; 3]) -> V3 {
    V3::new(a[0], a[1], a[2])
}

pub fn arr3(v: &V3) -> [f64; 3] {
    [v.x, v.y, v.z]
}

/// The rotation angle between two attitudes (rad, in [0, π]).
pub fn attitude_error_rad(a: &Quat, b: &Quat) -> f64 {
    a.angle_to(b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn skew_and_vee_are_inverse_and_cross() {
        let a = V3::new(0.3, -1.2, 2.0);
        let b = V3::new(-0.7, 0.1, 0.5);
        assert!((skew(&a) * b - a.cross(&b)).norm() < 1e-15);
        assert_eq!(vee(&skew(&a)), a);
    }

    #[test]
    fn quaternion_storage_is_w_first() {
        let q = Quat::from_axis_angle(&V3::z_axis(), 0.5);
        let s = quat_to_wxyz(&q);
        assert!((s[0] - (0.25f64).cos()).abs() < 1e-15);
        assert!((s[3] - (0.25f64).sin()).abs() < 1e-15);
        assert!((quat_from_wxyz(&s).angle_to(&q)).abs() < 1e-12);
    }
}
