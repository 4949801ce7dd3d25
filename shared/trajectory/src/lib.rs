//! Minimum-snap polynomial trajectories (Richter, Bry and Roy, 2016) through timed waypoints:
//! per axis, degree-9 polynomials on each segment that minimise ∫ snap² subject to the
//! waypoint positions, rest (zero velocity to snap) at both ends, and continuity of velocity
//! through snap at every interior waypoint. Solved once, at planning time, as the equality-
//! constrained quadratic program's KKT system; sampling afterwards allocates nothing.
//!
//! Segment times come from the task file, or [`optimise_times`] re-allocates them inside a
//! stretch of pass-through waypoints (Richter, Bry and Roy §3.4: the total time kept, the
//! durations moved down the gradient of the snap cost); [`heuristic_times`] gives a documented
//! default where a task has none (the rest-to-rest time of a trapezoidal profile).
// A NaN must fail a check: `!(d > 0.0)` is true for NaN where `d <= 0.0` is not. Index loops
// over the polynomial coefficients read as the equations do.
#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::needless_range_loop)]

pub mod task;

use nalgebra::{DMatrix, DVector};

/// Coefficients per segment: degree 9.
pub const N_COEFF: usize = 10;
/// Derivatives constrained at the ends and kept continuous inside: velocity through snap.
pub const N_CONT: usize = 4;

/// Why a trajectory could not be planned.
#[derive(Debug, Clone, PartialEq)]
pub enum PlanError {
    /// Fewer than two waypoints, or times not strictly increasing.
    BadWaypoints(String),
    /// The KKT system was singular (should not happen for increasing times).
    Singular,
}

impl std::fmt::Display for PlanError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PlanError::BadWaypoints(m) => write!(f, "bad waypoints: {m}"),
            PlanError::Singular => write!(f, "the minimum-snap system is singular"),
        }
    }
}

impl std::error::Error for PlanError {}

/// One axis: segments with coefficients c_0..c_9 in local time t ∈ [0, T_k].
#[derive(Debug, Clone, PartialEq)]
pub struct Poly1D {
    pub times: Vec<f64>,
    pub durations: Vec<f64>,
    pub coeffs: Vec<[f64; N_COEFF]>,
}

/// d-th derivative of t^i: i!/(i−d)! t^(i−d).
fn dpow(i: usize, d: usize, t: f64) -> f64 {
    if d > i {
        return 0.0;
    }
    let mut k = 1.0;
    for j in 0..d {
        k *= (i - j) as f64;
    }
    k * t.powi((i - d) as i32)
}

impl Poly1D {
    /// Plans through `pos` at `times` (strictly increasing), rest to rest.
    pub fn plan(times: &[f64], pos: &[f64]) -> Result<Self, PlanError> {
        let n_wp = times.len();
        if n_wp < 2 || pos.len() != n_wp {
            return Err(PlanError::BadWaypoints(format!("{n_wp} times for {} positions (need ≥ 2)", pos.len())));
        }
        let durations: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
        if let Some(i) = durations.iter().position(|d| !(*d > 0.0)) {
            return Err(PlanError::BadWaypoints(format!("time {} does not follow {}", times[i + 1], times[i])));
        }
        let ns = durations.len();
        let nv = N_COEFF * ns;
        // Cost: Σ ∫ (p'''')² dt, Q_ij = i!/(i−4)! j!/(j−4)! T^(i+j−7)/(i+j−7).
        let mut q = DMatrix::<f64>::zeros(nv, nv);
        for (k, &t) in durations.iter().enumerate() {
            for i in 4..N_COEFF {
                for j in 4..N_COEFF {
                    let p = (i + j - 7) as i32;
                    let ci = dpow(i, 4, 1.0) * dpow(j, 4, 1.0);
                    q[(k * N_COEFF + i, k * N_COEFF + j)] = ci * t.powi(p) / p as f64;
                }
            }
        }
        // Constraints: endpoints p, v..snap; each segment's start and end positions; interior
        // continuity of v..snap.
        let n_con = 2 * ns + 2 * N_CONT + N_CONT * (ns - 1);
        let mut a = DMatrix::<f64>::zeros(n_con, nv);
        let mut b = DVector::<f64>::zeros(n_con);
        let mut r = 0;
        for k in 0..ns {
            a[(r, k * N_COEFF)] = 1.0;
            b[r] = pos[k];
            r += 1;
            for i in 0..N_COEFF {
                a[(r, k * N_COEFF + i)] = dpow(i, 0, durations[k]);
            }
            b[r] = pos[k + 1];
            r += 1;
        }
        for d in 1..=N_CONT {
            for i in 0..N_COEFF {
                a[(r, i)] = dpow(i, d, 0.0);
                a[(r + 1, (ns - 1) * N_COEFF + i)] = dpow(i, d, durations[ns - 1]);
            }
            r += 2;
        }
        for k in 0..ns - 1 {
            for d in 1..=N_CONT {
                for i in 0..N_COEFF {
                    a[(r, k * N_COEFF + i)] = dpow(i, d, durations[k]);
                    a[(r, (k + 1) * N_COEFF + i)] = -dpow(i, d, 0.0);
                }
                r += 1;
            }
        }
        debug_assert_eq!(r, n_con);
        let n = nv + n_con;
        let mut kkt = DMatrix::<f64>::zeros(n, n);
        kkt.view_mut((0, 0), (nv, nv)).copy_from(&(q * 2.0));
        kkt.view_mut((0, nv), (nv, n_con)).copy_from(&a.transpose());
        kkt.view_mut((nv, 0), (n_con, nv)).copy_from(&a);
        let mut rhs = DVector::<f64>::zeros(n);
        rhs.rows_mut(nv, n_con).copy_from(&b);
        let sol = kkt.lu().solve(&rhs).ok_or(PlanError::Singular)?;
        let coeffs = (0..ns).map(|k| core::array::from_fn(|i| sol[k * N_COEFF + i])).collect();
        Ok(Self { times: times.to_vec(), durations, coeffs })
    }

    /// The d-th derivative at absolute time t (held at the ends).
    pub fn eval(&self, t: f64, d: usize) -> f64 {
        let n = self.durations.len();
        let (k, tl) = if t <= self.times[0] {
            (0, 0.0)
        } else if t >= self.times[n] {
            (n - 1, self.durations[n - 1])
        } else {
            let k = (0..n).find(|&k| t < self.times[k + 1]).unwrap_or(n - 1);
            (k, t - self.times[k])
        };
        let outside = t < self.times[0] || t > self.times[n];
        if outside && d > 0 {
            return 0.0;
        }
        (0..N_COEFF).map(|i| self.coeffs[k][i] * dpow(i, d, tl)).sum()
    }

    /// The cost the plan minimises: Σ over the segments of ∫ snap² dt.
    pub fn snap_cost(&self) -> f64 {
        let mut j = 0.0;
        for (c, &t) in self.coeffs.iter().zip(&self.durations) {
            for i in 4..N_COEFF {
                for k in 4..N_COEFF {
                    let p = (i + k - 7) as i32;
                    j += c[i] * c[k] * dpow(i, 4, 1.0) * dpow(k, 4, 1.0) * t.powi(p) / p as f64;
                }
            }
        }
        j
    }

    /// One segment's d-th derivative at its local time (for continuity checks).
    pub fn eval_segment(&self, k: usize, tl: f64, d: usize) -> f64 {
        (0..N_COEFF).map(|i| self.coeffs[k][i] * dpow(i, d, tl)).sum()
    }
}

/// The shortest share of a stretch's time that [`optimise_times`] leaves a segment.
pub const MIN_SEGMENT_SHARE: f64 = 0.05;
/// Gradient steps [`optimise_times`] takes at most.
pub const TIME_OPT_MAX_ITER: usize = 200;
/// [`optimise_times`] stops when a step lowers the cost by less than this share of it.
pub const TIME_OPT_TOL: f64 = 1e-9;

/// The summed snap cost of the axes planned through `times`.
fn total_cost(times: &[f64], axes: &[&[f64]]) -> Result<f64, PlanError> {
    let mut j = 0.0;
    for a in axes {
        j += Poly1D::plan(times, a)?.snap_cost();
    }
    Ok(j)
}

/// Segment-time allocation by optimisation (Richter, Bry and Roy 2016, §3.4): the interior
/// waypoints' times that minimise the summed snap cost of `axes` (each the positions of one
/// axis at the waypoints), with the first and last times kept, so the stretch takes the time
/// the task gives it. Projected gradient descent with a backtracking line search, the gradient
/// by central differences; no segment shorter than [`MIN_SEGMENT_SHARE`] of the stretch.
/// Returns the new times (the given ones for fewer than three waypoints).
pub fn optimise_times(times: &[f64], axes: &[&[f64]]) -> Result<Vec<f64>, PlanError> {
    let n = times.len();
    let mut t = times.to_vec();
    if n < 3 {
        return Ok(t);
    }
    let span = times[n - 1] - times[0];
    let min_seg = MIN_SEGMENT_SHARE * span;
    // Keeps every segment at least min_seg long (interior times only move).
    let project = |t: &mut Vec<f64>| {
        for i in 1..n - 1 {
            let lo = t[i - 1] + min_seg;
            let hi = times[n - 1] - (n - 1 - i) as f64 * min_seg;
            t[i] = t[i].clamp(lo, hi);
        }
    };
    project(&mut t);
    let mut j = total_cost(&t, axes)?;
    let h = 1e-4 * span;
    let mut step = 0.1 * span;
    for _ in 0..TIME_OPT_MAX_ITER {
        let mut g = vec![0.0; n];
        for i in 1..n - 1 {
            let (mut a, mut b) = (t.clone(), t.clone());
            a[i] -= h;
            b[i] += h;
            g[i] = (total_cost(&b, axes)? - total_cost(&a, axes)?) / (2.0 * h);
        }
        let gn = g.iter().map(|x| x * x).sum::<f64>().sqrt();
        if !(gn > 0.0) {
            break;
        }
        // Backtracking: the step along −g/|g| halves until the cost falls.
        let mut improved = None;
        while step > 1e-9 * span {
            let mut c = t.clone();
            for i in 1..n - 1 {
                c[i] -= step * g[i] / gn;
            }
            project(&mut c);
            let jc = total_cost(&c, axes)?;
            if jc < j {
                improved = Some((c, jc));
                break;
            }
            step *= 0.5;
        }
        let Some((c, jc)) = improved else { break };
        let gain = (j - jc) / j.max(f64::MIN_POSITIVE);
        t = c;
        j = jc;
        step *= 2.0;
        if gain < TIME_OPT_TOL {
            break;
        }
    }
    Ok(t)
}

/// A default duration for a rest-to-rest move of `dist` at speed and acceleration limits:
/// the trapezoidal profile's time, d/v + v/a (or 2√(d/a) when the limit speed is not
/// reached), stretched by 1.5 because a minimum-snap profile peaks higher than a trapezoid.
pub fn heuristic_times(dist: f64, v_max: f64, a_max: f64) -> f64 {
    let t = if dist > v_max * v_max / a_max { dist / v_max + v_max / a_max } else { 2.0 * (dist / a_max).sqrt() };
    1.5 * t
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn golden_case_matches_mav_trajectory_generation() {
        // 1-D, 0 → 5 m rest to rest in 5 s (../shared/reference/anchors.md).
        let p = Poly1D::plan(&[0.0, 5.0], &[0.0, 5.0]).unwrap();
        let c = p.coeffs[0];
        for (i, want) in [(5, 0.2016), (6, -0.1344), (7, 0.03456), (8, -0.004032), (9, 0.0001792)] {
            assert!((c[i] - want).abs() < 1e-9 * want.abs().max(1.0), "c{i} = {} vs {want}", c[i]);
        }
        for i in 0..5 {
            assert!(c[i].abs() < 1e-10, "c{i} = {}", c[i]);
        }
        // Peak speed 2.4609 m/s at 2.5 s.
        let (mut vmax, mut tmax) = (0.0, 0.0);
        for k in 0..=5000 {
            let t = k as f64 * 0.001;
            let v = p.eval(t, 1);
            if v > vmax {
                vmax = v;
                tmax = t;
            }
        }
        assert!((vmax - 2.4609).abs() < 1e-4, "{vmax}");
        assert!((tmax - 2.5).abs() < 1e-9);
    }

    #[test]
    fn interior_waypoints_are_hit_and_continuous_up_to_snap() {
        let times = [0.0, 2.0, 3.5, 6.0, 7.0];
        let pos = [0.0, 1.0, -0.5, 2.0, 2.0];
        let p = Poly1D::plan(&times, &pos).unwrap();
        for (k, (&t, &x)) in times.iter().zip(&pos).enumerate() {
            assert!((p.eval(t, 0) - x).abs() < 1e-9, "waypoint {k}");
        }
        for k in 0..times.len() - 2 {
            for d in 0..=N_CONT {
                let left = p.eval_segment(k, p.durations[k], d);
                let right = p.eval_segment(k + 1, 0.0, d);
                assert!((left - right).abs() < 1e-7 * left.abs().max(1.0), "joint {k}, derivative {d}: {left} vs {right}");
            }
        }
        // Rest at both ends.
        for d in 1..=N_CONT {
            assert!(p.eval(0.0, d).abs() < 1e-9 && p.eval(7.0, d).abs() < 1e-7);
        }
    }

    #[test]
    fn the_snap_cost_is_the_integral_of_snap_squared() {
        let p = Poly1D::plan(&[0.0, 1.5, 4.0], &[0.0, 1.0, -0.5]).unwrap();
        let (mut num, dt) = (0.0, 1e-4);
        for k in 0..40000 {
            let s = p.eval((k as f64 + 0.5) * dt, 4);
            num += s * s * dt;
        }
        assert!((p.snap_cost() - num).abs() < 1e-6 * num, "{} vs {num}", p.snap_cost());
    }

    #[test]
    fn optimised_times_find_the_least_snap_allocation_and_keep_the_span() {
        // An L: 1 m along x, then 0.25 m along y, 10 s in all. A fixed half-and-half split is
        // far from the best; a fine search over the corner's time is the reference.
        let times = [0.0, 5.0, 10.0];
        let (x, y) = ([0.0, 1.0, 1.0], [0.0, 0.0, 0.25]);
        let axes: [&[f64]; 2] = [&x, &y];
        let opt = optimise_times(&times, &axes).unwrap();
        assert_eq!((opt[0], opt[2]), (0.0, 10.0));
        let j_opt = total_cost(&opt, &axes).unwrap();
        let (mut best_t, mut best_j) = (0.0, f64::INFINITY);
        for k in 50..=950 {
            let tc = k as f64 * 0.01;
            let j = total_cost(&[0.0, tc, 10.0], &axes).unwrap();
            if j < best_j {
                (best_t, best_j) = (tc, j);
            }
        }
        assert!((opt[1] - best_t).abs() < 0.02, "{} vs grid {best_t}", opt[1]);
        assert!(j_opt <= best_j * (1.0 + 1e-6), "{j_opt} vs {best_j}");
        assert!(j_opt < 0.9 * total_cost(&times, &axes).unwrap());
        // The longer leg gets the longer time.
        assert!(opt[1] > 5.0, "{opt:?}");
        // Symmetric legs keep the symmetric split.
        let sym = optimise_times(&times, &[&[0.0, 1.0, 1.0], &[0.0, 0.0, 1.0]]).unwrap();
        assert!((sym[1] - 5.0).abs() < 1e-3, "{sym:?}");
        // Two waypoints: nothing to move.
        assert_eq!(optimise_times(&[0.0, 3.0], &[&[0.0, 1.0]]).unwrap(), vec![0.0, 3.0]);
    }

    #[test]
    fn bad_waypoints_are_refused() {
        assert!(Poly1D::plan(&[0.0], &[0.0]).is_err());
        assert!(matches!(Poly1D::plan(&[0.0, 1.0, 1.0], &[0.0, 1.0, 2.0]), Err(PlanError::BadWaypoints(_))));
        assert!(heuristic_times(5.0, 1.0, 1.0) > 5.0);
    }
}
