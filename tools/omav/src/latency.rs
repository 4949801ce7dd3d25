//! `omav latency`: attach to a running process set and report its latencies (per hop and end
//! to end) and deadline misses as JSON, and the distributions as an SVG figure.

use crate::svg;
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

pub struct LatencyOptions {
    pub namespace: Option<String>,
    pub duration_s: f64,
    pub manifest: PathBuf,
    pub json: bool,
    pub out: Option<PathBuf>,
    pub nice: i8,
}

fn histogram_line(label: &str, color: &'static str, h: &omav_runtime::Histogram) -> svg::Line {
    // Density per 10 µs bin, as a fraction of the samples, so the hops compare (up to the
    // largest sample: the histogram is exact to 0.1 % at any size).
    let n = h.n().max(1) as f64;
    let bins = (h.max_us() / 10 + 1).min(100_000) as usize;
    let mut counts = vec![0u64; bins];
    for (v, c) in h.iter_recorded() {
        counts[((v / 10) as usize).min(bins - 1)] += c;
    }
    let points = counts.iter().enumerate().map(|(i, c)| ((i * 10) as f64 + 5.0, *c as f64 / n)).collect();
    svg::Line { label: label.to_string(), color, dash: None, width: 1.6, points }
}

pub fn latency(o: &LatencyOptions) -> Result<()> {
    let ns = crate::the_set(o.namespace.as_deref())?;
    anyhow::ensure!((-20..=19).contains(&o.nice), "--nice must be -20..19");
    let knobs = omav_runtime::apply_rt(&omav_runtime::RtKnobs { nice: Some(o.nice), ..Default::default() });
    let deadlines: Vec<(String, f64)> = omav_kit::manifest::load(&o.manifest)?.manifest.topic.iter().map(|t| (t.name.clone(), t.deadline_ms)).collect();
    let r = omav_supervisor::latency::measure(&ns, o.duration_s, &deadlines)?;
    let mut hops = serde_json::Map::new();
    for (n, h) in &r.hops {
        hops.insert(n.to_string(), h.json());
    }
    let misses: u64 = r.deadline_misses.iter().map(|(_, m)| m).sum();
    let v = serde_json::json!({
        "namespace": ns,
        "duration_s": r.duration_s,
        "knobs": knobs,
        "latency_e2e_us": r.e2e.json(),
        "latency_hops_us": hops,
        "deadline_misses": misses,
        "deadline_misses_by_topic": r.deadline_misses.iter().map(|(t, n)| (t.clone(), serde_json::Value::from(*n))).collect::<serde_json::Map<_, _>>(),
        // Whose each miss is, as `omav up` says it (docs/runtime.md "Whose miss").
        "deadline_misses_machine": r.machine_misses.iter().map(|(_, n)| n).sum::<u64>(),
        "deadline_misses_machine_by_topic": r.machine_misses.iter().filter(|(_, n)| *n > 0).map(|(t, n)| (t.clone(), serde_json::Value::from(*n))).collect::<serde_json::Map<_, _>>(),
        "machine_stalls": {"witness": omav_supervisor::poll::WITNESS_TOPIC, "count": r.machine_stalls.count, "longest_ms": r.machine_stalls.longest_ms, "total_ms": r.machine_stalls.total_ms},
    });
    if r.e2e.n() == 0 {
        bail!("no armed actuator frame arrived in {:.1} s: is the set `{ns}` running in real time?", r.duration_s);
    }
    if let Some(dir) = &o.out {
        write_report(dir, &v, &r)?;
    }
    if o.json {
        println!("{v}");
    } else {
        let e = &v["latency_e2e_us"];
        println!(
            "{ns}, {:.1} s: end to end p50 {} us, p90 {} us, p99 {} us, p99.9 {} us, max {} us ({} frames); deadline misses {misses}",
            r.duration_s, e["p50"], e["p90"], e["p99"], e["p999"], e["max"], e["samples"]
        );
        for (n, h) in &r.hops {
            println!("  {n:<16} p50 {:>5} us  p99 {:>5} us  max {:>6} us", h.quantile_us(0.5), h.quantile_us(0.99), h.max_us());
        }
    }
    Ok(())
}

fn write_report(dir: &Path, v: &serde_json::Value, r: &omav_supervisor::latency::LatencyReport) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    std::fs::write(dir.join("latency.json"), v.to_string()).with_context(|| format!("cannot write {}", dir.join("latency.json").display()))?;
    let fig = svg::Figure {
        title: "Latency distributions".into(),
        subtitle: format!("process set {}, {:.1} s", v["namespace"].as_str().unwrap_or(""), r.duration_s),
        x_title: "latency (µs)".into(),
        panels: vec![
            svg::Panel { y_title: "end to end (fraction per 10 µs)".into(), lines: vec![histogram_line("sensor → actuator frame", "#1f77b4", &r.e2e)] },
            svg::Panel {
                y_title: "per hop (fraction per 10 µs)".into(),
                lines: vec![
                    histogram_line("clock → estimate", "#d62728", &r.hops[0].1),
                    histogram_line("estimate → wrench", "#2ca02c", &r.hops[1].1),
                    histogram_line("wrench → command", "#9467bd", &r.hops[2].1),
                ],
            },
        ],
        bands: vec![],
        band_label: String::new(),
    };
    std::fs::write(dir.join("latency.svg"), svg::render(&fig)).with_context(|| format!("cannot write {}", dir.join("latency.svg").display()))?;
    Ok(())
}
