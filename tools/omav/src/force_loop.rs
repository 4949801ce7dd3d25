//! `omav force-loop SCENARIO`: the force loop's stability margins and Bode plot, from the
//! linear model of `omav_control::design` with the scenario's own vehicle, arm, rotors, control
//! rate and controller gains, over a sweep of contact stiffness, for the push along the tool
//! (the whole mass) and the push made by torque (the mass the tool feels through the body's
//! inertia). With `--out DIR`, `DIR/force_loop_bode.svg` (|L| and phase against log10 f).

use crate::svg::{self, Figure, Line, Panel};
use anyhow::{Context, Result};
use omav_control::design::{ForceLoop, Margins};
use omav_models::math::V3;
use std::path::Path;

/// Gains that replace the scenario's, to compare a design with another.
#[derive(Debug, Clone, Copy, Default)]
pub struct Overrides {
    pub k_p: Option<f64>,
    pub k_i: Option<f64>,
    pub damping_per_s: Option<f64>,
}

/// Line colours, one per stiffness (the svg module's palette is the plot's own).
const COLORS: [&str; 6] = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b"];

pub fn run(scenario: &Path, stiffness: &[f64], over: Overrides, out: Option<&Path>, json: bool) -> Result<()> {
    let res = omav_experiment::resolve(scenario)?;
    let arm = omav_models::Arm::new(&res.arm);
    let home = arm.home();
    let mp = omav_models::mass_properties(&res.vehicle, &omav_models::vehicle::airframe_inertia(&res.vehicle), &arm, &home);
    // Through torque the tool feels 1 / (1/m + r²/J): r the tip's lever about the COG, J the
    // inertia about an axis normal to it.
    let r = home.tip_b - mp.cog_b;
    let axis = {
        let a = r.cross(&V3::z());
        if a.norm() > 0.1 * r.norm() {
            a.normalize()
        } else {
            r.cross(&V3::x()).normalize()
        }
    };
    let j = (axis.transpose() * mp.inertia_cog * axis)[0];
    let m_torque = 1.0 / (1.0 / mp.mass_kg + r.norm_squared() / j);
    let g = &res.controller.force;
    let base = ForceLoop {
        mass_kg: mp.mass_kg,
        stiffness_n_per_m: res.plant.contact.stiffness_n_per_m,
        damping_ns_per_m: res.plant.contact.damping_ns_per_m,
        rotor_tau_s: res.vehicle.rotor.tau_up_s.max(res.vehicle.rotor.tau_down_s),
        delay_s: 1.5 / res.scenario.control_rate_hz,
        k_p: over.k_p.unwrap_or(g.k_p),
        k_i: over.k_i.unwrap_or(g.k_i),
        damping_per_s: over.damping_per_s.unwrap_or(g.damping_per_s),
    };
    let mut rows: Vec<(f64, &str, ForceLoop, Margins)> = Vec::new();
    for &k in stiffness {
        for (case, m) in [("along the tool", mp.mass_kg), ("through torque", m_torque)] {
            let l = ForceLoop { mass_kg: m, stiffness_n_per_m: k, ..base };
            rows.push((k, case, l, l.margins()));
        }
    }
    let finite = |x: f64| if x.is_finite() { serde_json::json!(x) } else { serde_json::Value::Null };
    if json {
        let v: Vec<serde_json::Value> = rows
            .iter()
            .map(|(k, case, l, m)| {
                serde_json::json!({
                    "contact_stiffness_n_per_m": k, "push": case, "mass_kg": l.mass_kg,
                    "contact_resonance_hz": l.contact_resonance_hz(),
                    "phase_margin_deg": finite(m.phase_deg), "gain_crossover_hz": finite(m.gain_crossover_hz),
                    "gain_margin_db": finite(m.gain_db), "phase_crossover_hz": finite(m.phase_crossover_hz),
                    "stable": m.stable(),
                })
            })
            .collect();
        println!(
            "{}",
            serde_json::json!({"scenario": res.scenario.name, "k_p": base.k_p, "k_i": base.k_i, "damping_per_s": base.damping_per_s,
            "rotor_tau_s": base.rotor_tau_s, "delay_s": base.delay_s, "contact_damping_ns_per_m": base.damping_ns_per_m, "loops": v})
        );
    } else {
        println!(
            "{}: k_p {} k_i {} /s damping {} /s; rotor lag {} s, delay {:.4} s, contact damping {} N s/m",
            res.scenario.name, base.k_p, base.k_i, base.damping_per_s, base.rotor_tau_s, base.delay_s, base.damping_ns_per_m
        );
        println!("{:>10} {:<15} {:>7} {:>10} {:>9} {:>10} {:>9} {:>10} {:>7}", "k (N/m)", "push", "m (kg)", "resonance", "PM (deg)", "at (Hz)", "GM (dB)", "at (Hz)", "stable");
        for (k, case, l, m) in &rows {
            println!(
                "{k:>10.0} {case:<15} {:>7.3} {:>7.2} Hz {:>9.1} {:>10.2} {:>9.1} {:>10.2} {:>7}",
                l.mass_kg,
                l.contact_resonance_hz(),
                m.phase_deg,
                m.gain_crossover_hz,
                m.gain_db,
                m.phase_crossover_hz,
                if m.stable() { "yes" } else { "NO" }
            );
        }
    }
    if let Some(dir) = out {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let (mut mag, mut ph) = (Vec::new(), Vec::new());
        for (i, (k, _, l, _)) in rows.iter().filter(|r| r.1 == "along the tool").enumerate() {
            // Every fourth grid point: 100 a decade is smooth at the figure's width.
            let b: Vec<_> = l.bode().into_iter().step_by(4).collect();
            let label = format!("{:.0} kN/m", k / 1000.0);
            let color = COLORS[i % COLORS.len()];
            mag.push(Line { label: label.clone(), color, dash: None, width: 1.5, points: b.iter().map(|(f, g, _)| (f.log10(), *g)).collect() });
            ph.push(Line { label, color, dash: None, width: 1.5, points: b.iter().map(|(f, _, p)| (f.log10(), *p)).collect() });
        }
        let zero = |y: f64, label: &str| Line { label: label.into(), color: "#888888", dash: Some("6 4"), width: 1.0, points: vec![((0.01f64).log10(), y), ((1000.0f64).log10(), y)] };
        mag.push(zero(0.0, "0 dB"));
        ph.push(zero(-180.0, "-180 deg"));
        let fig = Figure {
            title: format!("Force loop L(jω), {} (push along the tool, {:.2} kg)", res.scenario.name, mp.mass_kg),
            subtitle: format!("k_p {} k_i {} /s damping {} /s; rotor lag {} s, delay {:.4} s; omav force-loop", base.k_p, base.k_i, base.damping_per_s, base.rotor_tau_s, base.delay_s),
            x_title: "frequency: log10 (f / Hz)".into(),
            panels: vec![Panel { y_title: "|L| (dB)".into(), lines: mag }, Panel { y_title: "phase of L (deg)".into(), lines: ph }],
            bands: vec![],
            band_label: String::new(),
        };
        let p = dir.join("force_loop_bode.svg");
        std::fs::write(&p, svg::render(&fig)).with_context(|| format!("cannot write {}", p.display()))?;
        if !json {
            println!("wrote {}", p.display());
        }
    }
    Ok(())
}
