//! The tilt-rotor airframe: geometry, the forward actuator map and the allocation
//! (body wrench → 6 tilt angles + 12 rotor speeds), after Bodie et al.
//!
//! Arm i points along a_i = (cos θ_i, sin θ_i, 0), θ_i = θ_0 + i·60°, and ends at p_i = L a_i
//! in a tilt unit that turns about a_i by the tilt angle α_i. Its coaxial pair thrusts along
//! n_i(α) = cos α e_z + sin α t_i with t_i = a_i × e_z: the arm's force lies in the plane
//! spanned by (e_z, t_i). Writing that force as F_i = f_z,i e_z + f_t,i t_i makes the wrench
//! linear in the 12 unknowns (f_z,i, f_t,i): w = A f, with
//!   force  = Σ F_i,
//!   torque = Σ p_i × F_i + κ_i F_i,  κ_i = −s_i (c_up − c_low)/2,
//! where s_i = ±1 is the upper rotor's spin (alternating by arm) and the pair shares the arm's
//! thrust equally. The allocation is f = A⁺ w (A⁺ = Aᵀ(AAᵀ)⁻¹, computed once), then
//! α_i = atan2(f_t,i, f_z,i), T_i = |F_i|, ω = sqrt(T_i / (2 k_f)) for both rotors.

use crate::math::{M3, V3};
use crate::params::VehicleParams;
use nalgebra::{SMatrix, SVector};

pub type Wrench = SVector<f64, 6>;
pub type Mat6x12 = SMatrix<f64, 6, 12>;
pub type Mat12x6 = SMatrix<f64, 12, 6>;

/// Geometry and actuator limits, precomputed from [`VehicleParams`].
#[derive(Debug, Clone)]
pub struct Airframe {
    pub params: VehicleParams,
    /// Tilt-unit centres p_i (body frame).
    pub arm_pos_b: [V3; 6],
    /// Arm axes a_i (the tilt axes).
    pub arm_axis_b: [V3; 6],
    /// t_i = a_i × e_z: the thrust direction at +90° tilt.
    pub tang_b: [V3; 6],
    /// Spin sign of each arm's upper rotor (+1: angular velocity along +n).
    pub spin: [f64; 6],
    /// Static allocation matrix A (6×12) and its pseudo-inverse.
    pub a: Mat6x12,
    pub a_pinv: Mat12x6,
}

/// One allocation result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Allocation {
    /// Rotor speeds: index 2i is arm i's upper rotor, 2i+1 its lower one (rad/s).
    pub rotor_speed_radps: [f64; 12],
    pub tilt_rad: [f64; 6],
    /// Bit i: arm i's thrust or tilt was clipped.
    pub saturated_mask: u32,
    /// The wrench these commands produce at steady state (nominal model), body frame.
    pub achieved: Wrench,
}

impl Airframe {
    pub fn new(params: &VehicleParams) -> Self {
        let g = &params.geometry;
        let ez = V3::z();
        let mut arm_pos_b = [V3::zeros(); 6];
        let mut arm_axis_b = [V3::zeros(); 6];
        let mut tang_b = [V3::zeros(); 6];
        let mut spin = [0.0; 6];
        let mut a = Mat6x12::zeros();
        let dc = params.rotor.drag_upper_m - params.rotor.drag_lower_m;
        for i in 0..6 {
            let th = (g.first_arm_angle_deg + 60.0 * i as f64).to_radians();
            let ax = V3::new(th.cos(), th.sin(), 0.0);
            arm_axis_b[i] = ax;
            arm_pos_b[i] = ax * g.arm_length_m;
            tang_b[i] = ax.cross(&ez);
            spin[i] = if i % 2 == 0 { 1.0 } else { -1.0 };
            let kappa = -spin[i] * dc / 2.0;
            for (j, d) in [ez, tang_b[i]].iter().enumerate() {
                let tq = arm_pos_b[i].cross(d) + d * kappa;
                let c = 2 * i + j;
                a.fixed_view_mut::<3, 1>(0, c).copy_from(d);
                a.fixed_view_mut::<3, 1>(3, c).copy_from(&tq);
            }
        }
        let aat = a * a.transpose();
        // A has full row rank for this geometry (checked by a test); the inverse exists.
        let a_pinv = a.transpose() * aat.try_inverse().expect("allocation matrix is rank deficient");
        Self { params: params.clone(), arm_pos_b, arm_axis_b, tang_b, spin, a, a_pinv }
    }

    /// Thrust axis n_i(α) of arm i.
    pub fn thrust_axis(&self, i: usize, tilt_rad: f64) -> V3 {
        V3::z() * tilt_rad.cos() + self.tang_b[i] * tilt_rad.sin()
    }

    /// Largest thrust of one arm (both rotors at full speed, nominal k_f) (N).
    pub fn max_arm_thrust_n(&self) -> f64 {
        2.0 * self.params.rotor.k_f * self.params.rotor.max_speed_radps.powi(2)
    }

    /// The wrench about the body origin produced by rotor speeds and tilt angles, body frame,
    /// with the given thrust constant (the plant passes its perturbed one). Rotors sit at
    /// p_i ± h n_i; each adds T n at its position and a drag torque ∓s c T n about its axis.
    pub fn forward(&self, rotor_speed_radps: &[f64; 12], tilt_rad: &[f64; 6], k_f: f64) -> Wrench {
        self.forward_each(rotor_speed_radps, tilt_rad, &[k_f; 12])
    }

    /// [`Self::forward`] with each rotor's own thrust constant (upper, lower per arm, as the
    /// speeds are ordered).
    pub fn forward_each(&self, rotor_speed_radps: &[f64; 12], tilt_rad: &[f64; 6], k_f: &[f64; 12]) -> Wrench {
        let r = &self.params.rotor;
        let h = self.params.geometry.rotor_offset_m;
        let mut f = V3::zeros();
        let mut t = V3::zeros();
        for i in 0..6 {
            let n = self.thrust_axis(i, tilt_rad[i]);
            let tu = k_f[2 * i] * rotor_speed_radps[2 * i].powi(2);
            let tl = k_f[2 * i + 1] * rotor_speed_radps[2 * i + 1].powi(2);
            let pu = self.arm_pos_b[i] + n * h;
            let pl = self.arm_pos_b[i] - n * h;
            f += n * (tu + tl);
            t += pu.cross(&(n * tu)) + pl.cross(&(n * tl));
            t += n * (-self.spin[i] * r.drag_upper_m * tu + self.spin[i] * r.drag_lower_m * tl);
        }
        Wrench::new(f.x, f.y, f.z, t.x, t.y, t.z)
    }

    /// Body wrench → actuator commands. `prev_tilt_rad` keeps an arm's tilt when its thrust
    /// is too small to define one. Thrust beyond the rotor limit is clipped per arm (its
    /// direction kept), speeds below idle are raised to idle, and tilts beyond the mechanical
    /// range are clipped; each sets the arm's bit in `saturated_mask`, and `achieved` reports
    /// what the clipped commands really produce.
    pub fn allocate(&self, w: &Wrench, prev_tilt_rad: &[f64; 6]) -> Allocation {
        let r = &self.params.rotor;
        let f = self.a_pinv * w;
        let t_max = self.max_arm_thrust_n();
        let t_min = 2.0 * r.k_f * r.min_speed_radps.powi(2);
        let lim = self.params.tilt.limit_rad;
        let mut speeds = [0.0; 12];
        let mut tilt = [0.0; 6];
        let mut mask = 0u32;
        for i in 0..6 {
            let (fz, ft) = (f[2 * i], f[2 * i + 1]);
            let mut thrust = fz.hypot(ft);
            // Below the idle thrust the direction is noise: keep the previous tilt.
            let mut a = if thrust > t_min.max(1e-9) { ft.atan2(fz) } else { prev_tilt_rad[i] };
            if a.abs() > lim {
                a = a.clamp(-lim, lim);
                mask |= 1 << i;
            }
            if thrust > t_max {
                thrust = t_max;
                mask |= 1 << i;
            }
            if thrust < t_min {
                thrust = t_min;
                if r.min_speed_radps > 0.0 && fz.hypot(ft) < t_min * 0.999 {
                    mask |= 1 << i;
                }
            }
            let w_rotor = (thrust / (2.0 * r.k_f)).sqrt();
            speeds[2 * i] = w_rotor;
            speeds[2 * i + 1] = w_rotor;
            tilt[i] = a;
        }
        let achieved = self.forward(&speeds, &tilt, r.k_f);
        Allocation { rotor_speed_radps: speeds, tilt_rad: tilt, saturated_mask: mask, achieved }
    }
}

/// Principal inertia of the airframe as a matrix.
pub fn airframe_inertia(params: &VehicleParams) -> M3 {
    let i = params.body.inertia_kg_m2;
    M3::from_diagonal(&V3::new(i[0], i[1], i[2]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn af() -> Airframe {
        let mut p = VehicleParams::default();
        // Round trips are exact only above idle: let the test cover the full range.
        p.rotor.min_speed_radps = 0.0;
        Airframe::new(&p)
    }

    fn rel(a: &Wrench, b: &Wrench) -> f64 {
        (a - b).norm()
    }

    #[test]
    fn allocation_round_trip_inside_the_limits() {
        let a = af();
        let cases = [
            Wrench::new(0.0, 0.0, 42.6, 0.0, 0.0, 0.0),
            Wrench::new(3.0, -2.0, 40.0, 0.3, -0.2, 0.1),
            Wrench::new(-10.0, 8.0, 20.0, -1.0, 2.0, -0.5),
            Wrench::new(15.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            Wrench::new(0.0, 0.0, 0.0, 0.0, 0.0, 1.5),
        ];
        for w in &cases {
            let al = a.allocate(w, &[0.0; 6]);
            assert_eq!(al.saturated_mask, 0, "{w:?}");
            let back = a.forward(&al.rotor_speed_radps, &al.tilt_rad, a.params.rotor.k_f);
            assert!(rel(&back, w) < 1e-9, "{w:?} -> {back:?}");
            assert!(rel(&al.achieved, w) < 1e-9);
        }
    }

    #[test]
    fn saturation_is_reported_and_achieved_is_true() {
        let a = af();
        let w = Wrench::new(0.0, 0.0, 400.0, 0.0, 0.0, 0.0); // > 6 × 41.6 N
        let al = a.allocate(&w, &[0.0; 6]);
        assert_eq!(al.saturated_mask, 0b11_1111);
        assert!(al.rotor_speed_radps.iter().all(|s| (*s - 1700.0).abs() < 1e-9));
        let back = a.forward(&al.rotor_speed_radps, &al.tilt_rad, a.params.rotor.k_f);
        assert!(rel(&back, &al.achieved) < 1e-12);
        assert!((al.achieved[2] - 6.0 * a.max_arm_thrust_n()).abs() < 1e-9);
    }

    #[test]
    fn hover_allocation_is_symmetric() {
        let a = af();
        let al = a.allocate(&Wrench::new(0.0, 0.0, 43.0, 0.0, 0.0, 0.0), &[0.0; 6]);
        let s0 = al.rotor_speed_radps[0];
        for s in al.rotor_speed_radps {
            assert!((s - s0).abs() < 1e-9);
        }
        for t in al.tilt_rad {
            assert!(t.abs() < 1e-12);
        }
        assert!((2.0 * 6.0 * a.params.rotor.k_f * s0 * s0 - 43.0).abs() < 1e-9);
    }

    #[test]
    fn allocation_matrix_has_full_rank() {
        let a = af();
        let svd = (a.a * a.a.transpose()).symmetric_eigenvalues();
        assert!(svd.iter().all(|v| *v > 1e-3), "{svd:?}");
    }

    #[test]
    fn idle_is_raised_and_reported() {
        let a = Airframe::new(&VehicleParams::default());
        let al = a.allocate(&Wrench::zeros(), &[0.1; 6]);
        assert!(al.rotor_speed_radps.iter().all(|s| (*s - 100.0).abs() < 1e-9));
        assert_eq!(al.tilt_rad, [0.1; 6]);
        assert_eq!(al.saturated_mask, 0b11_1111);
    }
}
