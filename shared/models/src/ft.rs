//! The FT sensor model (eq. 15–17): what the sensor between body and arm reads.
//!
//! Newton on the arm (the mass beyond the sensor) gives the force the arm puts on the sensor:
//!   f_m = m_a (g_B − a_a,B) + f_i,B,
//!   τ_m = (c_a − p_FT) × m_a (g_B − a_a,B) + (r_E − p_FT) × f_i,B,
//! with g_B gravity in the body frame, a_a,B the inertial acceleration of the arm's COG
//! expressed in the body frame, c_a the arm COG, r_E the tool tip and f_i,B the contact force
//! on the tool (the force on the vehicle, DESIGN.md's sign). At rest this is eq. 16 without
//! noise: w_a (eq. 14, about the sensor) + w_i,FT (eq. 17). The reading adds the run's
//! constant bias, white noise, and clips each channel at the sensor's range.

use crate::arm::{Arm, ArmConfig};
use crate::math::V3;
use crate::params::FtParams;
use crate::vehicle::Wrench;

/// The wrench the sensor would read without bias, noise or saturation (sensor axes = body).
pub fn ft_ideal(arm: &Arm, c: &ArmConfig, g_b: &V3, accel_cog_b: &V3, contact_force_b: &V3) -> Wrench {
    let fa = (g_b - accel_cog_b) * arm.mass_kg();
    let f = fa + contact_force_b;
    let t = (c.cog_b - arm.ft_pos_b).cross(&fa) + arm.tip_lever_b(c).cross(contact_force_b);
    Wrench::new(f.x, f.y, f.z, t.x, t.y, t.z)
}

/// Adds bias and noise (both given) and clips at the range. Returns the reading and whether
/// any channel saturated.
pub fn ft_measure(ideal: &Wrench, bias: &Wrench, noise: &Wrench, p: &FtParams) -> (Wrench, bool) {
    let mut w = ideal + bias + noise;
    let mut sat = false;
    for i in 0..6 {
        let r = if i < 3 { p.force_range_n } else { p.torque_range_nm };
        if w[i].abs() > r {
            w[i] = w[i].clamp(-r, r);
            sat = true;
        }
    }
    (w, sat)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::{g_w, Quat};
    use crate::params::{ArmParams, SensorParams};

    #[test]
    fn static_arm_in_several_attitudes_reads_w_a_plus_bias() {
        let p = SensorParams::default().ft;
        for ap in [ArmParams::default_stick(), ArmParams::default_delta()] {
            let arm = Arm::new(&ap);
            let c = arm.home();
            let bias = Wrench::new(0.5, -0.3, 1.2, 0.02, -0.01, 0.03);
            for (ax, ang) in [(V3::x_axis(), 0.0), (V3::x_axis(), 0.7), (V3::y_axis(), -1.2), (V3::z_axis(), 2.0)] {
                let q = Quat::from_axis_angle(&ax, ang);
                let g_b = q.inverse() * g_w();
                let ideal = ft_ideal(&arm, &c, &g_b, &V3::zeros(), &V3::zeros());
                let (m, sat) = ft_measure(&ideal, &bias, &Wrench::zeros(), &p);
                assert!(!sat);
                let wa = arm.gravity_wrench(&c, &g_b, &arm.ft_pos_b);
                assert!((m - (wa + bias)).norm() < 1e-12);
                assert!((m.fixed_rows::<3>(0) - bias.fixed_rows::<3>(0)).norm() - arm.mass_kg() * 9.81 < 1e-9);
            }
        }
    }

    #[test]
    fn contact_force_reads_as_force_and_lever_torque() {
        let arm = Arm::new(&ArmParams::default_stick());
        let c = arm.home();
        let f = V3::new(-5.0, 0.0, 0.0); // wall pushes the tip back along −x
        let w = ft_ideal(&arm, &c, &V3::zeros(), &V3::zeros(), &f);
        assert!((w.fixed_rows::<3>(0) - f).norm() < 1e-15);
        assert!(w.fixed_rows::<3>(3).norm() < 1e-15); // along the stick: no lever
        let f = V3::new(0.0, 0.0, 3.0);
        let w = ft_ideal(&arm, &c, &V3::zeros(), &V3::zeros(), &f);
        assert!((w[4] - (-0.395 * 3.0)).abs() < 1e-12);
    }

    #[test]
    fn free_fall_reads_nothing() {
        // In free fall the arm's COG accelerates with gravity: the sensor reads zero.
        let arm = Arm::new(&ArmParams::default_delta());
        let c = arm.home();
        let g_b = V3::new(0.0, 0.0, -9.81);
        let w = ft_ideal(&arm, &c, &g_b, &g_b, &V3::zeros());
        assert!(w.norm() < 1e-15);
    }

    #[test]
    fn saturation_clips_and_reports() {
        let p = SensorParams::default().ft;
        let ideal = Wrench::new(500.0, 0.0, 0.0, 0.0, -20.0, 0.0);
        let (m, sat) = ft_measure(&ideal, &Wrench::zeros(), &Wrench::zeros(), &p);
        assert!(sat);
        assert_eq!(m[0], p.force_range_n);
        assert_eq!(m[4], -p.torque_range_nm);
    }
}
