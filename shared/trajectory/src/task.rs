//! The task file of paper §5.1: timed waypoints with the vehicle's pose, the force to push the
//! workpiece with and the delta arm's tool target, and the reference sampled from them.
//!
//! Position: minimum-snap polynomials ([`Poly1D`]) over each stretch of waypoints between two
//! stops. Every waypoint is a stop (rest: zero velocity through snap) unless it says
//! `pass_through = true`; then the stretch flows through it, continuous up to snap. A contact
//! hold is two stops at the same place, so a stretch never overshoots into a workpiece.
//! Attitude: on SO(3), about the fixed axis between consecutive waypoints, on the degree-9
//! rest-to-rest profile (so it is smooth to snap as well, and rests at every waypoint). Force
//! and tool target ramp on the same profile. Times come from the file, or, with
//! [`SegmentTimes::Optimised`], the pass-through waypoints of a stretch are re-timed by
//! [`crate::optimise_times`] (the stretch's stops keep the file's times; the pass-through
//! waypoints' `time_s` are where the search starts). Built once before the loop; sampling
//! allocates nothing.

use crate::{optimise_times, PlanError, Poly1D};
use nalgebra::{UnitQuaternion, Vector3};
use serde::Deserialize;

type V3 = Vector3<f64>;
type Quat = UnitQuaternion<f64>;

/// Waypoints a task may list (the reference's arrays are sized once from this).
pub const MAX_WAYPOINTS: usize = 64;

/// How the times of a stretch's pass-through waypoints are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SegmentTimes {
    /// As the task file gives them.
    #[default]
    File,
    /// Re-allocated for the least snap with the stretch's total time kept
    /// ([`crate::optimise_times`]).
    Optimised,
}

/// A waypoint as the task file gives it.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Waypoint {
    pub time_s: f64,
    pub position_w_m: [f64; 3],
    /// Roll, pitch, yaw (deg), applied as yaw · pitch · roll.
    pub rpy_deg: [f64; 3],
    /// Force the tool should push on the workpiece with, along −z_P (N); 0 = motion only.
    #[serde(default)]
    pub force_n: f64,
    /// Index of the workpiece (in `[[workpiece]]`) the force refers to; its pose is T_WP.
    #[serde(default)]
    pub workpiece: Option<usize>,
    /// The delta arm's tool-tip target in the body frame (m); absent = the previous
    /// waypoint's (the first: the arm's home). The stick has no joints and refuses it.
    #[serde(default)]
    pub tool_b_m: Option<[f64; 3]>,
    /// Flow through this waypoint instead of stopping at it (interior waypoints only).
    #[serde(default)]
    pub pass_through: bool,
}

/// One sample of the reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setpoint {
    pub position_w: V3,
    pub q_wr: Quat,
    pub velocity_w: V3,
    /// Angular velocity of the reference frame, in the reference frame.
    pub omega_r: V3,
    pub accel_w: V3,
    /// Push magnitude along −z_P (N) and the workpiece it refers to.
    pub push_n: f64,
    /// The push as a world vector (N): between waypoints on different workpieces it turns
    /// from one surface's −z_P to the other's, so a corner is passed without letting go.
    pub push_w: V3,
    pub workpiece: Option<usize>,
    /// Tool-tip target, body frame.
    pub tool_b: V3,
    /// Whether the tool target moves in this segment (the arm is working).
    pub tool_moving: bool,
    /// Index of the segment (the waypoint it left), for the phase logic and the logs.
    pub segment: usize,
}

/// A stretch of waypoints between two stops, planned per axis.
#[derive(Debug, Clone)]
struct Stretch {
    t0: f64,
    t1: f64,
    axes: [Poly1D; 3],
}

#[derive(Debug, Clone)]
pub struct TaskReference {
    t: [f64; MAX_WAYPOINTS],
    p: [V3; MAX_WAYPOINTS],
    q: [Quat; MAX_WAYPOINTS],
    force: [f64; MAX_WAYPOINTS],
    push: [V3; MAX_WAYPOINTS],
    workpiece: [Option<usize>; MAX_WAYPOINTS],
    tool: [V3; MAX_WAYPOINTS],
    n: usize,
    stretches: Vec<Stretch>,
}

fn rpy(r: &[f64; 3]) -> Quat {
    Quat::from_euler_angles(r[0].to_radians(), r[1].to_radians(), r[2].to_radians())
}

/// The degree-9 rest-to-rest profile s(u) = 126u⁵ − 420u⁶ + 540u⁷ − 315u⁸ + 70u⁹ and its first
/// two derivatives in u: zero velocity through snap at both ends, like a one-segment
/// minimum-snap move.
fn smooth9(u: f64) -> (f64, f64, f64) {
    let u = u.clamp(0.0, 1.0);
    let (u2, u3) = (u * u, u * u * u);
    let u4 = u2 * u2;
    let s = u4 * u * (126.0 + u * (-420.0 + u * (540.0 + u * (-315.0 + 70.0 * u))));
    let ds = u4 * (630.0 + u * (-2520.0 + u * (3780.0 + u * (-2520.0 + 630.0 * u))));
    let dds = u3 * (2520.0 + u * (-12600.0 + u * (22680.0 + u * (-17640.0 + 5040.0 * u))));
    (s, ds, dds)
}

impl TaskReference {
    /// Plans the reference. `wps` must have 1..=[`MAX_WAYPOINTS`] waypoints with increasing
    /// times (the scenario checks this and names the key); `home_tool_b` is the arm's home tip;
    /// `normals_w` the workpieces' outward normals z_P (world), by index.
    pub fn new(wps: &[Waypoint], home_tool_b: V3, normals_w: &[V3], times: SegmentTimes) -> Result<Self, PlanError> {
        let n = wps.len();
        if n == 0 || n > MAX_WAYPOINTS {
            return Err(PlanError::BadWaypoints(format!("{n} waypoints (1 to {MAX_WAYPOINTS})")));
        }
        let mut s = Self {
            t: [0.0; MAX_WAYPOINTS],
            p: [V3::zeros(); MAX_WAYPOINTS],
            q: [Quat::identity(); MAX_WAYPOINTS],
            force: [0.0; MAX_WAYPOINTS],
            push: [V3::zeros(); MAX_WAYPOINTS],
            workpiece: [None; MAX_WAYPOINTS],
            tool: [home_tool_b; MAX_WAYPOINTS],
            n,
            stretches: Vec::new(),
        };
        let mut tool = home_tool_b;
        for (i, w) in wps.iter().enumerate() {
            s.t[i] = w.time_s;
            s.p[i] = V3::from(w.position_w_m);
            s.q[i] = rpy(&w.rpy_deg);
            s.force[i] = w.force_n;
            s.workpiece[i] = w.workpiece;
            if let Some(j) = w.workpiece {
                let n = normals_w.get(j).ok_or_else(|| PlanError::BadWaypoints(format!("waypoint {i} names workpiece {j}, which does not exist")))?;
                s.push[i] = -n * w.force_n;
            }
            if let Some(tb) = w.tool_b_m {
                tool = V3::from(tb);
            }
            s.tool[i] = tool;
        }
        let mut start = 0;
        for i in 1..n {
            let stop = i == n - 1 || !wps[i].pass_through;
            if stop {
                let pos: [Vec<f64>; 3] = core::array::from_fn(|a| s.p[start..=i].iter().map(|p| p[a]).collect());
                if times == SegmentTimes::Optimised && i - start >= 2 {
                    let t = optimise_times(&s.t[start..=i], &[&pos[0], &pos[1], &pos[2]])?;
                    s.t[start..=i].copy_from_slice(&t);
                }
                let times: Vec<f64> = s.t[start..=i].to_vec();
                let axis = |a: usize| Poly1D::plan(&times, &pos[a]);
                s.stretches.push(Stretch { t0: s.t[start], t1: s.t[i], axes: [axis(0)?, axis(1)?, axis(2)?] });
                start = i;
            }
        }
        Ok(s)
    }

    /// The reference at time t; held at the first waypoint before it and the last after.
    pub fn sample(&self, t: f64) -> Setpoint {
        let n = self.n;
        let hold = |i: usize| Setpoint {
            position_w: self.p[i],
            q_wr: self.q[i],
            velocity_w: V3::zeros(),
            omega_r: V3::zeros(),
            accel_w: V3::zeros(),
            push_n: self.force[i],
            push_w: self.push[i],
            workpiece: self.workpiece[i],
            tool_b: self.tool[i],
            tool_moving: false,
            segment: i,
        };
        if n == 1 || t <= self.t[0] {
            return hold(0);
        }
        if t >= self.t[n - 1] {
            return hold(n - 1);
        }
        let i = (0..n - 1).find(|&i| t < self.t[i + 1]).unwrap_or(n - 2);
        let dur = self.t[i + 1] - self.t[i];
        let (s, ds, dds) = smooth9((t - self.t[i]) / dur);
        let (ds, _dds) = (ds / dur, dds / (dur * dur));
        let st = self.stretches.iter().find(|st| t >= st.t0 && t <= st.t1).unwrap_or(&self.stretches[self.stretches.len() - 1]);
        let pos = |d: usize| V3::new(st.axes[0].eval(t, d), st.axes[1].eval(t, d), st.axes[2].eval(t, d));
        let rv = (self.q[i].inverse() * self.q[i + 1]).scaled_axis();
        Setpoint {
            position_w: pos(0),
            q_wr: self.q[i] * Quat::from_scaled_axis(rv * s),
            velocity_w: pos(1),
            // A rotation about a fixed axis of the waypoint frame: the same axis in the
            // reference frame.
            omega_r: rv * ds,
            accel_w: pos(2),
            push_n: self.force[i] + (self.force[i + 1] - self.force[i]) * s,
            push_w: self.push[i] + (self.push[i + 1] - self.push[i]) * s,
            workpiece: self.workpiece[i + 1].or(self.workpiece[i]),
            tool_b: self.tool[i] + (self.tool[i + 1] - self.tool[i]) * s,
            tool_moving: self.tool[i] != self.tool[i + 1],
            segment: i,
        }
    }

    /// The waypoints' times as planned (the file's, or the optimised ones).
    pub fn times_s(&self) -> &[f64] {
        &self.t[..self.n]
    }

    /// The waypoints' times (for checks that sample every segment).
    pub fn span_s(&self) -> (f64, f64) {
        (self.t[0], self.t[self.n - 1])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wp(t: f64, p: [f64; 3], yaw: f64) -> Waypoint {
        Waypoint { time_s: t, position_w_m: p, rpy_deg: [0.0, 0.0, yaw], force_n: 0.0, workpiece: None, tool_b_m: None, pass_through: false }
    }

    #[test]
    fn profile_is_rest_to_rest_and_its_derivatives_agree() {
        let (s0, d0, a0) = smooth9(0.0);
        let (s1, d1, a1) = smooth9(1.0);
        assert!(s0.abs() < 1e-15 && d0.abs() < 1e-15 && a0.abs() < 1e-15);
        assert!((s1 - 1.0).abs() < 1e-12 && d1.abs() < 1e-9 && a1.abs() < 1e-9);
        let h = 1e-6;
        for u in [0.1, 0.37, 0.5, 0.81] {
            let (sa, da, _) = smooth9(u - h);
            let (_, d, a) = smooth9(u);
            let (sb, db, _) = smooth9(u + h);
            assert!(((sb - sa) / (2.0 * h) - d).abs() < 1e-6);
            assert!(((db - da) / (2.0 * h) - a).abs() < 1e-5);
        }
        assert!((smooth9(0.5).0 - 0.5).abs() < 1e-12);
    }

    #[test]
    fn stops_rest_and_the_samples_are_consistent() {
        let r = TaskReference::new(&[wp(0.0, [0.0, 0.0, 0.2], 0.0), wp(4.0, [1.0, 0.0, 1.0], 90.0), wp(10.0, [1.0, 0.0, 1.0], 90.0)], V3::zeros(), &[], SegmentTimes::File).unwrap();
        let a = r.sample(4.0);
        assert!((a.position_w - V3::new(1.0, 0.0, 1.0)).norm() < 1e-9);
        assert!(a.velocity_w.norm() < 1e-9);
        // The hold segment does not move (a contact hold never overshoots).
        for t in [4.5, 6.0, 9.9] {
            assert!((r.sample(t).position_w - V3::new(1.0, 0.0, 1.0)).norm() < 1e-9);
        }
        let h = 1e-5;
        for t in [0.7, 1.9, 3.3] {
            let (a, b, c) = (r.sample(t - h), r.sample(t), r.sample(t + h));
            assert!(((c.position_w - a.position_w) / (2.0 * h) - b.velocity_w).norm() < 1e-7);
            assert!(((c.velocity_w - a.velocity_w) / (2.0 * h) - b.accel_w).norm() < 1e-5);
            let w = (b.q_wr.inverse() * c.q_wr).scaled_axis() / h;
            assert!((w - b.omega_r).norm() < 1e-4, "{w:?} {:?}", b.omega_r);
        }
        assert!(r.sample(20.0).q_wr.angle_to(&Quat::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2)).abs() < 1e-12);
    }

    #[test]
    fn pass_through_flows_with_continuous_snap_and_force_and_tool_ramp() {
        let mut w1 = wp(2.0, [1.0, 1.0, 1.0], 0.0);
        w1.pass_through = true;
        w1.force_n = 4.0;
        w1.workpiece = Some(0);
        w1.tool_b_m = Some([0.0, 0.0, -0.5]);
        let r = TaskReference::new(&[wp(0.0, [0.0, 0.0, 1.0], 0.0), w1, wp(4.0, [2.0, 0.0, 1.0], 0.0)], V3::new(0.0, 0.0, -0.3), &[V3::z()], SegmentTimes::File).unwrap();
        // It does not stop at the interior waypoint, and passes through it.
        let m = r.sample(2.0);
        assert!((m.position_w - V3::new(1.0, 1.0, 1.0)).norm() < 1e-9);
        assert!(m.velocity_w.norm() > 0.1, "{:?}", m.velocity_w);
        // Snap is continuous across it (one stretch, the planner's continuity constraints).
        let st = &r.stretches[0];
        assert_eq!(r.stretches.len(), 1);
        for d in 1..=4 {
            let (a, b) = (st.axes[0].eval_segment(0, 2.0, d), st.axes[0].eval_segment(1, 0.0, d));
            assert!((a - b).abs() < 1e-6 * (1.0 + a.abs()), "derivative {d}: {a} vs {b}");
        }
        assert!((r.sample(1.0).push_n - 2.0).abs() < 1e-12);
        assert!((r.sample(1.0).push_w - V3::new(0.0, 0.0, -2.0)).norm() < 1e-12);
        assert_eq!(r.sample(1.0).workpiece, Some(0));
        assert!((r.sample(1.0).tool_b.z + 0.4).abs() < 1e-12);
        // The tool target is inherited where a waypoint gives none.
        assert!((r.sample(4.0).tool_b.z + 0.5).abs() < 1e-12);
    }

    #[test]
    fn an_optimised_stretch_keeps_its_stops_and_flows_through_the_retimed_corner() {
        // An L with a long and a short leg, through its corner: the file's half-and-half
        // corner time moves toward the long leg; the stops keep their times.
        let mut corner = wp(5.0, [1.0, 0.0, 1.0], 0.0);
        corner.pass_through = true;
        let wps = [wp(0.0, [0.0, 0.0, 1.0], 0.0), corner, wp(10.0, [1.0, 0.25, 1.0], 0.0)];
        let file = TaskReference::new(&wps, V3::zeros(), &[], SegmentTimes::File).unwrap();
        let opt = TaskReference::new(&wps, V3::zeros(), &[], SegmentTimes::Optimised).unwrap();
        assert_eq!(file.times_s(), &[0.0, 5.0, 10.0]);
        let t = opt.times_s();
        assert!(t[0] == 0.0 && t[2] == 10.0 && t[1] > 5.5 && t[1] < 9.5, "{t:?}");
        let c = opt.sample(t[1]);
        assert!((c.position_w - V3::new(1.0, 0.0, 1.0)).norm() < 1e-9);
        assert!(c.velocity_w.norm() > 0.01, "it flows through: {:?}", c.velocity_w);
        let cost = |r: &TaskReference| r.stretches[0].axes.iter().map(|a| a.snap_cost()).sum::<f64>();
        assert!(cost(&opt) < cost(&file));
        // Continuous to snap across the corner.
        for d in 1..=4 {
            for a in &opt.stretches[0].axes {
                let (l, r) = (a.eval_segment(0, a.durations[0], d), a.eval_segment(1, 0.0, d));
                assert!((l - r).abs() < 1e-6 * (1.0 + l.abs()), "derivative {d}: {l} vs {r}");
            }
        }
    }
}
