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
//!   leaving it out let the legs' ground reaction be booked as 25 N of f_i;
//! - the bias's drift (strain gauges warm and cool over minutes), re-tared out of contact:
//!   while the controller flies free (no force commanded, none felt), every window of
//!   `retare_samples` readings re-tares the bias to the window's mean, unless the mean moved
//!   more than drift can between windows ([`RETARE_MAX_STEP_N`], [`RETARE_MAX_STEP_NM`]) or
//!   the readings scattered like a touch ([`RETARE_MAX_SPREAD_N`]): such a window is refused
//!   and counted, and the bias stays.

use omav_models::math::V3;
use omav_models::Wrench;

/// A re-tare window whose mean force is farther than this from the bias is refused (N): the
/// drift model (0.013 N/√s) moves the bias 1 N in about 100 minutes, so a larger step between
/// windows is something touching the tool, not drift.
pub const RETARE_MAX_STEP_N: f64 = 1.0;
/// The same for the torque (N m): 0.05 N m is 2 N at the stick's 2.5 cm tool radius.
pub const RETARE_MAX_STEP_NM: f64 = 0.05;
/// A window whose force readings scatter more than this (standard deviation on any axis, N)
/// is refused: free flight shows the sensor's 0.1 N noise and the compensation's residual; a
/// scraping or bouncing tool shows more.
pub const RETARE_MAX_SPREAD_N: f64 = 0.5;

/// What the re-tare did (counts since start-up).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RetareStats {
    /// Windows whose mean became the bias.
    pub done: u64,
    /// Windows refused (a step or a spread beyond the bounds).
    pub refused: u64,
}

#[derive(Debug, Clone)]
pub struct FtCompensator {
    arm_mass_kg: f64,
    arm_cog_b: V3,
    ft_pos_b: V3,
    tare_samples: u32,
    n: u32,
    sum: Wrench,
    pub bias: Option<Wrench>,
    /// Re-tare window (readings; 0 = off), and the current window's sums.
    retare_samples: u32,
    window: RetareWindow,
    pub retare: RetareStats,
    /// Time since the bias was last set (the tare's end or a re-tare), s: how far it may
    /// have drifted since.
    since_tare_s: f64,
}

/// The sums of a re-tare window's readings.
#[derive(Debug, Clone, Default)]
struct RetareWindow {
    n: u32,
    sum: Wrench,
    sum_sq: V3,
}

impl FtCompensator {
    /// `retare_samples`: the re-tare window out of contact (readings), 0 for none.
    pub fn new(arm_mass_kg: f64, arm_cog_b: V3, ft_pos_b: V3, tare_samples: u32, retare_samples: u32) -> Self {
        Self {
            arm_mass_kg,
            arm_cog_b,
            ft_pos_b,
            tare_samples: tare_samples.max(1),
            n: 0,
            sum: Wrench::zeros(),
            bias: None,
            retare_samples,
            window: RetareWindow::default(),
            retare: RetareStats::default(),
            since_tare_s: 0.0,
        }
    }

    /// Feeds the re-tare with a reading (arm removed, bias in) taken while the controller
    /// flies free of contact; `free` false ends the window unused (contact may come).
    fn feed_retare(&mut self, z: &Wrench, free: bool) {
        let Some(b) = self.bias else { return };
        if !free || self.retare_samples == 0 {
            self.window = RetareWindow::default();
            return;
        }
        let w = &mut self.window;
        w.n += 1;
        w.sum += z;
        w.sum_sq += V3::new(z[0] * z[0], z[1] * z[1], z[2] * z[2]);
        if w.n < self.retare_samples {
            return;
        }
        let n = w.n as f64;
        let mean = w.sum / n;
        let mf = V3::new(mean[0], mean[1], mean[2]);
        let var = w.sum_sq / n - mf.component_mul(&mf);
        let spread = var.map(|v| v.max(0.0).sqrt()).max();
        let d = mean - b;
        let step_f = V3::new(d[0], d[1], d[2]).norm();
        let step_t = V3::new(d[3], d[4], d[5]).norm();
        if step_f <= RETARE_MAX_STEP_N && step_t <= RETARE_MAX_STEP_NM && spread <= RETARE_MAX_SPREAD_N {
            self.bias = Some(mean);
            self.retare.done += 1;
            self.since_tare_s = 0.0;
        } else {
            self.retare.refused += 1;
        }
        self.window = RetareWindow::default();
    }

    /// Time since the bias was last set, by the tare or a re-tare (s; 0 while taring).
    pub fn since_tare_s(&self) -> f64 {
        self.since_tare_s
    }

    /// The arm's mass beyond the sensor (kg), which the compensation multiplies the
    /// accelerometer's reading by.
    pub fn arm_mass_kg(&self) -> f64 {
        self.arm_mass_kg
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

    /// Feeds one reading, `dt_s` after the previous one; returns it fully compensated, and
    /// whether it went into the tare. During the tare the bias is the mean of the readings so
    /// far, this one included. `free`: the controller flies free of contact now (the
    /// re-tare's condition).
    pub fn compensate(&mut self, ft: &Wrench, spec_b: &V3, w_b: &V3, free: bool, dt_s: f64) -> (Wrench, bool) {
        let z = self.without_arm(ft, spec_b, w_b);
        match self.bias {
            Some(b) => {
                // Compensated with the bias before this reading's window closes: a window's
                // mean applies from the next reading on.
                let out = z - b;
                self.since_tare_s += dt_s;
                self.feed_retare(&z, free);
                (out, false)
            }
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

    /// The Rokubi's sample period (s).
    const DT: f64 = 1.0 / 400.0;

    /// The delta arm at home, a sensor bias, and a compensator that tares over `tare` samples.
    fn fixture(tare: u32) -> (Arm, omav_models::arm::ArmConfig, Wrench, FtCompensator) {
        let arm = Arm::new(&ArmParams::default_delta());
        let c = arm.home();
        let comp = FtCompensator::new(arm.mass_kg(), c.cog_b, arm.ft_pos_b, tare, 0);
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
            let (z, taring) = comp.compensate(&m, &(-g_b), &V3::zeros(), false, DT);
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
            let (z, taring) = comp.compensate(&m, &(-g_b), &V3::zeros(), false, DT);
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
        comp.compensate(&(ft_ideal(&arm, &c, &g0, &V3::zeros(), &V3::zeros()) + bias), &(-g0), &V3::zeros(), false, DT);
        let q = Quat::from_euler_angles(0.2, -0.3, 1.1);
        let g_b = q.inverse() * g_w();
        let a_o = V3::new(2.0, -1.0, 0.5); // the body origin's acceleration (body frame)
        let w = V3::new(0.3, -0.5, 1.0);
        let spec_b = a_o - g_b; // what the accelerometer at the origin reads
        for f in [V3::zeros(), V3::new(0.0, 1.0, -4.0)] {
            let accel_cog = a_o + w.cross(&w.cross(&c.cog_b));
            let m = ft_ideal(&arm, &c, &g_b, &accel_cog, &f) + bias;
            let (z, _) = comp.compensate(&m, &spec_b, &w, false, DT);
            let expect = ft_ideal(&arm, &c, &V3::zeros(), &V3::zeros(), &f);
            assert!((z - expect).norm() < 1e-9, "{z:?} vs {expect:?}");
            // Without the compensation the arm's reaction to the motion would be in it.
            let raw = m - bias - expect;
            assert!(raw.fixed_rows::<3>(0).norm() > 0.5 * arm.mass_kg() * a_o.norm(), "{raw:?}");
        }
        // An angular acceleration is what it leaves out: the residual force is m_a α × c_a.
        let alpha = V3::new(0.0, 0.0, 3.0);
        let accel_cog = a_o + alpha.cross(&c.cog_b) + w.cross(&w.cross(&c.cog_b));
        let (z, _) = comp.compensate(&(ft_ideal(&arm, &c, &g_b, &accel_cog, &V3::zeros()) + bias), &spec_b, &w, false, DT);
        let left = -alpha.cross(&c.cog_b) * arm.mass_kg();
        assert!((z.fixed_rows::<3>(0) - left).norm() < 1e-9, "{z:?} vs {left:?}");
    }

    /// Out of contact the drifting bias is re-tared window by window; in contact, or when a
    /// window steps or scatters like a touch, the bias stays (and the refusal is counted).
    #[test]
    fn out_of_contact_the_drift_is_retared_and_a_touch_is_not() {
        let arm = Arm::new(&ArmParams::default_delta());
        let c = arm.home();
        let mut comp = FtCompensator::new(arm.mass_kg(), c.cog_b, arm.ft_pos_b, 1, 100);
        let g_b = g_w();
        let rest = |bias: &Wrench, f: &V3| ft_ideal(&arm, &c, &g_b, &V3::zeros(), f) + bias;
        let b0 = Wrench::new(0.4, -0.2, 1.0, 0.01, 0.02, -0.03);
        comp.compensate(&rest(&b0, &V3::zeros()), &(-g_b), &V3::zeros(), false, DT);
        assert_eq!(comp.since_tare_s(), 0.0, "the tare's last reading sets the bias");
        // The bias drifts by 0.2 N on x: in free flight, one window takes it up.
        let b1 = b0 + Wrench::new(0.2, 0.0, 0.0, 0.0, 0.0, 0.0);
        for _ in 0..99 {
            comp.compensate(&rest(&b1, &V3::zeros()), &(-g_b), &V3::zeros(), true, DT);
        }
        assert!((comp.since_tare_s() - 99.0 * DT).abs() < 1e-12, "the bias's age grows by each reading's dt: {}", comp.since_tare_s());
        comp.compensate(&rest(&b1, &V3::zeros()), &(-g_b), &V3::zeros(), true, DT);
        assert_eq!(comp.retare, RetareStats { done: 1, refused: 0 });
        assert_eq!(comp.since_tare_s(), 0.0, "a re-tare sets the bias anew");
        let (z, _) = comp.compensate(&rest(&b1, &V3::zeros()), &(-g_b), &V3::zeros(), true, DT);
        assert!(z.norm() < 1e-9, "re-tared: {z:?}");
        // In contact (not free) a push is never taken for bias, however long.
        for _ in 0..500 {
            comp.compensate(&rest(&b1, &V3::new(0.0, 0.0, 3.0)), &(-g_b), &V3::zeros(), false, DT);
        }
        assert_eq!(comp.retare.done, 1);
        // Free, but something pushes the tool by 3 N: refused. A scatter like a bouncing
        // tool (±1 N alternating): refused. The bias is still the drifted one.
        for _ in 0..100 {
            comp.compensate(&rest(&b1, &V3::new(0.0, 0.0, 3.0)), &(-g_b), &V3::zeros(), true, DT);
        }
        for k in 0..100 {
            let f = V3::new(0.0, 0.0, if k % 2 == 0 { 1.0 } else { -1.0 });
            comp.compensate(&rest(&b1, &f), &(-g_b), &V3::zeros(), true, DT);
        }
        assert_eq!(comp.retare, RetareStats { done: 1, refused: 2 });
        assert!((comp.bias.unwrap() - b1).norm() < 1e-9);
        assert!((comp.since_tare_s() - 701.0 * DT).abs() < 1e-9, "a refused window leaves the bias as old as it was: {}", comp.since_tare_s());
    }
}
