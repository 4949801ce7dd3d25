//! Hand-written SVG line charts for `omav plot`: a figure is a title and a stack of panels
//! sharing one time axis, each panel with its own y axis, ticks, numeric labels, grid and
//! legend, optionally with shaded time bands behind the data. No plotting dependency: the
//! output is plain SVG 1.1 that browsers, Inkscape and image viewers show as it is.
//!
//! Lines are drawn in pixel coordinates (not in a scaled data frame) so that every renderer
//! draws strokes at the intended width. Each line carries its label as `data-label` and a
//! `<title>` (a hover tooltip), and each y tick label sits at its tick's exact pixel height, so
//! a test can map a line's pixels back to data values through the axis labels.

use std::fmt::Write;

/// One line of a panel: (time s, value) points in time order.
pub struct Line {
    pub label: String,
    pub color: &'static str,
    /// SVG `stroke-dasharray`, e.g. "6 4"; None for a solid line.
    pub dash: Option<&'static str>,
    /// Stroke width (px); a wider line underneath stays visible where a thin one covers it.
    pub width: f64,
    pub points: Vec<(f64, f64)>,
}

/// One stacked panel: a y axis and the lines drawn against it.
pub struct Panel {
    /// The y axis title, with its unit, e.g. "force x (N)".
    pub y_title: String,
    /// Drawn in order, so the last line is on top; the legend lists them in the same order.
    pub lines: Vec<Line>,
}

/// A whole figure: panels stacked top to bottom over a shared time axis.
pub struct Figure {
    pub title: String,
    pub subtitle: String,
    pub x_title: String,
    pub panels: Vec<Panel>,
    /// Time intervals (s) shaded behind every panel, e.g. where a virtual disturbance acts.
    pub bands: Vec<(f64, f64)>,
    pub band_label: String,
}

/// Most points kept per line: far more than the plot's pixel width, so nothing visible is lost,
/// while a long 1 kHz log still gives files of a few hundred kB.
pub const MAX_POINTS: usize = 4000;

const WIDTH: f64 = 1000.0;
const LEFT: f64 = 80.0;
const PLOT_W: f64 = 660.0;
const LEGEND_X: f64 = LEFT + PLOT_W + 20.0;
const TOP: f64 = 64.0;
const PANEL_H: f64 = 170.0;
const PANEL_GAP: f64 = 26.0;
const BOTTOM: f64 = 56.0;
const BAND_FILL: &str = "#fff3b0";

/// Keeps at most `max` points (`max` ≥ 2): the samples are cut into `max / 2` buckets of equal
/// count and each bucket keeps its smallest and largest value, in time order. Unlike taking
/// every n-th sample, this keeps spikes (a contact impact, a rejected-measurement jump).
pub fn decimate(points: &[(f64, f64)], max: usize) -> Vec<(f64, f64)> {
    let max = max.max(2);
    if points.len() <= max {
        return points.to_vec();
    }
    let buckets = max / 2;
    let mut out = Vec::with_capacity(max);
    for b in 0..buckets {
        let lo = b * points.len() / buckets;
        let hi = ((b + 1) * points.len() / buckets).max(lo + 1);
        let chunk = &points[lo..hi];
        let (mut imin, mut imax) = (0, 0);
        for (i, p) in chunk.iter().enumerate() {
            if p.1 < chunk[imin].1 {
                imin = i;
            }
            if p.1 > chunk[imax].1 {
                imax = i;
            }
        }
        let (a, c) = if imin <= imax { (imin, imax) } else { (imax, imin) };
        out.push(chunk[a]);
        if c != a {
            out.push(chunk[c]);
        }
    }
    out
}

/// Tick positions covering [lo, hi] at a 1-2-5 step giving about `target` ticks, and the step.
pub fn nice_ticks(lo: f64, hi: f64, target: usize) -> (Vec<f64>, f64) {
    let span = (hi - lo).abs().max(1e-12);
    let raw = span / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let norm = raw / mag;
    let nice = if norm < 1.5 {
        1.0
    } else if norm < 3.0 {
        2.0
    } else if norm < 7.0 {
        5.0
    } else {
        10.0
    };
    let step = nice * mag;
    let mut ticks = Vec::new();
    let mut k = (lo / step).ceil();
    // A small tolerance so the end tick survives rounding (0.1 * 3 > 0.3).
    while k * step <= hi + step * 1e-9 {
        ticks.push(k * step);
        k += 1.0;
    }
    (ticks, step)
}

/// A tick label with just enough decimals for the step (0.25 → 2), and no "-0".
pub fn fmt_tick(v: f64, step: f64) -> String {
    let mut decimals = 0;
    while decimals < 6 {
        let s = step * 10f64.powi(decimals);
        if (s - s.round()).abs() < 1e-6 * s.abs().max(1.0) {
            break;
        }
        decimals += 1;
    }
    let s = format!("{:.*}", decimals as usize, v);
    if s.trim_start_matches('-').chars().all(|c| c == '0' || c == '.') {
        s.trim_start_matches('-').to_string()
    } else {
        s
    }
}

/// Escapes text for SVG/HTML content and attribute values.
pub fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// The data range of a set of lines, padded by 3 % so lines do not run along the frame; a flat
/// or empty range is widened so the axis still has ticks.
fn y_range(lines: &[Line]) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for l in lines {
        for p in &l.points {
            lo = lo.min(p.1);
            hi = hi.max(p.1);
        }
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-9 * hi.abs().max(lo.abs()).max(1.0) {
        let w = (lo.abs() * 0.1).max(1.0);
        return (lo - w, hi + w);
    }
    let pad = 0.03 * (hi - lo);
    (lo - pad, hi + pad)
}

/// Renders the figure as a complete SVG document.
pub fn render(fig: &Figure) -> String {
    // Decimate and drop non-finite samples first: the ranges must see what is drawn.
    let panels: Vec<Vec<Line>> = fig
        .panels
        .iter()
        .map(|p| {
            p.lines
                .iter()
                .map(|l| {
                    let finite: Vec<(f64, f64)> = l.points.iter().copied().filter(|q| q.0.is_finite() && q.1.is_finite()).collect();
                    Line { label: l.label.clone(), color: l.color, dash: l.dash, width: l.width, points: decimate(&finite, MAX_POINTS) }
                })
                .collect()
        })
        .collect();
    let (mut t_lo, mut t_hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for p in &panels {
        for l in p {
            if let (Some(a), Some(b)) = (l.points.first(), l.points.last()) {
                t_lo = t_lo.min(a.0);
                t_hi = t_hi.max(b.0);
            }
        }
    }
    if !t_lo.is_finite() || t_hi - t_lo <= 0.0 {
        (t_lo, t_hi) = (0.0, 1.0);
    }
    let xpix = |t: f64| LEFT + (t - t_lo) / (t_hi - t_lo) * PLOT_W;
    let (x_ticks, x_step) = nice_ticks(t_lo, t_hi, 10);

    let n = panels.len().max(1) as f64;
    let height = TOP + n * PANEL_H + (n - 1.0) * PANEL_GAP + BOTTOM;
    let mut s = String::new();
    let _ = writeln!(s, r#"<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{height}" viewBox="0 0 {WIDTH} {height}" font-family="Helvetica, Arial, sans-serif" font-size="12">"#);
    let _ = writeln!(s, "<title>{}</title>", esc(&fig.title));
    // An opaque background: dark-themed viewers would otherwise show black axes on black.
    let _ = writeln!(s, r#"<rect width="100%" height="100%" fill="white"/>"#);
    let _ = writeln!(s, r#"<text x="{}" y="24" font-size="17" font-weight="bold">{}</text>"#, LEFT, esc(&fig.title));
    let _ = writeln!(s, r##"<text x="{}" y="44" font-size="12" fill="#555">{}</text>"##, LEFT, esc(&fig.subtitle));

    for (pi, (panel, lines)) in fig.panels.iter().zip(&panels).enumerate() {
        let top = TOP + pi as f64 * (PANEL_H + PANEL_GAP);
        let bottom = top + PANEL_H;
        let (y_lo, y_hi) = y_range(lines);
        let ypix = |v: f64| bottom - (v - y_lo) / (y_hi - y_lo) * PANEL_H;
        let _ = writeln!(s, r#"<g class="panel" data-index="{pi}">"#);
        let _ = writeln!(s, r#"<clipPath id="clip{pi}"><rect x="{LEFT}" y="{top}" width="{PLOT_W}" height="{PANEL_H}"/></clipPath>"#);
        for &(a, b) in &fig.bands {
            let (a, b) = (a.max(t_lo), b.min(t_hi));
            if b > a {
                let _ = writeln!(s, r#"<rect x="{:.1}" y="{top}" width="{:.1}" height="{PANEL_H}" fill="{BAND_FILL}"/>"#, xpix(a), xpix(b) - xpix(a));
            }
        }
        // Grid and ticks.
        for &t in &x_ticks {
            let x = xpix(t);
            let _ = writeln!(s, r##"<line x1="{x:.1}" y1="{top}" x2="{x:.1}" y2="{bottom}" stroke="#e4e4e4"/>"##);
            let _ = writeln!(s, r##"<line x1="{x:.1}" y1="{bottom}" x2="{x:.1}" y2="{:.1}" stroke="#333"/>"##, bottom + 4.0);
        }
        let (y_ticks, y_step) = nice_ticks(y_lo, y_hi, 5);
        for &v in &y_ticks {
            let y = ypix(v);
            let _ = writeln!(s, r##"<line x1="{LEFT}" y1="{y:.2}" x2="{:.1}" y2="{y:.2}" stroke="#e4e4e4"/>"##, LEFT + PLOT_W);
            let _ = writeln!(s, r##"<line x1="{:.1}" y1="{y:.2}" x2="{LEFT}" y2="{y:.2}" stroke="#333"/>"##, LEFT - 4.0);
            let _ = writeln!(s, r#"<text class="ytick" x="{:.1}" y="{y:.2}" text-anchor="end" dominant-baseline="central">{}</text>"#, LEFT - 7.0, fmt_tick(v, y_step));
        }
        let _ = writeln!(s, r#"<text x="22" y="{:.1}" text-anchor="middle" transform="rotate(-90 22 {:.1})">{}</text>"#, top + PANEL_H / 2.0, top + PANEL_H / 2.0, esc(&panel.y_title));
        // Data, clipped to the plot area.
        let _ = writeln!(s, r#"<g clip-path="url(#clip{pi})">"#);
        for l in lines.iter().filter(|l| !l.points.is_empty()) {
            let dash = l.dash.map(|d| format!(r#" stroke-dasharray="{d}""#)).unwrap_or_default();
            let _ = write!(s, r#"<polyline data-label="{}" fill="none" stroke="{}" stroke-width="{}" stroke-linejoin="round"{dash} points=""#, esc(&l.label), l.color, l.width);
            for (i, &(t, v)) in l.points.iter().enumerate() {
                let _ = write!(s, "{}{:.1},{:.1}", if i == 0 { "" } else { " " }, xpix(t), ypix(v));
            }
            let _ = writeln!(s, r#""><title>{}</title></polyline>"#, esc(&l.label));
        }
        let _ = writeln!(s, "</g>");
        if lines.iter().all(|l| l.points.is_empty()) {
            let _ = writeln!(s, r##"<text x="{:.1}" y="{:.1}" text-anchor="middle" font-size="16" fill="#999">no data</text>"##, LEFT + PLOT_W / 2.0, top + PANEL_H / 2.0);
        }
        let _ = writeln!(s, r##"<rect x="{LEFT}" y="{top}" width="{PLOT_W}" height="{PANEL_H}" fill="none" stroke="#333"/>"##);
        // Legend, beside the plot so it never hides data.
        let mut ly = top + 12.0;
        for l in lines {
            let dash = l.dash.map(|d| format!(r#" stroke-dasharray="{d}""#)).unwrap_or_default();
            let _ = writeln!(s, r#"<line x1="{LEGEND_X}" y1="{ly}" x2="{}" y2="{ly}" stroke="{}" stroke-width="2"{dash}/>"#, LEGEND_X + 26.0, l.color);
            let (text, fill) = if l.points.is_empty() { (format!("{} (no data)", l.label), "#999") } else { (l.label.clone(), "#222") };
            let _ = writeln!(s, r#"<text x="{}" y="{ly}" dominant-baseline="central" fill="{fill}">{}</text>"#, LEGEND_X + 32.0, esc(&text));
            ly += 18.0;
        }
        if !fig.bands.is_empty() {
            let _ = writeln!(s, r##"<rect x="{LEGEND_X}" y="{}" width="26" height="12" fill="{BAND_FILL}" stroke="#d8c870"/>"##, ly - 6.0);
            let _ = writeln!(s, r#"<text x="{}" y="{ly}" dominant-baseline="central">{}</text>"#, LEGEND_X + 32.0, esc(&fig.band_label));
        }
        let _ = writeln!(s, "</g>");
    }
    // The shared time axis: numeric labels under the last panel only.
    let last_bottom = TOP + n * PANEL_H + (n - 1.0) * PANEL_GAP;
    for &t in &x_ticks {
        let _ = writeln!(s, r#"<text class="xtick" x="{:.1}" y="{:.1}" text-anchor="middle">{}</text>"#, xpix(t), last_bottom + 18.0, fmt_tick(t, x_step));
    }
    let _ = writeln!(s, r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">{}</text>"#, LEFT + PLOT_W / 2.0, last_bottom + 42.0, esc(&fig.x_title));
    s.push_str("</svg>\n");
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimation_keeps_the_spike_and_the_bound() {
        let mut pts: Vec<(f64, f64)> = (0..100_000).map(|i| (i as f64 * 1e-3, 0.0)).collect();
        pts[54_321].1 = 7.5;
        pts[12_345].1 = -3.0;
        let d = decimate(&pts, 4000);
        assert!(d.len() <= 4000);
        assert!(d.iter().any(|p| p.1 == 7.5) && d.iter().any(|p| p.1 == -3.0));
        assert!(d.windows(2).all(|w| w[0].0 <= w[1].0), "time order");
    }

    #[test]
    fn ticks_are_round_and_cover_the_range() {
        let (t, step) = nice_ticks(-0.15, 5.15, 5);
        assert_eq!(step, 1.0);
        assert_eq!(t, vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(fmt_tick(0.25, 0.25), "0.25");
        // One decimal for a 0.5 step, like its neighbours 0.5 and 1.0; rounding noise is no "-0".
        assert_eq!(fmt_tick(-0.0, 0.5), "0.0");
        assert_eq!(fmt_tick(-1e-17, 1.0), "0");
        assert_eq!(fmt_tick(3.0, 1.0), "3");
    }
}
