//! Process logging for every OMAV service. Each process calls [`init`] once at start: it installs a
//! `tracing` subscriber that writes to stderr (human-readable on a terminal, JSON lines otherwise,
//! see [`Format`]) and, when the supervisor gives it a run directory, appends JSON lines to
//! `<run dir>/<service>.log`; it routes iceoryx2's own log into the same events; and it stamps every
//! line with the process's identity (service, namespace, pid, restart) so that lines from many
//! processes, and from the restarts of one, can be merged and told apart. [`RateLimit`] and
//! [`log_limited!`] keep transition logs (a flapping link, a toggling health flag) from flooding
//! the log, and [`read_logs`] is what `omav logs NAMESPACE` prints a run directory with.
//!
//! Writing is synchronous (no background thread, no buffer to lose on a crash): by design the
//! services log transitions, not every tick, so a blocking `write(2)` per event is cheap, and a
//! line is on disk before the process can die of whatever it reported.
//!
//! A JSON line (stderr when JSON, and always the file) is one object, keys in this order:
//! `{"timestamp":"2026-12-16T09:45:04.123456Z","level":"WARN","service":"control","namespace":"ns",
//! "pid":4242,"restart":0,"target":"omav_services::control","fields":{"message":"link down",...},
//! "spans":[{"name":"bringup","link":"eth0"}]}` (`spans` only inside spans other than the root).
//! The human line is `TIME LEVEL service[pid]#restart span{k=v}:target: message k=v ...`.

mod format;
mod iceoryx;
mod ratelimit;
mod read;

use std::fs::{File, OpenOptions};
use std::io::IsTerminal;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use tracing_subscriber::filter::{EnvFilter, LevelFilter};
use tracing_subscriber::fmt::format::JsonFields;
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;

pub use format::{format_timestamp, parse_timestamp};
pub use ratelimit::{Allowed, RateLimit};
pub use read::read_logs;

// The macros below name tracing through this path so that a crate using them needs no direct
// dependency on tracing of its own.
#[doc(hidden)]
pub use tracing as __tracing;

/// Target of the events forwarded from iceoryx2's logger (filter them with `RUST_LOG=iceoryx2=...`).
pub const ICEORYX2_TARGET: &str = "iceoryx2";
/// Name of the root span entered by [`init`] for the life of the process.
pub const ROOT_SPAN: &str = "process";

/// How lines on stderr look. The log file, when there is one, is always JSON lines.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Format {
    /// Human-readable when stderr is a terminal and `JOURNAL_STREAM` is not set; JSON lines
    /// otherwise. Not a terminal means a pipe or a file: the supervisor (which reads its children's
    /// stderr line by line), journald, or a CI log, all of which a program reads, and a program
    /// wants one parseable object a line. `JOURNAL_STREAM` wins over a terminal because under
    /// systemd stderr is the journal even when a tool makes it look like a tty.
    #[default]
    Auto,
    /// `TIME LEVEL service[pid] spans: target: message key=value ...`, one line an event.
    Human,
    /// One JSON object a line, the same as the log file.
    Json,
}

impl Format {
    /// Whether this format writes JSON, given the environment `Auto` looks at. Pure, so that the
    /// choice is tested without a terminal.
    pub fn is_json(self, journal_stream: bool, stderr_is_terminal: bool) -> bool {
        match self {
            Format::Human => false,
            Format::Json => true,
            Format::Auto => journal_stream || !stderr_is_terminal,
        }
    }
}

/// What [`init`] needs to know about the process.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LogOptions {
    /// The service's name as the manifest spells it (`control`, `estimator`, ...); also the log
    /// file's stem, which is how `omav logs --service` finds it.
    pub service: String,
    /// The run's namespace (the iceoryx2 prefix all its services share).
    pub namespace: String,
    /// This process's id (`std::process::id()`): tells the restarts of a service apart in its file.
    pub pid: u32,
    /// The supervisor's restart count for this service (0: first start).
    pub restart: u32,
    /// How stderr lines look.
    pub format: Format,
    /// A JSON-lines file to append to as well (the supervisor passes `<run dir>/<service>.log`).
    pub file: Option<PathBuf>,
}

impl LogOptions {
    /// Options for `service` in `namespace` with this process's pid, restart 0, `Format::Auto`
    /// and no file.
    pub fn new(service: impl Into<String>, namespace: impl Into<String>) -> Self {
        Self { service: service.into(), namespace: namespace.into(), pid: std::process::id(), restart: 0, format: Format::Auto, file: None }
    }
}

/// Everything that can go wrong in this crate. Nothing here panics; each failure is one of these.
#[derive(Debug, thiserror::Error)]
pub enum TelemetryError {
    /// A global `tracing` subscriber is already installed: [`init`] was called twice, or another
    /// library installed one first. The existing subscriber stays in place.
    #[error("a global tracing subscriber is already installed: {0}")]
    AlreadyInitialized(String),
    /// The log file could not be opened for appending. A symlink at `path` gives `ELOOP`
    /// (refused on purpose: a run directory is writable by the run, and a planted symlink must not
    /// make a service append to, say, a config file).
    #[error("cannot open log file {}: {source}", path.display())]
    OpenLogFile {
        /// The file that was to be opened.
        path: PathBuf,
        /// What `open(2)` said.
        source: std::io::Error,
    },
    /// A run directory or one of its log files could not be read.
    #[error("cannot read {}: {source}", path.display())]
    Read {
        /// The directory or file.
        path: PathBuf,
        /// What the read said.
        source: std::io::Error,
    },
    /// `--service S` was asked for but the run directory has no `S.log`.
    #[error("no log for service {service:?} in {}", dir.display())]
    NoSuchService {
        /// The service asked for.
        service: String,
        /// The run directory looked in.
        dir: PathBuf,
    },
    /// Writing the merged log to the output failed (a closed pipe, a full disk).
    #[error("cannot write the log: {0}")]
    Write(#[source] std::io::Error),
}

/// Keeps the root span entered; drop it only when the process ends (keep it in `main`). It is not
/// `Send`: entering a span is per thread. Threads other than the one that called [`init`] still
/// get the process's identity on every line (the formatter writes it, not the span), and may enter
/// [`LogGuard::span`] themselves so that their own spans nest below the root.
#[must_use = "dropping the guard exits the process's root span"]
pub struct LogGuard {
    root: tracing::Span,
    _entered: tracing::span::EnteredSpan,
    json: bool,
    iceoryx_routed: bool,
    /// The stderr writer's thread: dropped last, it writes out what is still queued.
    _stderr: tracing_appender::non_blocking::WorkerGuard,
    stderr_dropped: tracing_appender::non_blocking::ErrorCounter,
}

/// Log lines queued for stderr at most; more are dropped from stderr (never from the file) and
/// counted ([`LogGuard::stderr_dropped`]). A service logs on transitions only: this holds
/// seconds of a storm of them.
pub const STDERR_QUEUE_LINES: usize = 4096;

impl LogGuard {
    /// Lines dropped from stderr because its queue was full (the file has them).
    pub fn stderr_dropped(&self) -> usize {
        self.stderr_dropped.dropped_lines()
    }

    /// The root span (`process{service, namespace, pid, restart}`).
    pub fn span(&self) -> tracing::Span {
        self.root.clone()
    }
    /// Whether stderr gets JSON lines (what `Format::Auto` chose).
    pub fn stderr_is_json(&self) -> bool {
        self.json
    }
    /// Whether iceoryx2's log now goes through tracing. False when iceoryx2 logged (and so picked
    /// its own console logger, for good) before [`init`] ran; [`init`] then also warns.
    pub fn iceoryx_routed(&self) -> bool {
        self.iceoryx_routed
    }
}

/// The filter when `RUST_LOG` is unset or unreadable.
pub const DEFAULT_DIRECTIVES: &str = "info,iceoryx2=error";

/// Builds the level filter from `RUST_LOG` (`None` or empty: [`DEFAULT_DIRECTIVES`]). A value
/// that does not parse is ignored rather than fatal (a typo in a debug setting must not keep a
/// flight service from starting): the filter is then the default and the second value is the
/// warning to log once the subscriber is up.
pub fn filter_from(rust_log: Option<&str>) -> (EnvFilter, Option<String>) {
    let builder = EnvFilter::builder().with_default_directive(LevelFilter::INFO.into());
    match rust_log.map(str::trim).filter(|s| !s.is_empty()) {
        // iceoryx2 warns at every start that it has no config file (every limit is set in
        // code): expected, so its own log is shown from errors up unless RUST_LOG says more.
        None => (builder.parse_lossy(DEFAULT_DIRECTIVES), None),
        Some(s) => match builder.parse(s) {
            Ok(f) => (f, None),
            Err(e) => (builder.parse_lossy(DEFAULT_DIRECTIVES), Some(format!("RUST_LOG={s:?} ignored ({e}); logging at {DEFAULT_DIRECTIVES}"))),
        },
    }
}

/// Opens (creating if need be) a log file for appending: mode 0600 when created (the log may
/// name hosts and paths; nobody else on the machine needs it), `O_APPEND` so that the restarts of
/// a service, and any two writers, add whole lines at the end, and `O_NOFOLLOW` so that a symlink
/// in its place is refused rather than followed. `O_CLOEXEC` (std's default) keeps the file out of
/// the children a service may start.
pub fn open_log_file(path: &Path) -> Result<File, TelemetryError> {
    OpenOptions::new().append(true).create(true).mode(0o600).custom_flags(libc::O_NOFOLLOW).open(path).map_err(|source| TelemetryError::OpenLogFile { path: path.to_path_buf(), source })
}

/// Installs the process's logging: the `RUST_LOG` filter (default `info`), stderr in `opts.format`,
/// the JSON-lines file if `opts.file` is set, iceoryx2's log routed in (target `iceoryx2`, its level
/// set from the filter), and the root span entered. Call once, first thing in `main`, before any
/// iceoryx2 node exists (iceoryx2 fixes its logger on its first message). On error nothing is
/// installed except, possibly, the iceoryx2 route, which then leads to whatever subscriber there is.
pub fn init(opts: &LogOptions) -> Result<LogGuard, TelemetryError> {
    let journal = std::env::var_os("JOURNAL_STREAM").is_some_and(|v| !v.is_empty());
    let json = opts.format.is_json(journal, std::io::stderr().is_terminal());
    // Open the file first: if it fails, no subscriber has been installed yet and the caller can
    // report the error (to stderr, its only channel then) and retry or exit.
    let file = opts.file.as_deref().map(open_log_file).transpose()?;
    let rust_log = std::env::var("RUST_LOG").ok();
    let (filter, filter_warning) = filter_from(rust_log.as_deref());
    let max_level = filter.max_level_hint();

    let ident = Arc::new(format::Ident::new(&opts.service, &opts.namespace, opts.pid, opts.restart));
    // ANSI off everywhere: the human line is read in terminals, but also copied into issues.
    // stderr through a queue and a thread of its own: a service's loop never waits on a pipe
    // nobody drains or a slow journald (a test's unread pipe once stopped a supervisor's loop
    // for 14 s, mid-landing). Past STDERR_QUEUE_LINES the lines are dropped from stderr and
    // counted; the file keeps every one.
    let (stderr, stderr_guard) =
        tracing_appender::non_blocking::NonBlockingBuilder::default().lossy(true).buffered_lines_limit(STDERR_QUEUE_LINES).thread_name("omav-stderr").finish(std::io::stderr());
    let stderr_dropped = stderr.error_counter();
    let stderr_layer = tracing_subscriber::fmt::layer().with_ansi(false).fmt_fields(JsonFields::new()).event_format(format::EventFormat { json, ident: ident.clone() }).with_writer(stderr);
    let file_layer =
        file.map(|f| tracing_subscriber::fmt::layer().with_ansi(false).fmt_fields(JsonFields::new()).event_format(format::EventFormat { json: true, ident: ident.clone() }).with_writer(Arc::new(f)));
    // One global filter for both layers: the file holds what stderr shows.
    let subscriber = tracing_subscriber::registry().with(filter).with(stderr_layer).with(file_layer);
    subscriber.try_init().map_err(|e| TelemetryError::AlreadyInitialized(e.to_string()))?;

    let iceoryx_routed = iceoryx::route(max_level);
    let span = tracing::info_span!(target: "omav_telemetry", ROOT_SPAN, service = %opts.service, namespace = %opts.namespace, pid = opts.pid, restart = opts.restart);
    let root = span.clone();
    let entered = span.entered();
    if let Some(w) = filter_warning {
        tracing::warn!(target: "omav_telemetry", "{w}");
    }
    if !iceoryx_routed {
        tracing::warn!(target: "omav_telemetry", "iceoryx2 logged before telemetry started: its log stays on its own console logger");
    }
    Ok(LogGuard { root, _entered: entered, json, iceoryx_routed, _stderr: stderr_guard, stderr_dropped })
}

/// Logs an event through a [`RateLimit`]: at most what the limit allows, and the first event let
/// through after some were dropped carries `suppressed = N` (how many were dropped since the last
/// one logged). The level is a `tracing::Level` constant; the rest is what `tracing::event!` takes
/// after the level. Evaluates to `true` when the event was logged.
///
/// ```
/// use omav_telemetry::{log_limited, RateLimit};
/// use std::time::Duration;
/// let mut link_log = RateLimit::new(5, Duration::from_secs(10));
/// let now_ns = 0;
/// log_limited!(link_log, now_ns, tracing::Level::WARN, link = "eth0", "link down");
/// ```
#[macro_export]
macro_rules! log_limited {
    ($limit:expr, $now_ns:expr, $level:expr, $($rest:tt)+) => {
        match $crate::RateLimit::allow(&mut $limit, $now_ns) {
            $crate::Allowed::Log { suppressed: 0 } => {
                $crate::__tracing::event!($level, $($rest)+);
                true
            }
            $crate::Allowed::Log { suppressed } => {
                $crate::__tracing::event!($level, suppressed, $($rest)+);
                true
            }
            $crate::Allowed::Suppress { .. } => false,
        }
    };
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    #[test]
    fn auto_is_human_only_on_a_terminal_outside_systemd() {
        assert!(!Format::Auto.is_json(false, true));
        assert!(Format::Auto.is_json(false, false));
        assert!(Format::Auto.is_json(true, true));
        assert!(Format::Auto.is_json(true, false));
        assert!(!Format::Human.is_json(true, false));
        assert!(Format::Json.is_json(false, true));
    }

    #[test]
    fn filter_defaults_to_info_and_survives_a_typo() {
        let (f, w) = filter_from(None);
        assert_eq!(f.max_level_hint(), Some(LevelFilter::INFO));
        assert!(w.is_none());
        let (f, w) = filter_from(Some("  "));
        assert_eq!(f.max_level_hint(), Some(LevelFilter::INFO));
        assert!(w.is_none());
        let (f, w) = filter_from(Some("warn,iceoryx2=debug"));
        assert_eq!(f.max_level_hint(), Some(LevelFilter::DEBUG));
        assert!(w.is_none());
        let (f, w) = filter_from(Some("control=verbose"));
        assert_eq!(f.max_level_hint(), Some(LevelFilter::INFO));
        assert!(w.unwrap().contains("control=verbose"));
    }

    #[test]
    fn log_file_is_private_appended_and_never_a_symlink() {
        let dir = read::tests::TempDir::new("open");
        let path = dir.path().join("control.log");
        std::io::Write::write_all(&mut open_log_file(&path).unwrap(), b"one\n").unwrap();
        std::io::Write::write_all(&mut open_log_file(&path).unwrap(), b"two\n").unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "one\ntwo\n");
        assert_eq!(std::fs::metadata(&path).unwrap().permissions().mode() & 0o777, 0o600);

        let target = dir.path().join("precious");
        std::fs::write(&target, "keep").unwrap();
        let link = dir.path().join("planted.log");
        std::os::unix::fs::symlink(&target, &link).unwrap();
        match open_log_file(&link) {
            Err(TelemetryError::OpenLogFile { path, source }) => {
                assert_eq!(path, link);
                assert_eq!(source.raw_os_error(), Some(libc::ELOOP));
            }
            other => panic!("a symlink was opened: {other:?}"),
        }
        assert_eq!(std::fs::read_to_string(&target).unwrap(), "keep");
    }
}
