//! FT pre-compensation before the EKF update (paper §2.3, eq. 14–16):
//! - the arm's gravity and inertial reaction, −m_a s_a and (c_a − p_FT) × (−m_a s_a), where
//!   s_a is the specific force at the arm's COG from the accelerometer (s_B at the body origin
//!   plus ω × (ω × c_a); the angular-acceleration term is neglected). At rest s_a = −g_B and
//!   this is exactly w_a of eq. 14; in motion it also removes the arm's inertial reaction;
//! - the bias, tared as the mean of the gravity-compensated readings over the first
//!   `tare_samples` samples, while the vehicle is free of contact and disturbance (the
//!   paper's initialisation assumption: the vehicle rests on its legs before take-off). Until
//!   the tare is done the mean so far stands in for it, so the filter sees the FT from the
//!   first sample: a zero reading (the first one exactly) that pins f_i at rest, where
//!   leaving it out let the legs' ground reaction be booked as 25 N of f_i.

use omav_models::math::V3;
use omav_models::Wrench;

#[derive(Debug, Clone)]
pub struct FtCompensator {
    arm_mass_kg: f64,
    arm_cog_b: V3,
    ft_pos_b: V3,
    tare_samples: u32,
    n: u32,
    sum: Wrench,
    pub bias: Option<Wrench>,
}

impl FtCompensator {
    pub fn new(arm_mass_kg: f64, arm_cog_b: V3, ft_pos_b: V3, tare_samples: u32) -> Self {
        Self { arm_mass_kg, arm_cog_b, ft_pos_b, tare_samples: tare_samples.max(1), n: 0, sum: Wrench::zeros(), bias: None }
    }

    /// The arm's COG moved (a delta's joints). The tared bias is the sensor's and stays.
    pub fn set_arm_cog(&mut self, arm_cog_b: V3) {
        self.arm_cog_b = arm_cog_b;
    }

    /// The reading with the arm's gravity and inertia removed (bias still in).
    pub fn without_arm(&self, ft: &Wrench, spec_b: &V3, w_b: &V3) -> Wrench {
        let s_a = spec_b + w_b.cross(&w_b.cross(&self.arm_cog_b));
        let fa = -s_a * self.arm_mass_kg;
        let ta = (self.arm_cog_b - self.ft_pos_b).cross(&fa);
        ft - Wrench::new(fa.x, fa.y, fa.z, ta.x, ta.y, ta.z)
    }

    /// Feeds one reading; returns it fully compensated, and whether it went into the tare.
    /// During the tare the bias is the mean of the readings so far, this one included.
    pub fn compensate(&mut self, ft: &Wrench, spec_b: &V3, w_b: &V3) -> (Wrench, bool) {
        let z = self.without_arm(ft, spec_b, w_b);
        match self.bias {
            Some(b) => (z - b, false),
            None => {
                self.sum += z;
                self.n += 1;
                let mean = self.sum / self.n as f64;
                if self.n >= self.tare_samples {
                    self.bias = Some(mean);
                }
                (z - mean, true)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use omav_models::arm::Arm;
    use omav_models::ft::ft_ideal;
    use omav_models::math::{g_w, Quat};
    use omav_models::params::ArmParams;

    /// The delta arm at home, a sensor bias, and a compensator that tares over `tare` samples.
    fn fixture(tare: u32) -> (Arm, omav_models::arm::ArmConfig, Wrench, FtCompensator) {
        let arm = Arm::new(&ArmParams::default_delta());
        let c = arm.home();
        let comp = FtCompensator::new(arm.mass_kg(), c.cog_b, arm.ft_pos_b, tare);
        (arm, c, Wrench::new(0.4, -0.2, 1.0, 0.01, 0.02, -0.03), comp)
    }

    #[test]
    fn at_rest_in_any_attitude_the_arm_and_bias_vanish() {
        let (arm, c, bias, mut comp) = fixture(10);
        let q0 = Quat::identity();
        let g_b = q0.inverse() * g_w();
        for k in 0..10 {
            // A reading that differs from the others shows as its difference from the mean
            // so far; the first is zero whatever it is.
            let m = ft_ideal(&arm, &c, &g_b, &V3::zeros(), &V3::zeros()) + bias + Wrench::repeat(0.01 * k as f64);
            let (z, taring) = comp.compensate(&m, &(-g_b), &V3::zeros());
            assert!(taring);
            let expect = 0.01 * k as f64 - 0.01 * (k as f64) / 2.0;
            assert!((z - Wrench::repeat(expect)).norm() < 1e-12, "{k}: {z:?}");
        }
        let b = comp.bias.expect("tared after 10 samples");
        assert!((b - bias - Wrench::repeat(0.045)).norm() < 1e-12, "{b:?}");
        let bias = b;
        for (ax, a) in [(V3::x_axis(), 0.5), (V3::y_axis(), -0.8)] {
            let q = Quat::from_axis_angle(&ax, a);
            let g_b = q.inverse() * g_w();
            let f = V3::new(0.0, 0.0, 3.0);
            let m = ft_ideal(&arm, &c, &g_b, &V3::zeros(), &f) + bias;
            let (z, taring) = comp.compensate(&m, &(-g_b), &V3::zeros());
            assert!(!taring);
            let expect = ft_ideal(&arm, &c, &V3::zeros(), &V3::zeros(), &f);
            assert!((z - expect).norm() < 1e-12, "{z:?}");
        }
    }

    #[test]
    fn in_motion_the_arms_inertial_reaction_is_removed_too() {
        // Eq. 15–17 while the vehicle accelerates and turns: the arm's COG accelerates with
        // the body origin plus ω × (ω × c_a) (and α × c_a, which the compensation leaves out).
        let (arm, c, bias, mut comp) = fixture(1);
        let g0 = g_w();
        comp.compensate(&(ft_ideal(&arm, &c, &g0, &V3::zeros(), &V3::zeros()) + bias), &(-g0), &V3::zeros());
        let q = Quat::from_euler_angles(0.2, -0.3, 1.1);
        let g_b = q.inverse() * g_w();
        let a_o = V3::new(2.0, -1.0, 0.5); // the body origin's acceleration (body frame)
        let w = V3::new(0.3, -0.5, 1.0);
        let spec_b = a_o - g_b; // what the accelerometer at the origin reads
        for f in [V3::zeros(), V3::new(0.0, 1.0, -4.0)] {
            let accel_cog = a_o + w.cross(&w.cross(&c.cog_b));
            let m = ft_ideal(&arm, &c, &g_b, &accel_cog, &f) + bias;
            let (z, _) = comp.compensate(&m, &spec_b, &w);
            let expect = ft_ideal(&arm, &c, &V3::zeros(), &V3::zeros(), &f);
            assert!((z - expect).norm() < 1e-9, "{z:?} vs {expect:?}");
            // Without the compensation the arm's reaction to the motion would be in it.
            let raw = m - bias - expect;
            assert!(raw.fixed_rows::<3>(0).norm() > 0.5 * arm.mass_kg() * a_o.norm(), "{raw:?}");
        }
        // An angular acceleration is what it leaves out: the residual force is m_a α × c_a.
        let alpha = V3::new(0.0, 0.0, 3.0);
        let accel_cog = a_o + alpha.cross(&c.cog_b) + w.cross(&w.cross(&c.cog_b));
        let (z, _) = comp.compensate(&(ft_ideal(&arm, &c, &g_b, &accel_cog, &V3::zeros()) + bias), &spec_b, &w);
        let left = -alpha.cross(&c.cog_b) * arm.mass_kg();
        assert!((z.fixed_rows::<3>(0) - left).norm() < 1e-9, "{z:?} vs {left:?}");
    }
}
