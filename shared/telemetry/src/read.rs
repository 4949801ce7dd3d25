//! Reading a run directory's logs back for `omav logs NAMESPACE [--service S]`: every service
//! appends its JSON lines to `<service>.log` (its restarts to the same file), so a run is read by
//! merging the files on their timestamps. A service killed mid-write leaves a torn last line, and a
//! hand-edited file may hold anything: such lines are counted and named at the end, never fatal.

use std::io::Write;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use serde_json::Value;

use crate::format::{parse_timestamp, render_human, Line};
use crate::TelemetryError;

/// How many bad lines are named individually in the closing report; the rest are only counted.
const BAD_LINES_NAMED: usize = 5;

/// Prints the `*.log` JSON-lines files of run directory `dir` (only `<service>.log` when `service`
/// is given) to `out` as human lines, merged in timestamp order (ties keep file-name, then line,
/// order). Lines that are not a JSON object with an RFC 3339 `timestamp` are skipped and reported
/// on a closing `-- N unreadable lines skipped: file:line, ...` line. Returns how many events were
/// printed.
pub fn read_logs(dir: &Path, service: Option<&str>, out: &mut impl Write) -> Result<usize, TelemetryError> {
    let files = log_files(dir, service)?;
    let mut events: Vec<(i128, Record)> = Vec::new();
    let mut bad: Vec<(String, usize)> = Vec::new();
    let mut bad_count = 0usize;
    for path in &files {
        let bytes = std::fs::read(path).map_err(|source| TelemetryError::Read { path: path.clone(), source })?;
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        for (i, raw) in bytes.split(|&b| b == b'\n').enumerate() {
            if raw.iter().all(u8::is_ascii_whitespace) {
                continue;
            }
            let parsed = serde_json::from_slice::<Record>(raw).ok().and_then(|r| Some((parse_timestamp(&r.timestamp)?, r)));
            match parsed {
                Some(e) => events.push(e),
                None => {
                    bad_count += 1;
                    if bad.len() < BAD_LINES_NAMED {
                        bad.push((name.clone(), i + 1));
                    }
                }
            }
        }
    }
    // Stable: equal timestamps keep file then line order.
    events.sort_by_key(|(ts, _)| *ts);
    let mut line = String::new();
    for (_, v) in &events {
        line.clear();
        render_record(&mut line, v).map_err(|_| TelemetryError::Write(std::io::Error::other("formatting failed")))?;
        line.push('\n');
        out.write_all(line.as_bytes()).map_err(TelemetryError::Write)?;
    }
    if bad_count > 0 {
        let named: Vec<String> = bad.iter().map(|(f, l)| format!("{f}:{l}")).collect();
        let more = if bad_count > named.len() { ", ..." } else { "" };
        writeln!(out, "-- {bad_count} unreadable line{} skipped: {}{more}", if bad_count == 1 { "" } else { "s" }, named.join(", ")).map_err(TelemetryError::Write)?;
    }
    out.flush().map_err(TelemetryError::Write)?;
    Ok(events.len())
}

fn log_files(dir: &Path, service: Option<&str>) -> Result<Vec<PathBuf>, TelemetryError> {
    let read_err = |source| TelemetryError::Read { path: dir.to_path_buf(), source };
    if let Some(s) = service {
        let path = dir.join(format!("{s}.log"));
        // A name with a separator would reach outside the run directory: it names no service.
        if s.is_empty() || s.contains('/') || !path.is_file() {
            // Tell a missing directory apart from a missing service.
            std::fs::metadata(dir).map_err(read_err)?;
            return Err(TelemetryError::NoSuchService { service: s.to_owned(), dir: dir.to_path_buf() });
        }
        return Ok(vec![path]);
    }
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(read_err)? {
        let path = entry.map_err(read_err)?.path();
        if path.extension().is_some_and(|e| e == "log") && path.is_file() {
            files.push(path);
        }
    }
    files.sort();
    Ok(files)
}

/// One line of a log file, as `format.rs` writes it. Fields are kept in the order they were
/// written (the message first, then the event's fields as the code lists them), which a
/// `serde_json::Value` would sort. Everything but the timestamp may be missing: it is shown as `?`,
/// the timestamp being enough to place the line.
#[derive(Deserialize)]
struct Record {
    timestamp: String,
    level: Option<String>,
    service: Option<String>,
    pid: Option<u64>,
    restart: Option<u64>,
    target: Option<String>,
    #[serde(default)]
    fields: Ordered,
    #[serde(default)]
    spans: Vec<Ordered>,
}

/// A JSON object's members in file order.
#[derive(Default)]
struct Ordered(Vec<(String, Value)>);

impl<'de> Deserialize<'de> for Ordered {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = Ordered;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("a JSON object")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(self, mut map: A) -> Result<Ordered, A::Error> {
                let mut members = Vec::new();
                while let Some(kv) = map.next_entry::<String, Value>()? {
                    members.push(kv);
                }
                Ok(Ordered(members))
            }
        }
        d.deserialize_map(V)
    }
}

fn render_record(out: &mut String, r: &Record) -> std::fmt::Result {
    fn s(o: &Option<String>) -> &str {
        o.as_deref().unwrap_or("?")
    }
    // A span is stored as {"name": .., fields..}; the human line wants the fields apart.
    let spans: Vec<(&str, Value)> = r
        .spans
        .iter()
        .map(|sp| {
            let name = sp.0.iter().find(|(k, _)| k == "name").and_then(|(_, v)| v.as_str()).unwrap_or("?");
            (name, Value::Object(sp.0.iter().filter(|(k, _)| k != "name").map(|(k, v)| (k.clone(), v.clone())).collect()))
        })
        .collect();
    let line = Line {
        timestamp: &r.timestamp,
        level: s(&r.level),
        service: s(&r.service),
        pid: r.pid,
        restart: r.restart.unwrap_or(0),
        spans: spans.iter().map(|(n, v)| (*n, v)).collect(),
        target: s(&r.target),
        message: r.fields.0.iter().find(|(k, _)| k == "message").and_then(|(_, v)| v.as_str()).unwrap_or(""),
        fields: r.fields.0.iter().filter(|(k, _)| k != "message").map(|(k, v)| (k.as_str(), v)).collect(),
    };
    render_human(out, &line)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use std::sync::atomic::{AtomicU32, Ordering};

    /// A directory under the system temp dir, removed on drop (no tempfile crate in the tree).
    pub(crate) struct TempDir(PathBuf);

    impl TempDir {
        pub(crate) fn new(tag: &str) -> Self {
            static N: AtomicU32 = AtomicU32::new(0);
            let p = std::env::temp_dir().join(format!("omav-telemetry-{tag}-{}-{}", std::process::id(), N.fetch_add(1, Ordering::Relaxed)));
            let _ = std::fs::remove_dir_all(&p);
            std::fs::create_dir_all(&p).unwrap();
            Self(p)
        }
        pub(crate) fn path(&self) -> &Path {
            &self.0
        }
    }

    impl Drop for TempDir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    fn rec(ts: &str, service: &str, pid: u32, restart: u32, msg: &str) -> String {
        format!(r#"{{"timestamp":"{ts}","level":"INFO","service":"{service}","namespace":"ns","pid":{pid},"restart":{restart},"target":"omav::{service}","fields":{{"message":"{msg}","n":1}}}}"#)
    }

    #[test]
    fn merges_files_by_time_and_counts_bad_lines() {
        let d = TempDir::new("merge");
        let control = [
            rec("2026-12-16T09:00:00.000001Z", "control", 10, 0, "c1"),
            rec("2026-12-16T09:00:00.000003Z", "control", 10, 0, "c2"),
            "not json".into(),
            rec("2026-12-16T09:00:00.000005Z", "control", 11, 1, "c3 after restart"),
        ];
        std::fs::write(d.path().join("control.log"), control.join("\n") + "\n").unwrap();
        // A torn last line (killed mid-write) and a record without a timestamp.
        let est = [
            rec("2026-12-16T09:00:00.000002Z", "estimator", 20, 0, "e1"),
            r#"{"level":"INFO"}"#.into(),
            rec("2026-12-16T10:00:00.000004+01:00", "estimator", 20, 0, "e2"),
            r#"{"timestamp":"2026-12-16T09:00:00.000006Z","lev"#.into(),
        ];
        std::fs::write(d.path().join("estimator.log"), est.join("\n")).unwrap();
        std::fs::write(d.path().join("notes.txt"), "ignored").unwrap();

        let mut out = Vec::new();
        assert_eq!(read_logs(d.path(), None, &mut out).unwrap(), 5);
        let text = String::from_utf8(out).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 6, "{text}");
        let order: Vec<&str> = lines[..5].iter().map(|l| l.split(": ").nth(1).unwrap().split(" n=").next().unwrap()).collect();
        assert_eq!(order, ["c1", "e1", "c2", "e2", "c3 after restart"]);
        assert_eq!(lines[0], "2026-12-16T09:00:00.000001Z  INFO control[10] omav::control: c1 n=1");
        assert!(lines[4].starts_with("2026-12-16T09:00:00.000005Z  INFO control[11]#1 omav::control: "), "{}", lines[4]);
        assert_eq!(lines[5], "-- 3 unreadable lines skipped: control.log:3, estimator.log:2, estimator.log:4");

        let mut out = Vec::new();
        assert_eq!(read_logs(d.path(), Some("estimator"), &mut out).unwrap(), 2);
        let text = String::from_utf8(out).unwrap();
        assert!(text.lines().all(|l| l.contains("estimator") || l.starts_with("-- 2 unreadable")), "{text}");
    }

    #[test]
    fn spans_and_odd_records_render() {
        let d = TempDir::new("spans");
        let line = r#"{"timestamp":"2026-12-16T09:00:00.000001Z","level":"WARN","service":"wire","pid":3,"restart":0,"target":"omav_wire","fields":{"message":"link down","why":"no carrier"},"spans":[{"name":"bringup","link":"eth0"}]}"#;
        let bare = r#"{"timestamp":"2026-12-16T09:00:00.000002Z"}"#;
        std::fs::write(d.path().join("wire.log"), format!("{line}\n{bare}\n")).unwrap();
        let mut out = Vec::new();
        assert_eq!(read_logs(d.path(), None, &mut out).unwrap(), 2);
        assert_eq!(String::from_utf8(out).unwrap(), "2026-12-16T09:00:00.000001Z  WARN wire[3] bringup{link=eth0}:omav_wire: link down why=\"no carrier\"\n2026-12-16T09:00:00.000002Z     ? ? ?: \n");
    }

    #[test]
    fn missing_things_are_errors_not_panics() {
        let d = TempDir::new("missing");
        let mut out = Vec::new();
        assert_eq!(read_logs(d.path(), None, &mut out).unwrap(), 0);
        assert!(out.is_empty());
        assert!(matches!(read_logs(d.path(), Some("control"), &mut out), Err(TelemetryError::NoSuchService { .. })));
        assert!(matches!(read_logs(d.path(), Some("../etc/passwd"), &mut out), Err(TelemetryError::NoSuchService { .. })));
        assert!(matches!(read_logs(&d.path().join("nope"), None, &mut out), Err(TelemetryError::Read { .. })));
        assert!(matches!(read_logs(&d.path().join("nope"), Some("control"), &mut out), Err(TelemetryError::Read { .. })));
    }

    #[test]
    fn a_closed_output_is_a_write_error() {
        struct Closed;
        impl Write for Closed {
            fn write(&mut self, _: &[u8]) -> std::io::Result<usize> {
                Err(std::io::ErrorKind::BrokenPipe.into())
            }
            fn flush(&mut self) -> std::io::Result<()> {
                Ok(())
            }
        }
        let d = TempDir::new("closed");
        std::fs::write(d.path().join("a.log"), rec("2026-12-16T09:00:00Z", "a", 1, 0, "x")).unwrap();
        assert!(matches!(read_logs(d.path(), None, &mut Closed), Err(TelemetryError::Write(_))));
    }
}
