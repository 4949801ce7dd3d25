//! `omav plot RUN.mcap --out DIR`: the paper-style figures of one logged run, as SVG files
//! and an `index.html` showing them all. It reads the MCAP that `omav experiment --log` writes
//! (one channel per topic, ROS 2 schemas, CDR payloads), decodes the reference, the estimate
//! and the plant's truth with the stack's own message types, and draws:
//!
//! - `force_tracking.svg`: the push reference against the EKF's |f̂_i| and the true contact
//!   force (paper Fig. 7/12), virtual-disturbance intervals shaded;
//! - `disturbance.svg`: the disturbance force (world) and torque (body), EKF against truth
//!   (Fig. 6/11);
//! - `pose.svg`: position and roll/pitch/yaw, reference against truth (Fig. 13);
//! - `observers.svg`: the disturbance force, EKF against the momentum observer and truth
//!   (Fig. 14).
//!
//! Time is each message's `header.stamp_ns` (the time of the quantity, not of publication), in
//! seconds from the earliest plotted message. A topic absent from the log leaves its lines
//! marked "no data" instead of failing: a partial log still shows what it has.

use crate::svg::{self, Figure, Line, Panel};
use anyhow::{bail, Context, Result};
use omav_messages::topics::{self, Topic};
use omav_messages::{EstimateState, Message, ReferenceSetpoint, SimTruth};
use std::path::{Path, PathBuf};

const C_REF: &str = "#222222";
const C_TRUTH: &str = "#1f77b4";
const C_EKF: &str = "#d62728";
const C_MOMENTUM: &str = "#2ca02c";
const DASH_REF: Option<&str> = Some("6 4");

/// The decoded messages of the plotted topics, with their stamps (ns).
#[derive(Default)]
struct Log {
    setpoint: Vec<(u64, ReferenceSetpoint)>,
    estimate: Vec<(u64, EstimateState)>,
    truth: Vec<(u64, SimTruth)>,
    /// "scenario file, seed N" from the run metadata, when the log has it.
    run: Option<String>,
}

/// Reads the log, writes every figure and the index into `out`, and prints the paths written.
pub fn run(log: &Path, out: &Path) -> Result<()> {
    let data = read_log(log)?;
    // Each list is sorted by stamp: the earliest plotted message is one of the three firsts.
    let t0 = [data.setpoint.first().map(|m| m.0), data.estimate.first().map(|m| m.0), data.truth.first().map(|m| m.0)].into_iter().flatten().min().unwrap_or(0);
    let file = log.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_else(|| log.display().to_string());
    let subtitle = match &data.run {
        Some(r) => format!("{file} ({r})"),
        None => file,
    };
    let bands = virtual_bands(&data.truth, t0);
    let figures = [
        ("force_tracking.svg", "Force tracking: push reference vs. measured (cf. paper Fig. 7/12)", force_figure(&data, t0, &bands)),
        ("disturbance.svg", "Disturbance wrench: EKF estimate vs. truth (cf. paper Fig. 6/11)", disturbance_figure(&data, t0, &bands)),
        ("pose.svg", "Pose: reference vs. true (cf. paper Fig. 13)", pose_figure(&data, t0)),
        ("observers.svg", "Disturbance force: EKF vs. momentum observer vs. truth (cf. paper Fig. 14)", observers_figure(&data, t0, &bands)),
    ];
    std::fs::create_dir_all(out).with_context(|| format!("cannot create the output directory {}", out.display()))?;
    let mut written: Vec<PathBuf> = Vec::new();
    let mut html = String::new();
    html.push_str("<!DOCTYPE html>\n<html lang=\"en\">\n<head><meta charset=\"utf-8\"><title>");
    html.push_str(&svg::esc(&subtitle));
    html.push_str("</title>\n<style>body{font-family:Helvetica,Arial,sans-serif;margin:2em;background:#fafafa}img{max-width:100%;border:1px solid #ddd;background:white;margin-bottom:2em}</style></head>\n<body>\n");
    html.push_str(&format!("<h1>omav plot: {}</h1>\n", svg::esc(&subtitle)));
    for (name, title, mut fig) in figures {
        fig.title = title.to_string();
        fig.subtitle = subtitle.clone();
        let p = out.join(name);
        std::fs::write(&p, svg::render(&fig)).with_context(|| format!("cannot write {}", p.display()))?;
        html.push_str(&format!("<h2>{}</h2>\n<img src=\"{name}\" alt=\"{}\">\n", svg::esc(title), svg::esc(title)));
        written.push(p);
    }
    html.push_str("</body>\n</html>\n");
    let p = out.join("index.html");
    std::fs::write(&p, html).with_context(|| format!("cannot write {}", p.display()))?;
    written.push(p);
    for p in written {
        println!("{}", p.display());
    }
    Ok(())
}

/// Decodes the three plotted topics; a decode failure is an error naming the file and topic,
/// because it means the log and this build disagree on a message layout.
fn read_log(path: &Path) -> Result<Log> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    // MessageStream only notices a wrong file when it fails to parse a record; checking the
    // magic first gives the plain reason.
    if !bytes.starts_with(mcap::MAGIC) {
        bail!("{} is not an MCAP file (no MCAP magic at its start)", path.display());
    }
    let mut log = Log::default();
    // Only whole records with sane chunk headers go to the reader (it would allocate what a
    // bit-flipped header claims, and abort).
    let (n, torn) = omav_log::readable_prefix(&bytes);
    if let Some(why) = &torn {
        eprintln!("warning: {}: readable up to byte {n} of {} ({why}); `omav log recover` rewrites the readable part as an indexed file", path.display(), bytes.len());
    }
    let stream = mcap::MessageStream::new_with_options(&bytes[..n], mcap::read::Options::IgnoreEndMagic | mcap::read::Options::ValidateChunkCrcs)
        .with_context(|| format!("cannot read {} as MCAP", path.display()))?;
    // n: the messages read before this one.
    for (n, m) in stream.enumerate() {
        let m = match m {
            Ok(m) => m,
            // A run that was killed leaves a log without its summary and footer; its chunks
            // are still good, and those are the runs one most wants to look at.
            Err(e) if n > 0 => {
                eprintln!("warning: {}: the MCAP stops being readable after {n} messages ({e}); plotting what was read", path.display());
                break;
            }
            Err(e) => return Err(e).with_context(|| format!("{} is not a readable MCAP file", path.display())),
        };
        let topic = m.channel.topic.as_str();
        let schema = m.channel.schema.as_ref().map(|s| s.name.as_str()).unwrap_or("");
        if let Some(msg) = decode(&topics::REFERENCE_SETPOINT, topic, schema, &m.data, path)? {
            log.setpoint.push((msg.header.stamp_ns, msg));
        } else if let Some(msg) = decode(&topics::ESTIMATE_STATE, topic, schema, &m.data, path)? {
            log.estimate.push((msg.header.stamp_ns, msg));
        } else if let Some(msg) = decode(&topics::SIM_TRUTH, topic, schema, &m.data, path)? {
            log.truth.push((msg.header.stamp_ns, msg));
        }
    }
    // Chunks are written in order, but a merged or re-recorded log need not be.
    log.setpoint.sort_by_key(|m| m.0);
    log.estimate.sort_by_key(|m| m.0);
    log.truth.sort_by_key(|m| m.0);
    for (name, empty) in [(topics::REFERENCE_SETPOINT.name, log.setpoint.is_empty()), (topics::ESTIMATE_STATE.name, log.estimate.is_empty()), (topics::SIM_TRUTH.name, log.truth.is_empty())] {
        if empty {
            eprintln!("warning: {}: no /{name} messages; the lines drawn from it say \"no data\"", path.display());
        }
    }
    log.run = if torn.is_none() { run_label(&bytes) } else { None };
    Ok(log)
}

/// The message, if it is on `topic`; an error if it is but does not decode as that type.
fn decode<M: Message>(topic: &Topic<M>, channel: &str, schema: &str, data: &[u8], path: &Path) -> Result<Option<M>> {
    if channel.strip_prefix('/') != Some(topic.name) {
        return Ok(None);
    }
    let want = M::ros_full_name();
    if schema != want {
        bail!("{}: channel {channel} has schema {schema:?}, expected {want:?}", path.display());
    }
    M::decode_cdr(data).map(Some).map_err(|e| anyhow::anyhow!("{}: cannot decode a {channel} message: {e}", path.display()))
}

/// "scenario static_push.toml, seed 1" from the `run` metadata record, if present and readable.
fn run_label(bytes: &[u8]) -> Option<String> {
    let summary = mcap::Summary::read(bytes).ok()??;
    let idx = summary.metadata_indexes.iter().find(|m| m.name == "run")?;
    let meta = mcap::read::metadata(bytes, idx).ok()?.metadata;
    let scen = meta.get("scenario_path").map(|p| Path::new(p).file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_else(|| p.clone()));
    match (scen, meta.get("seed")) {
        (Some(s), Some(seed)) => Some(format!("scenario {s}, seed {seed}")),
        (Some(s), None) => Some(format!("scenario {s}")),
        (None, Some(seed)) => Some(format!("seed {seed}")),
        (None, None) => None,
    }
}

fn secs(stamp: u64, t0: u64) -> f64 {
    stamp.saturating_sub(t0) as f64 * 1e-9
}

/// (time s, f(message)) for every message.
fn series<T>(msgs: &[(u64, T)], t0: u64, f: impl Fn(&T) -> f64) -> Vec<(f64, f64)> {
    msgs.iter().map(|(s, m)| (secs(*s, t0), f(m))).collect()
}

fn norm(v: &[f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn line(label: &str, color: &'static str, dash: Option<&'static str>, points: Vec<(f64, f64)>) -> Line {
    Line { label: label.to_string(), color, dash, width: 1.4, points }
}

fn figure(panels: Vec<Panel>, bands: &[(f64, f64)]) -> Figure {
    Figure { title: String::new(), subtitle: String::new(), x_title: "time (s)".into(), panels, bands: bands.to_vec(), band_label: "virtual disturbance on".into() }
}

/// Intervals (s) where `sim/truth` reports a non-zero virtual disturbance force. A torque-only
/// virtual disturbance is not in the truth message, so it is not shaded.
fn virtual_bands(truth: &[(u64, SimTruth)], t0: u64) -> Vec<(f64, f64)> {
    let mut bands = Vec::new();
    let mut start: Option<f64> = None;
    for (s, m) in truth {
        let t = secs(*s, t0);
        let on = m.virtual_force_w_n.iter().any(|&x| x != 0.0);
        match (on, start) {
            (true, None) => start = Some(t),
            (false, Some(a)) => {
                bands.push((a, t));
                start = None;
            }
            _ => {}
        }
    }
    if let (Some(a), Some((s, _))) = (start, truth.last()) {
        bands.push((a, secs(*s, t0)));
    }
    bands
}

fn force_figure(d: &Log, t0: u64, bands: &[(f64, f64)]) -> Figure {
    // The reference is the force on the surface along −z_P; its negated z is the push
    // magnitude. |f_i| compares without caring about the frame or the sign convention.
    // Lines are drawn in order, so the dashed reference comes last to stay visible on top,
    // and the truth, which a good EKF covers, first and wider.
    let panel = Panel {
        y_title: "normal force (N)".into(),
        lines: vec![
            Line { width: 3.0, ..line("true |f_i| (contact)", C_TRUTH, None, series(&d.truth, t0, |m| norm(&m.contact_force_b_n))) },
            line("EKF |f̂_i|", C_EKF, None, series(&d.estimate, t0, |m| norm(&m.force_i_b_n))),
            line(
                "push reference |f_ref|",
                C_REF,
                DASH_REF,
                series(&d.setpoint, t0, |m| {
                    // The magnitude: at a corner the push turns between two surfaces' normals.
                    let f = m.force_ref_p_n;
                    (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt()
                }),
            ),
        ],
    };
    figure(vec![panel], bands)
}

fn disturbance_figure(d: &Log, t0: u64, bands: &[(f64, f64)]) -> Figure {
    let mut panels = Vec::new();
    for (i, ax) in ["x", "y", "z"].iter().enumerate() {
        panels.push(Panel {
            y_title: format!("force {ax}, world (N)"),
            lines: vec![
                line(&format!("EKF f̂_d,{ax}"), C_EKF, None, series(&d.estimate, t0, |m| m.force_d_w_n[i])),
                line(&format!("true f_d,{ax}"), C_TRUTH, None, series(&d.truth, t0, |m| m.disturbance_force_w_n[i])),
            ],
        });
    }
    for (i, ax) in ["x", "y", "z"].iter().enumerate() {
        panels.push(Panel {
            y_title: format!("torque {ax}, body (N m)"),
            lines: vec![
                line(&format!("EKF τ̂_d,{ax}"), C_EKF, None, series(&d.estimate, t0, |m| m.torque_d_b_nm[i])),
                line(&format!("true τ_d,{ax}"), C_TRUTH, None, series(&d.truth, t0, |m| m.disturbance_torque_b_nm[i])),
            ],
        });
    }
    figure(panels, bands)
}

/// Roll, pitch, yaw (rad) of q_wb = [w, x, y, z] for R = R_z(yaw) R_y(pitch) R_x(roll), the
/// convention of the scenario waypoints (docs/conventions.md). Every term is a product of two
/// components, so q and −q give the same angles.
fn rpy(q: &[f64; 4]) -> [f64; 3] {
    let [w, x, y, z] = *q;
    let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
    let pitch = (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin();
    let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
    [roll, pitch, yaw]
}

/// Removes the ±360° jumps of an angle series (deg) so a yaw through 180° stays one line.
fn unwrap_deg(pts: &mut [(f64, f64)]) {
    let mut offset = 0.0;
    let mut prev: Option<f64> = None;
    for p in pts.iter_mut() {
        if let Some(q) = prev {
            let jump = p.1 + offset - q;
            offset -= 360.0 * (jump / 360.0).round();
        }
        p.1 += offset;
        prev = Some(p.1);
    }
}

fn pose_figure(d: &Log, t0: u64) -> Figure {
    let mut panels = Vec::new();
    for (i, ax) in ["x", "y", "z"].iter().enumerate() {
        panels.push(Panel {
            y_title: format!("position {ax} (m)"),
            lines: vec![
                line(&format!("reference {ax}"), C_REF, DASH_REF, series(&d.setpoint, t0, |m| m.position_w_m[i])),
                line(&format!("true {ax}"), C_TRUTH, None, series(&d.truth, t0, |m| m.position_w_m[i])),
            ],
        });
    }
    for (i, name) in ["roll", "pitch", "yaw"].iter().enumerate() {
        let mut r = series(&d.setpoint, t0, |m| rpy(&m.q_wb)[i].to_degrees());
        let mut t = series(&d.truth, t0, |m| rpy(&m.q_wb)[i].to_degrees());
        unwrap_deg(&mut r);
        unwrap_deg(&mut t);
        // Unwrapped separately, the two can start a turn apart (yaw near ±180°): align them.
        if let (Some(a), Some(b)) = (r.first(), t.first()) {
            let k = 360.0 * ((b.1 - a.1) / 360.0).round();
            t.iter_mut().for_each(|p| p.1 -= k);
        }
        panels.push(Panel { y_title: format!("{name} (deg)"), lines: vec![line(&format!("reference {name}"), C_REF, DASH_REF, r), line(&format!("true {name}"), C_TRUTH, None, t)] });
    }
    figure(panels, &[])
}

fn observers_figure(d: &Log, t0: u64, bands: &[(f64, f64)]) -> Figure {
    let mut panels = Vec::new();
    for (i, ax) in ["x", "y", "z"].iter().enumerate() {
        panels.push(Panel {
            y_title: format!("force {ax}, world (N)"),
            // The momentum observer is the noisiest: drawn first, it hides nothing.
            lines: vec![
                line(&format!("momentum obs. {ax}"), C_MOMENTUM, None, series(&d.estimate, t0, |m| m.momentum_force_w_n[i])),
                line(&format!("EKF f̂_d,{ax}"), C_EKF, None, series(&d.estimate, t0, |m| m.force_d_w_n[i])),
                line(&format!("true f_d,{ax}"), C_TRUTH, None, series(&d.truth, t0, |m| m.disturbance_force_w_n[i])),
            ],
        });
    }
    figure(panels, bands)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rpy_inverts_the_waypoint_convention_and_ignores_the_quaternion_sign() {
        // R_z(30°) R_y(10°) R_x(−20°) as a quaternion: q_z ⊗ q_y ⊗ q_x.
        let (r, p, y) = (-20f64.to_radians(), 10f64.to_radians(), 30f64.to_radians());
        let (cr, sr, cp, sp, cy, sy) = ((r / 2.0).cos(), (r / 2.0).sin(), (p / 2.0).cos(), (p / 2.0).sin(), (y / 2.0).cos(), (y / 2.0).sin());
        let q = [cy * cp * cr + sy * sp * sr, cy * cp * sr - sy * sp * cr, cy * sp * cr + sy * cp * sr, sy * cp * cr - cy * sp * sr];
        for q in [q, q.map(|c| -c)] {
            let a = rpy(&q);
            assert!((a[0] - r).abs() < 1e-12 && (a[1] - p).abs() < 1e-12 && (a[2] - y).abs() < 1e-12, "{a:?}");
        }
    }

    #[test]
    fn a_missing_topic_is_no_data_not_a_failure() {
        // Only the reference was logged: its line is drawn, the others are marked.
        let mut log = Log::default();
        let mut sp = ReferenceSetpoint::default();
        for k in 0..10u64 {
            sp.header.stamp_ns = 1_000_000_000 + k * 5_000_000;
            sp.force_ref_p_n = [0.0, 0.0, -5.0];
            log.setpoint.push((sp.header.stamp_ns, sp));
        }
        let s = svg::render(&force_figure(&log, 1_000_000_000, &[]));
        assert_eq!(s.matches("<polyline").count(), 1);
        assert!(s.contains("EKF |f̂_i| (no data)") && s.contains("true |f_i| (contact) (no data)"));
        // With nothing at all, every panel says so.
        let s = svg::render(&disturbance_figure(&Log::default(), 0, &[]));
        assert_eq!(s.matches(">no data</text>").count(), 6);
        assert!(s.starts_with("<svg") && s.trim_end().ends_with("</svg>"));
    }

    #[test]
    fn virtual_bands_open_and_close_on_the_truth() {
        let mut truth = Vec::new();
        for k in 0..100u64 {
            let on = (20..40).contains(&k) || k >= 90;
            let m = SimTruth { virtual_force_w_n: if on { [0.0, -5.0, 0.0] } else { [0.0; 3] }, ..Default::default() };
            truth.push((k * 10_000_000, m));
        }
        let b = virtual_bands(&truth, 0);
        assert_eq!(b.len(), 2);
        assert!((b[0].0 - 0.2).abs() < 1e-12 && (b[0].1 - 0.4).abs() < 1e-12, "{b:?}");
        assert!((b[1].0 - 0.9).abs() < 1e-12 && (b[1].1 - 0.99).abs() < 1e-12, "{b:?}");
    }

    #[test]
    fn unwrapping_removes_the_turn() {
        let mut v = vec![(0.0, 170.0), (1.0, 179.0), (2.0, -178.0), (3.0, -170.0)];
        unwrap_deg(&mut v);
        assert_eq!(v.iter().map(|p| p.1).collect::<Vec<_>>(), vec![170.0, 179.0, 182.0, 190.0]);
    }
}
