//! Estimator figures from time series recorded at the control rate: disturbance settle time,
//! steady-state noise, and the leak of contact-force steps into the disturbance estimate.
//!
//! Definitions (docs/estimation.md):
//! - settle: for a step of the true disturbance by Δ at t_s, the first time after t_s at which
//!   the estimate's change from its baseline (mean over `baseline_s` before t_s), projected on
//!   Δ/|Δ|, reaches 0.9 |Δ|; `response_s` when it never does. Mean over the steps.
//! - noise: standard deviation of each axis over the quiet window, mean over the axes.
//! - leak ratio: for a contact step at t_c, the peak |estimate − baseline| within `response_s`
//!   after t_c, divided by |Δ true contact force| (means over `baseline_s` before the step and
//!   at the end of the response window). The largest over the steps. The estimate is first
//!   averaged over [`LEAK_SMOOTHING_S`]: a response is what lasts; a single noisy sample's
//!   excursion is the noise figure's business, not the leak's.

use crate::scenario::Evaluation;
use omav_models::math::V3;

/// Window of the moving average applied before the leak's peak is taken (s).
pub const LEAK_SMOOTHING_S: f64 = 0.05;

/// One step of the true disturbance: when and by how much.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    pub t_s: f64,
    pub delta: V3,
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Figures {
    pub settle_s: f64,
    pub noise_std: f64,
    pub leak_ratio: f64,
}

fn mean_over(t: &[f64], x: &[V3], a: f64, b: f64) -> Option<V3> {
    let mut s = V3::zeros();
    let mut n = 0;
    for (ti, xi) in t.iter().zip(x) {
        if *ti >= a && *ti < b {
            s += xi;
            n += 1;
        }
    }
    (n > 0).then(|| s / n as f64)
}

pub fn settle(t: &[f64], est: &[V3], steps: &[Step], ev: &Evaluation) -> f64 {
    if steps.is_empty() {
        return f64::NAN;
    }
    let mut sum = 0.0;
    for s in steps {
        let base = mean_over(t, est, s.t_s - ev.baseline_s, s.t_s).unwrap_or_default();
        let mag = s.delta.norm();
        let dir = s.delta / mag;
        let mut found = ev.response_s;
        for (ti, xi) in t.iter().zip(est) {
            if *ti >= s.t_s && *ti <= s.t_s + ev.response_s && (xi - base).dot(&dir) >= 0.9 * mag {
                found = ti - s.t_s;
                break;
            }
        }
        sum += found;
    }
    sum / steps.len() as f64
}

pub fn noise_std(t: &[f64], est: &[V3], ev: &Evaluation) -> f64 {
    let [a, b] = ev.quiet_window_s;
    let Some(m) = mean_over(t, est, a, b) else { return f64::NAN };
    let mut s2 = V3::zeros();
    let mut n = 0;
    for (ti, xi) in t.iter().zip(est) {
        if *ti >= a && *ti < b {
            s2 += (xi - m).component_mul(&(xi - m));
            n += 1;
        }
    }
    let var = s2 / n as f64;
    (var.x.sqrt() + var.y.sqrt() + var.z.sqrt()) / 3.0
}

pub fn leak_ratio(t: &[f64], est: &[V3], contact: &[V3], ev: &Evaluation) -> f64 {
    let mut worst: f64 = 0.0;
    for &tc in &ev.contact_steps_s {
        let base = mean_over(t, est, tc - ev.baseline_s, tc).unwrap_or_default();
        let c0 = mean_over(t, contact, tc - ev.baseline_s, tc).unwrap_or_default();
        let c1 = mean_over(t, contact, tc + ev.response_s - ev.baseline_s, tc + ev.response_s).unwrap_or_default();
        let dc = (c1 - c0).norm();
        if dc < 1e-6 {
            continue;
        }
        let mut peak: f64 = 0.0;
        let mut j = 0; // first sample of the moving window [ti − LEAK_SMOOTHING_S, ti]
        for (i, ti) in t.iter().enumerate() {
            while t[j] < ti - LEAK_SMOOTHING_S {
                j += 1;
            }
            if *ti >= tc && *ti <= tc + ev.response_s {
                let m = est[j..=i].iter().sum::<V3>() / (i + 1 - j) as f64;
                peak = peak.max((m - base).norm());
            }
        }
        worst = worst.max(peak / dc);
    }
    worst
}

pub fn figures(t: &[f64], est: &[V3], contact: &[V3], steps: &[Step], ev: &Evaluation) -> Figures {
    Figures { settle_s: settle(t, est, steps, ev), noise_std: noise_std(t, est, ev), leak_ratio: leak_ratio(t, est, contact, ev) }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ev() -> Evaluation {
        Evaluation { contact_steps_s: vec![2.0], quiet_window_s: [0.0, 1.0], baseline_s: 0.3, response_s: 1.0 }
    }

    #[test]
    fn first_order_step_settles_at_2_3_tau() {
        let tau = 0.05;
        let t: Vec<f64> = (0..2000).map(|i| i as f64 * 0.001).collect();
        let est: Vec<V3> = t.iter().map(|&ti| V3::new(if ti < 1.0 { 0.0 } else { 5.0 * (1.0 - (-(ti - 1.0) / tau).exp()) }, 0.0, 0.0)).collect();
        let s = settle(&t, &est, &[Step { t_s: 1.0, delta: V3::new(5.0, 0.0, 0.0) }], &ev());
        assert!((s - tau * 10f64.ln()).abs() < 0.002, "{s}");
    }

    #[test]
    fn leak_is_peak_over_step() {
        let t: Vec<f64> = (0..4000).map(|i| i as f64 * 0.001).collect();
        let contact: Vec<V3> = t.iter().map(|&ti| V3::new(if ti < 2.0 { 3.0 } else { 6.0 }, 0.0, 0.0)).collect();
        let est: Vec<V3> = t.iter().map(|&ti| V3::new(0.0, if (2.1..2.2).contains(&ti) { 0.3 } else { 0.0 }, 0.0)).collect();
        assert!((leak_ratio(&t, &est, &contact, &ev()) - 0.1).abs() < 1e-9);
        // A single-sample spike is smoothed away: 0.3 N for 1 ms in a 50 ms mean is 6 mN.
        let spike: Vec<V3> = t.iter().map(|&ti| V3::new(if (ti - 2.5).abs() < 1e-4 { 0.3 } else { 0.0 }, 0.0, 0.0)).collect();
        assert!(leak_ratio(&t, &spike, &contact, &ev()) < 0.003);
    }
}
