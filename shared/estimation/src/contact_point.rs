//! Where the tool touches (issue 18 §1, beyond the paper, whose outlook names it): from the
//! compensated FT wrench (eq. 15–17: force f and torque τ about the sensor, body axes), the
//! force's line of action r(λ) = f × τ / |f|² + λ f (relative to the sensor), and where it
//! meets the tool, modelled as the segment from the sensor to the tip r_E.
//!
//! A line that passes within [`OFF_TIP_M`] of the tip is a contact at the tip (along the tool
//! a force can act only at its end; across it the tip is the likeliest point the measurement
//! allows). Otherwise the contact is the segment's point nearest the line, and flagged. The wrench is averaged over [`WINDOW`] samples first:
//! a single sample's force direction, levered over the tool's half metre, scatters the point
//! by centimetres (σ_f / |f| · |r_E − p_FT|: 1.7 cm at 3 N).
//!
//! A contact is flagged off the tip when its line misses the tip by more than [`OFF_TIP_M`]
//! for [`OFF_TIP_S`] with at least [`MIN_FORCE_N`] of force: a side of the tool, or something
//! that is not the tool at all (then the line passes far from the segment too, `off_line_m`).

use omav_models::math::V3;
use omav_models::Wrench;

/// Below this force the line of action is noise (N).
pub const MIN_FORCE_N: f64 = 1.0;
/// Samples the wrench is averaged over (20 ms of the 1 kHz sensor).
pub const WINDOW: usize = 20;
/// A line of action that misses the tip by more than this is a contact off the tip (m): the
/// resolution of the off-tip flag, set above what the paper's experiments show at the tip
/// (3 cm flagged the disturbed L-slide 1.2 times a run, 4 cm never; omav montecarlo, 10
/// seeds each).
pub const OFF_TIP_M: f64 = 0.04;
/// ... once it has stayed off this long (s): the flag comes within 50 ms of the contact,
/// the window's 20 ms included.
pub const OFF_TIP_S: f64 = 0.02;
/// The sensor's bias uncertainty (its drift since the last tare) widens the tip's tolerance
/// by this many of its standard deviations: a force bias δf tilts the line of action by
/// δf / |f|, which the tool's length levers into a miss at the tip (0.1 N at 1 N: 4 cm over
/// the stick's 40 cm), and that is the sensor, not a contact off the tip.
pub const BIAS_SIGMAS: f64 = 3.0;

/// One estimate of the contact point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactPoint {
    /// The point on the tool, body frame (m).
    pub point_b: V3,
    /// Its standard deviation from the sensor's noise (m), one number for the three axes.
    pub sigma_m: f64,
    /// How far the line of action passes from the point (m): near zero for a contact on the
    /// tool.
    pub off_line_m: f64,
    /// How far from the tip a line may pass and still be the tip's (m): [`OFF_TIP_M`] and
    /// the sensor's bias uncertainty ([`BIAS_SIGMAS`]).
    pub tip_tolerance_m: f64,
}

/// The contact point of one averaged wrench. `ft_pos_b`, `tip_b`: the sensor and the tool tip
/// (body); `force_sigma_n`, `torque_sigma_nm`: one sample's noise; `bias_sigma`: the standard
/// deviation of the compensated wrench's bias now (N, N m; its drift since the last tare).
pub fn locate(w: &Wrench, ft_pos_b: &V3, tip_b: &V3, force_sigma_n: f64, torque_sigma_nm: f64, samples: usize, bias_sigma: (f64, f64)) -> Option<ContactPoint> {
    let f = V3::new(w[0], w[1], w[2]);
    let tau = V3::new(w[3], w[4], w[5]);
    let fn_ = f.norm();
    if !(fn_ >= MIN_FORCE_N) || !tau.iter().all(|t| t.is_finite()) {
        return None;
    }
    let u = f / fn_;
    // The line's point nearest the sensor, and the tool's segment, both from the sensor.
    let r0 = f.cross(&tau) / (fn_ * fn_);
    let d = tip_b - ft_pos_b;
    let len = d.norm();
    if len < 1e-6 {
        return None;
    }
    let a = d / len;
    let sin_t = u.cross(&a).norm();
    // The distance of a point (from the sensor) to the line.
    let to_line = |p: &V3| -> f64 {
        let q = p - r0;
        (q - u * q.dot(&u)).norm()
    };
    let at_tip = to_line(&d);
    let tol = OFF_TIP_M + BIAS_SIGMAS * (bias_sigma.0 * len + bias_sigma.1) / fn_;
    let (p, off_line) = if at_tip <= tol {
        // The line passes by the tip: the contact is there. Along the tool (a push on its
        // end) this is the only point where the force can act; across it, the tip is the
        // likeliest point the measurement allows (the compensation's error, the arm's mass
        // and inertia, moves the line: with the delta arm, the disturbed L-slide's lines
        // missed the tip by more than 3 cm for 20 ms 1.2 times a run, never by 4 cm).
        (d, at_tip)
    } else {
        // Else the tool's point nearest the line: μ minimising |r0 + λu − μa| over λ too
        // (the two lines' common normal), clamped to the tool.
        let (b, d0, e0) = (u.dot(&a), u.dot(&r0), a.dot(&r0));
        let den = 1.0 - b * b;
        let mu = if den > 1e-12 { ((e0 - b * d0) / den).clamp(0.0, len) } else { len };
        let p = a * mu;
        (p, to_line(&p))
    };
    // Noise: the torque's σ / |f| across the line, the force direction's σ / |f| levered
    // over the tool, both / sin θ along the tool (the line meets it at θ), averaged over the
    // window; at most the tool's length.
    let across = (torque_sigma_nm.powi(2) + (force_sigma_n * len).powi(2)).sqrt() / fn_ / (samples.max(1) as f64).sqrt();
    let sigma = if (p - d).norm() < 1e-12 { across } else { (across / sin_t.max(1e-3)).min(len) };
    Some(ContactPoint { point_b: ft_pos_b + p, sigma_m: sigma, off_line_m: off_line, tip_tolerance_m: tol })
}

/// The running estimate: the wrench's window, the newest point and the off-tip flag.
#[derive(Debug, Clone)]
pub struct ContactLocator {
    window: [Wrench; WINDOW],
    n: usize,
    next: usize,
    sum: Wrench,
    off_s: f64,
    /// The newest estimate (None below [`MIN_FORCE_N`]).
    pub point: Option<ContactPoint>,
    /// A contact off the tip, debounced.
    pub off_tip: bool,
    /// Contacts flagged off the tip so far (rising edges).
    pub off_tip_count: u64,
}

impl Default for ContactLocator {
    fn default() -> Self {
        Self { window: [Wrench::zeros(); WINDOW], n: 0, next: 0, sum: Wrench::zeros(), off_s: 0.0, point: None, off_tip: false, off_tip_count: 0 }
    }
}

impl ContactLocator {
    /// Feeds one compensated sample (`dt` since the last); `bias_sigma` as for [`locate`].
    #[allow(clippy::too_many_arguments)]
    pub fn feed(&mut self, w: &Wrench, dt: f64, ft_pos_b: &V3, tip_b: &V3, force_sigma_n: f64, torque_sigma_nm: f64, bias_sigma: (f64, f64)) {
        if !w.iter().all(|x| x.is_finite()) {
            return;
        }
        // A running sum, recomputed each time the window wraps so its rounding cannot drift.
        self.sum += w - self.window[self.next];
        self.window[self.next] = *w;
        self.next = (self.next + 1) % WINDOW;
        if self.next == 0 {
            self.sum = self.window.iter().fold(Wrench::zeros(), |s, x| s + x);
        }
        self.n = (self.n + 1).min(WINDOW);
        let mean = self.sum / self.n as f64;
        self.point = locate(&mean, ft_pos_b, tip_b, force_sigma_n, torque_sigma_nm, self.n, bias_sigma);
        // Off the tip: the line of action passes farther than the tip's tolerance from it.
        let off = self.point.is_some_and(|p| (p.point_b - tip_b).norm() > 1e-9 || p.off_line_m > p.tip_tolerance_m);
        self.off_s = if off { self.off_s + dt } else { 0.0 };
        let flag = self.off_s >= OFF_TIP_S;
        self.off_tip_count += (flag && !self.off_tip) as u64;
        self.off_tip = flag;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The stick arm's geometry: sensor 16 cm ahead of the body, tip at 55 cm.
    fn stick() -> (V3, V3) {
        (V3::new(0.16, 0.0, 0.0), V3::new(0.555, 0.0, 0.0))
    }

    fn wrench_at(point_b: &V3, ft_pos_b: &V3, f: &V3) -> Wrench {
        let t = (point_b - ft_pos_b).cross(f);
        Wrench::new(f.x, f.y, f.z, t.x, t.y, t.z)
    }

    #[test]
    fn a_push_along_the_tool_is_at_its_tip_and_one_across_it_where_it_acts() {
        let (ft, tip) = stick();
        // Along the tool (a wall pushed with the stick): the tip, whatever the force.
        for f in [V3::new(-5.0, 0.0, 0.0), V3::new(-3.0, 0.1, -0.05)] {
            let c = locate(&wrench_at(&tip, &ft, &f), &ft, &tip, 0.1, 0.005, 1, (0.0, 0.0)).unwrap();
            assert!((c.point_b - tip).norm() < 1e-9, "{f:?}: {:?}", c.point_b);
        }
        // At the tip with friction (a slide: 17° off the axis) and on the tool's side.
        for (at, f) in [(tip, V3::new(-3.0, 0.9, 0.0)), (V3::new(0.4, 0.0, 0.0), V3::new(0.0, 0.0, 4.0)), (V3::new(0.3, 0.0, 0.0), V3::new(-1.0, 2.0, 1.0))] {
            let c = locate(&wrench_at(&at, &ft, &f), &ft, &tip, 0.1, 0.005, 1, (0.0, 0.0)).unwrap();
            assert!((c.point_b - at).norm() < 1e-9 && c.off_line_m < 1e-9, "at {at:?} with {f:?}: {c:?}");
        }
        // Nothing that touches the tool: the line passes 30 cm from it.
        let c = locate(&wrench_at(&V3::new(0.3, 0.3, 0.0), &ft, &V3::new(0.0, 0.0, 3.0)), &ft, &tip, 0.1, 0.005, 1, (0.0, 0.0)).unwrap();
        assert!((c.off_line_m - 0.3).abs() < 1e-9, "{c:?}");
        // Too small a force to tell: none.
        assert!(locate(&wrench_at(&tip, &ft, &V3::new(-0.5, 0.0, 0.0)), &ft, &tip, 0.1, 0.005, 1, (0.0, 0.0)).is_none());
        assert!(locate(&Wrench::new(f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0), &ft, &tip, 0.1, 0.005, 1, (0.0, 0.0)).is_none());
    }

    #[test]
    fn a_contact_on_the_side_is_flagged_after_its_debounce_and_counted_once() {
        let (ft, tip) = stick();
        let mut l = ContactLocator::default();
        let dt = 1e-3;
        let side = wrench_at(&V3::new(0.35, 0.0, 0.0), &ft, &V3::new(0.0, 0.0, 3.0));
        let mut flagged_at = None;
        for k in 0..100 {
            l.feed(&side, dt, &ft, &tip, 0.1, 0.005, (0.0, 0.0));
            if l.off_tip && flagged_at.is_none() {
                flagged_at = Some(k);
            }
        }
        let k = flagged_at.expect("a side contact is flagged");
        assert!((k as f64 + 1.0) * dt <= 0.05, "flagged after {k} ms");
        assert_eq!(l.off_tip_count, 1);
        // Back at the tip: the flag clears once the window has the tip's wrench.
        let at_tip = wrench_at(&tip, &ft, &V3::new(-3.0, 0.0, 0.0));
        for _ in 0..2 * WINDOW {
            l.feed(&at_tip, dt, &ft, &tip, 0.1, 0.005, (0.0, 0.0));
        }
        assert!(!l.off_tip && (l.point.unwrap().point_b - tip).norm() < 1e-9);
        assert_eq!(l.off_tip_count, 1);
    }

    /// A push along the tool at its tip, read through a sensor whose force bias has drifted
    /// 0.1 N sideways: at 1 N the line of action misses the tip by 4 cm. Knowing nothing of
    /// the drift the locator calls it a contact off the tip; told the bias's uncertainty
    /// (0.06 N, 20 s of 0.013 N/√s), it keeps the tip. A real side contact is still flagged.
    #[test]
    fn a_drifted_sensor_is_not_taken_for_a_contact_off_the_tip() {
        let (ft, tip) = stick();
        let biased = wrench_at(&tip, &ft, &V3::new(-1.0, 0.0, 0.0)) + Wrench::new(0.0, 0.105, 0.0, 0.0, 0.0, 0.0);
        let c = locate(&biased, &ft, &tip, 0.1, 0.005, WINDOW, (0.0, 0.0)).unwrap();
        assert!((c.point_b - tip).norm() > 0.01, "without the bias's uncertainty: off the tip");
        let drift = (0.013 * 20f64.sqrt(), 6.5e-4 * 20f64.sqrt());
        let c = locate(&biased, &ft, &tip, 0.1, 0.005, WINDOW, drift).unwrap();
        assert!((c.point_b - tip).norm() < 1e-9 && c.tip_tolerance_m > 0.04, "{c:?}");
        let side = wrench_at(&V3::new(0.35, 0.0, 0.0), &ft, &V3::new(0.0, 0.0, 3.0));
        let c = locate(&side, &ft, &tip, 0.1, 0.005, WINDOW, drift).unwrap();
        assert!((c.point_b - V3::new(0.35, 0.0, 0.0)).norm() < 0.01, "{c:?}");
    }
}
