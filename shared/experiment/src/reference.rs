//! The reference from a scenario's waypoints: minimum-jerk position profiles and attitude
//! interpolation on SO(3) (about the fixed axis between consecutive waypoints), sampled with
//! analytic velocity, acceleration and body rate. Held at the last waypoint afterwards.
//! (The trajectory crate's min-snap planner replaces this for interaction tasks.)

use crate::scenario::{Waypoint, MAX_WAYPOINTS};
use omav_control::MotionReference;
use omav_models::math::{Quat, V3};

#[derive(Debug, Clone)]
pub struct WaypointReference {
    force: [f64; MAX_WAYPOINTS],
    workpiece: [Option<usize>; MAX_WAYPOINTS],
    t: [f64; MAX_WAYPOINTS],
    p: [V3; MAX_WAYPOINTS],
    q: [Quat; MAX_WAYPOINTS],
    n: usize,
}

fn rpy(r: &[f64; 3]) -> Quat {
    Quat::from_euler_angles(r[0].to_radians(), r[1].to_radians(), r[2].to_radians())
}

impl WaypointReference {
    /// `wps` is checked by the scenario: 1..=MAX_WAYPOINTS, increasing times.
    pub fn new(wps: &[Waypoint]) -> Self {
        let mut s = Self { force: [0.0; MAX_WAYPOINTS], workpiece: [None; MAX_WAYPOINTS], t: [0.0; MAX_WAYPOINTS], p: [V3::zeros(); MAX_WAYPOINTS], q: [Quat::identity(); MAX_WAYPOINTS], n: wps.len() };
        for (i, w) in wps.iter().enumerate() {
            s.t[i] = w.time_s;
            s.p[i] = V3::new(w.position_w_m[0], w.position_w_m[1], w.position_w_m[2]);
            s.q[i] = rpy(&w.rpy_deg);
            s.force[i] = w.force_n;
            s.workpiece[i] = w.workpiece;
        }
        s
    }

    /// The push magnitude (N) and its workpiece at time t: the force ramps between waypoints
    /// on the same minimum-jerk profile as the position; the workpiece is the segment end's
    /// (or start's) one.
    pub fn force(&self, t: f64) -> (f64, Option<usize>) {
        let n = self.n;
        if t <= self.t[0] {
            return (self.force[0], self.workpiece[0]);
        }
        if t >= self.t[n - 1] {
            return (self.force[n - 1], self.workpiece[n - 1]);
        }
        let i = (0..n - 1).find(|&i| t < self.t[i + 1]).unwrap_or(n - 2);
        let u = (t - self.t[i]) / (self.t[i + 1] - self.t[i]);
        let s = u * u * u * (10.0 - 15.0 * u + 6.0 * u * u);
        (self.force[i] + (self.force[i + 1] - self.force[i]) * s, self.workpiece[i + 1].or(self.workpiece[i]))
    }

    pub fn sample(&self, t: f64) -> MotionReference {
        let n = self.n;
        let hold = |i: usize| MotionReference {
            position_w: self.p[i],
            q_wr: self.q[i],
            velocity_w: V3::zeros(),
            omega_r: V3::zeros(),
            accel_w: V3::zeros(),
        };
        if t <= self.t[0] {
            return hold(0);
        }
        if t >= self.t[n - 1] {
            return hold(n - 1);
        }
        let i = (0..n - 1).find(|&i| t < self.t[i + 1]).unwrap_or(n - 2);
        let dur = self.t[i + 1] - self.t[i];
        let u = (t - self.t[i]) / dur;
        // Minimum jerk: s = 10u³ − 15u⁴ + 6u⁵, rest to rest.
        let s = u * u * u * (10.0 - 15.0 * u + 6.0 * u * u);
        let ds = 30.0 * u * u * (1.0 - u) * (1.0 - u) / dur;
        let dds = 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u) / (dur * dur);
        let dp = self.p[i + 1] - self.p[i];
        let rel = self.q[i].inverse() * self.q[i + 1];
        let rv = rel.scaled_axis();
        MotionReference {
            position_w: self.p[i] + dp * s,
            q_wr: self.q[i] * Quat::from_scaled_axis(rv * s),
            velocity_w: dp * ds,
            // A rotation about a fixed axis of the waypoint frame: the same axis in the
            // reference frame.
            omega_r: rv * ds,
            accel_w: dp * dds,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wp(t: f64, p: [f64; 3], yaw: f64) -> Waypoint {
        Waypoint { time_s: t, position_w_m: p, rpy_deg: [0.0, 0.0, yaw], force_n: 0.0, workpiece: None }
    }

    #[test]
    fn min_jerk_hits_waypoints_with_rest_and_matching_derivatives() {
        let r = WaypointReference::new(&[wp(0.0, [0.0, 0.0, 0.2], 0.0), wp(4.0, [1.0, 0.0, 1.0], 90.0), wp(10.0, [1.0, 0.0, 1.0], 90.0)]);
        let a = r.sample(4.0);
        assert!((a.position_w - V3::new(1.0, 0.0, 1.0)).norm() < 1e-12);
        assert!(a.velocity_w.norm() < 1e-12);
        // Mid-segment: half way, peak speed 1.875 Δp / T.
        let m = r.sample(2.0);
        assert!((m.position_w.z - 0.6).abs() < 1e-12);
        assert!((m.velocity_w.z - 1.875 * 0.8 / 4.0).abs() < 1e-12);
        // Velocity is the derivative of position, acceleration of velocity, ω of attitude.
        let h = 1e-5;
        for t in [0.7, 1.9, 3.3] {
            let (a, b, c) = (r.sample(t - h), r.sample(t), r.sample(t + h));
            assert!(((c.position_w - a.position_w) / (2.0 * h) - b.velocity_w).norm() < 1e-8);
            assert!(((c.velocity_w - a.velocity_w) / (2.0 * h) - b.accel_w).norm() < 1e-6);
            let w = (b.q_wr.inverse() * c.q_wr).scaled_axis() / h;
            assert!((w - b.omega_r).norm() < 1e-4, "{w:?} {:?}", b.omega_r);
        }
        assert!((r.sample(20.0).q_wr.angle_to(&Quat::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2))).abs() < 1e-12);
    }
}
