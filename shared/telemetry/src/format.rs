//! The line formats: one JSON object a line (stderr off a terminal, and the log file) and the
//! human line (stderr on a terminal, and what `omav logs` prints). Both are written here, not by
//! tracing-subscriber's stock formatters, for one reason: the process's identity must be on every
//! line from every thread, and a span is entered per thread, so the stock formatters would show it
//! only on the thread that called `init`. The human line is rendered from the same view of an event
//! whether it comes live from tracing or back from a JSON file, so the two look the same.

use std::fmt;
use std::sync::Arc;
use std::time::{SystemTime, UNIX_EPOCH};

use serde_json::Value;
use tracing::field::{Field, Visit};
use tracing::{Event, Subscriber};
use tracing_subscriber::fmt::format::Writer;
use tracing_subscriber::fmt::{FmtContext, FormatEvent, FormatFields, FormattedFields};
use tracing_subscriber::registry::LookupSpan;

/// The process's identity, written on every line.
#[derive(Debug)]
pub(crate) struct Ident {
    service: String,
    pid: u32,
    restart: u32,
    /// `"service":..,"namespace":..,"pid":..,"restart":..` once, rather than escaped per event.
    json: String,
}

impl Ident {
    pub(crate) fn new(service: &str, namespace: &str, pid: u32, restart: u32) -> Self {
        let json = format!("\"service\":{},\"namespace\":{},\"pid\":{pid},\"restart\":{restart}", json_str(service), json_str(namespace));
        Self { service: service.to_owned(), pid, restart, json }
    }
}

fn json_str(s: &str) -> String {
    // Serialising a &str cannot fail; the fallback only keeps this panic-free.
    serde_json::to_string(s).unwrap_or_else(|_| String::from("\"\""))
}

/// The event formatter of both fmt layers `init` installs.
pub(crate) struct EventFormat {
    pub(crate) json: bool,
    pub(crate) ident: Arc<Ident>,
}

impl<S, N> FormatEvent<S, N> for EventFormat
where
    S: Subscriber + for<'a> LookupSpan<'a>,
    N: for<'a> FormatFields<'a> + 'static,
{
    fn format_event(&self, ctx: &FmtContext<'_, S, N>, mut writer: Writer<'_>, event: &Event<'_>) -> fmt::Result {
        let timestamp = format_timestamp(SystemTime::now());
        let meta = event.metadata();
        let mut fields = FieldVisitor(Vec::new());
        event.record(&mut fields);
        // Span fields were stored as JSON (the layers format span fields with `JsonFields`); the
        // root span is left out: everything it holds is in `Ident` already.
        let mut spans: Vec<(&'static str, Value)> = Vec::new();
        if let Some(scope) = ctx.event_scope() {
            for span in scope.from_root() {
                let m = span.metadata();
                if m.name() == crate::ROOT_SPAN && m.target() == "omav_telemetry" {
                    continue;
                }
                let ext = span.extensions();
                let v = match ext.get::<FormattedFields<N>>() {
                    Some(f) if !f.fields.is_empty() => serde_json::from_str(&f.fields).unwrap_or_else(|_| Value::String(f.fields.clone())),
                    _ => Value::Null,
                };
                spans.push((m.name(), v));
            }
        }
        let level = meta.level().as_str();
        if self.json {
            write!(writer, "{{\"timestamp\":\"{timestamp}\",\"level\":\"{level}\",{},\"target\":{},\"fields\":{{", self.ident.json, json_str(meta.target()))?;
            for (i, (k, v)) in fields.0.iter().enumerate() {
                write!(writer, "{}{}:{}", if i == 0 { "" } else { "," }, json_str(k), v)?;
            }
            writer.write_char('}')?;
            if !spans.is_empty() {
                writer.write_str(",\"spans\":[")?;
                for (i, (name, v)) in spans.iter().enumerate() {
                    write!(writer, "{}{{\"name\":{}", if i == 0 { "" } else { "," }, json_str(name))?;
                    if let Value::Object(o) = v {
                        for (k, v) in o {
                            write!(writer, ",{}:{}", json_str(k), v)?;
                        }
                    } else if !v.is_null() {
                        write!(writer, ",\"fields\":{v}")?;
                    }
                    writer.write_char('}')?;
                }
                writer.write_char(']')?;
            }
            writer.write_str("}\n")
        } else {
            let message = fields.0.iter().find(|(k, _)| *k == "message").and_then(|(_, v)| v.as_str()).unwrap_or("");
            let line = Line {
                timestamp: &timestamp,
                level,
                service: &self.ident.service,
                pid: Some(u64::from(self.ident.pid)),
                restart: u64::from(self.ident.restart),
                spans: spans.iter().map(|(n, v)| (*n, v)).collect(),
                target: meta.target(),
                message,
                fields: fields.0.iter().filter(|(k, _)| *k != "message").map(|(k, v)| (*k, v)).collect(),
            };
            render_human(&mut writer, &line)?;
            writer.write_char('\n')
        }
    }
}

/// Collects an event's fields in the order they were written.
struct FieldVisitor(Vec<(&'static str, Value)>);

impl Visit for FieldVisitor {
    fn record_f64(&mut self, field: &Field, value: f64) {
        // NaN and infinities have no JSON number: keep them readable as strings.
        let v = serde_json::Number::from_f64(value).map_or_else(|| Value::String(value.to_string()), Value::Number);
        self.0.push((field.name(), v));
    }
    fn record_i64(&mut self, field: &Field, value: i64) {
        self.0.push((field.name(), Value::from(value)));
    }
    fn record_u64(&mut self, field: &Field, value: u64) {
        self.0.push((field.name(), Value::from(value)));
    }
    fn record_bool(&mut self, field: &Field, value: bool) {
        self.0.push((field.name(), Value::Bool(value)));
    }
    fn record_str(&mut self, field: &Field, value: &str) {
        self.0.push((field.name(), Value::String(value.to_owned())));
    }
    fn record_error(&mut self, field: &Field, value: &(dyn std::error::Error + 'static)) {
        self.0.push((field.name(), Value::String(value.to_string())));
    }
    fn record_debug(&mut self, field: &Field, value: &dyn fmt::Debug) {
        // `message` arrives here as fmt::Arguments, whose Debug is its Display.
        self.0.push((field.name(), Value::String(format!("{value:?}"))));
    }
}

/// One event as the human line shows it, borrowed from a live event or a parsed JSON line.
pub(crate) struct Line<'a> {
    pub(crate) timestamp: &'a str,
    pub(crate) level: &'a str,
    pub(crate) service: &'a str,
    pub(crate) pid: Option<u64>,
    pub(crate) restart: u64,
    pub(crate) spans: Vec<(&'a str, &'a Value)>,
    pub(crate) target: &'a str,
    pub(crate) message: &'a str,
    pub(crate) fields: Vec<(&'a str, &'a Value)>,
}

/// `TIME LEVEL service[pid]#restart span{k=v}:target: message k=v ...` (`#restart` only after a
/// restart). One line whatever the message holds: control characters are escaped.
pub(crate) fn render_human(out: &mut impl fmt::Write, l: &Line<'_>) -> fmt::Result {
    write!(out, "{} {:>5} {}", l.timestamp, l.level, l.service)?;
    if let Some(pid) = l.pid {
        write!(out, "[{pid}]")?;
    }
    if l.restart > 0 {
        write!(out, "#{}", l.restart)?;
    }
    out.write_char(' ')?;
    for (name, v) in &l.spans {
        out.write_str(name)?;
        if let Value::Object(o) = v {
            out.write_char('{')?;
            for (i, (k, v)) in o.iter().enumerate() {
                if i > 0 {
                    out.write_char(' ')?;
                }
                write!(out, "{k}=")?;
                write_value(out, v)?;
            }
            out.write_char('}')?;
        }
        out.write_char(':')?;
    }
    write!(out, "{}: ", l.target)?;
    write_escaped(out, l.message)?;
    for (k, v) in &l.fields {
        write!(out, " {k}=")?;
        write_value(out, v)?;
    }
    Ok(())
}

/// A field's value: a plain word as it is, any other string JSON-quoted (so `a=b c` cannot be
/// misread), anything else as compact JSON.
fn write_value(out: &mut impl fmt::Write, v: &Value) -> fmt::Result {
    match v {
        Value::String(s) if !s.is_empty() && !s.chars().any(|c| c.is_whitespace() || c.is_control() || c == '=' || c == '"') => out.write_str(s),
        Value::String(s) => out.write_str(&json_str(s)),
        other => write!(out, "{other}"),
    }
}

fn write_escaped(out: &mut impl fmt::Write, s: &str) -> fmt::Result {
    for c in s.chars() {
        if c.is_control() {
            write!(out, "{}", c.escape_default())?;
        } else {
            out.write_char(c)?;
        }
    }
    Ok(())
}

/// RFC 3339 in UTC with microseconds, always the same width (`2026-12-16T09:45:04.123456Z`), so
/// that the lines of one file also sort as text. A time before 1970 (a badly set clock) is written
/// as the epoch rather than refused.
pub fn format_timestamp(t: SystemTime) -> String {
    let d = t.duration_since(UNIX_EPOCH).unwrap_or_default();
    let secs = d.as_secs();
    let (days, sod) = (secs / 86_400, secs % 86_400);
    let (y, m, day) = civil_from_days(days as i64);
    format!("{y:04}-{m:02}-{day:02}T{:02}:{:02}:{:02}.{:06}Z", sod / 3600, sod / 60 % 60, sod % 60, d.subsec_micros())
}

/// Nanoseconds since the Unix epoch of an RFC 3339 time (`YYYY-MM-DDTHH:MM:SS[.frac]` then `Z` or
/// `±HH:MM`; `t`, `z` and a space for `T` accepted too). `None` if it is not one.
pub fn parse_timestamp(s: &str) -> Option<i128> {
    let b = s.as_bytes();
    let num = |r: std::ops::Range<usize>| -> Option<i64> { b.get(r.clone()).filter(|d| d.iter().all(u8::is_ascii_digit)).and_then(|_| s.get(r)).and_then(|d| d.parse().ok()) };
    if b.len() < 20 || b[4] != b'-' || b[7] != b'-' || !matches!(b[10], b'T' | b't' | b' ') || b[13] != b':' || b[16] != b':' {
        return None;
    }
    let (y, mo, d, h, mi, se) = (num(0..4)?, num(5..7)?, num(8..10)?, num(11..13)?, num(14..16)?, num(17..19)?);
    if !(1..=12).contains(&mo) || !(1..=31).contains(&d) || h > 23 || mi > 59 || se > 60 {
        return None;
    }
    let mut i = 19;
    let mut frac_ns: i128 = 0;
    if b[i] == b'.' {
        i += 1;
        let start = i;
        while i < b.len() && b[i].is_ascii_digit() {
            if i - start < 9 {
                frac_ns = frac_ns * 10 + i128::from(b[i] - b'0');
            }
            i += 1;
        }
        let digits = (i - start).min(9);
        if digits == 0 {
            return None;
        }
        frac_ns *= 10i128.pow(9 - digits as u32);
    }
    let offset_s: i64 = match b.get(i..) {
        Some(b"Z") | Some(b"z") => 0,
        Some([sign @ (b'+' | b'-'), _, _, b':', _, _]) => {
            let (oh, om) = (num(i + 1..i + 3)?, num(i + 4..i + 6)?);
            let o = oh * 3600 + om * 60;
            if *sign == b'+' {
                o
            } else {
                -o
            }
        }
        _ => return None,
    };
    let secs = days_from_civil(y, mo, d) * 86_400 + h * 3600 + mi * 60 + se - offset_s;
    Some(i128::from(secs) * 1_000_000_000 + frac_ns)
}

// Howard Hinnant's civil calendar algorithms (proleptic Gregorian, days since 1970-01-01).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = (if mp < 10 { mp + 3 } else { mp - 9 }) as u32;
    (yoe + era * 400 + i64::from(m <= 2), m, d)
}

fn days_from_civil(y: i64, m: i64, d: i64) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y.rem_euclid(400);
    let mp = if m > 2 { m - 3 } else { m + 9 };
    let doy = (153 * mp + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn timestamps_round_trip_and_have_one_width() {
        let t = UNIX_EPOCH + Duration::new(1_797_414_304, 123_456_789);
        let s = format_timestamp(t);
        assert_eq!(s, "2026-12-16T09:45:04.123456Z");
        assert_eq!(parse_timestamp(&s), Some(1_797_414_304_123_456_000));
        assert_eq!(format_timestamp(UNIX_EPOCH), "1970-01-01T00:00:00.000000Z");
        assert_eq!(format_timestamp(UNIX_EPOCH + Duration::from_secs(951_782_400)), "2000-02-29T00:00:00.000000Z");
        // Every day for ~300 years round-trips through the two calendar functions.
        for days in (-40_000..80_000).step_by(7) {
            let (y, m, d) = civil_from_days(days);
            assert_eq!(days_from_civil(y, i64::from(m), i64::from(d)), days);
        }
    }

    #[test]
    fn parse_takes_other_precisions_and_offsets() {
        let base = parse_timestamp("2026-12-16T09:45:04Z").unwrap();
        assert_eq!(parse_timestamp("2026-12-16T09:45:04.5Z"), Some(base + 500_000_000));
        assert_eq!(parse_timestamp("2026-12-16T09:45:04.123456789123Z"), Some(base + 123_456_789));
        assert_eq!(parse_timestamp("2026-12-16T10:45:04+01:00"), Some(base));
        assert_eq!(parse_timestamp("2026-12-16T08:15:04-01:30"), Some(base));
        for bad in [
            "",
            "2026-12-16",
            "2026-13-16T09:45:04Z",
            "2026-12-16T09:45:04",
            "2026-12-16T09:45:04.Z",
            "2026-12-16T09:45:04+0100",
            "2026-12-16T09:45:0xZ",
            "2026-12-16T09:45:04Zjunk",
            "２026-12-16T09:45:04Z",
        ] {
            assert_eq!(parse_timestamp(bad), None, "{bad}");
        }
    }

    #[test]
    fn human_line_is_one_line_and_unambiguous() {
        let (a, b, c, span) = (Value::from(3), Value::from("two words"), Value::from("eth0"), serde_json::json!({"link": "eth0"}));
        let l = Line {
            timestamp: "T",
            level: "WARN",
            service: "control",
            pid: Some(42),
            restart: 2,
            spans: vec![("bringup", &span)],
            target: "omav::link",
            message: "link down\nagain",
            fields: vec![("n", &a), ("why", &b), ("dev", &c)],
        };
        let mut s = String::new();
        render_human(&mut s, &l).unwrap();
        assert_eq!(s, "T  WARN control[42]#2 bringup{link=eth0}:omav::link: link down\\nagain n=3 why=\"two words\" dev=eth0");
    }

    #[test]
    fn ident_is_escaped_json() {
        let i = Ident::new("con\"trol", "ns", 7, 1);
        let v: Value = serde_json::from_str(&format!("{{{}}}", i.json)).unwrap();
        assert_eq!(v["service"], "con\"trol");
        assert_eq!(v["pid"], 7);
        assert_eq!(v["restart"], 1);
    }
}
