//! iceoryx2 logs through its own facade (`iceoryx2-log`: the `Log` trait, `set_logger`,
//! `set_log_level`), by default to its console logger, which would put unparseable lines between
//! our JSON ones on stderr and keep them out of the log file. This logger turns each of its
//! messages into a tracing event with target `iceoryx2`, so the same filter, format and file apply.

// Linked for the default-logger symbol iceoryx2-log refers to; nothing of it is called.
use iceoryx2_bb_loggers as _;
use iceoryx2_log::{Log, LogLevel};
use tracing_subscriber::filter::LevelFilter;

struct ToTracing;

impl Log for ToTracing {
    fn log(&self, level: LogLevel, origin: core::fmt::Arguments, message: core::fmt::Arguments) {
        // tracing wants the level and target as constants (they go into a static callsite), hence
        // one macro call per level. `origin` is the iceoryx2 object that logged, often empty: an
        // empty one is left out (a `None` field records nothing). The String is one allocation per
        // message that passed iceoryx2's level, which is rare.
        let origin = origin.to_string();
        let origin = (!origin.is_empty()).then_some(origin.as_str());
        match level {
            LogLevel::Trace => tracing::trace!(target: "iceoryx2", origin, "{message}"),
            LogLevel::Debug => tracing::debug!(target: "iceoryx2", origin, "{message}"),
            LogLevel::Info => tracing::info!(target: "iceoryx2", origin, "{message}"),
            LogLevel::Warn => tracing::warn!(target: "iceoryx2", origin, "{message}"),
            // tracing has nothing above error; iceoryx2 logs fatal right before it panics.
            LogLevel::Error => tracing::error!(target: "iceoryx2", origin, "{message}"),
            LogLevel::Fatal => tracing::error!(target: "iceoryx2", origin, fatal = true, "{message}"),
        }
    }
}

static TO_TRACING: ToTracing = ToTracing;

/// iceoryx2's level for the most verbose level the filter lets through anywhere: iceoryx2 drops
/// messages below its own level before formatting them, which is cheaper than tracing's filter
/// dropping them after, and `RUST_LOG=iceoryx2=debug` must still reach its debug messages.
pub(crate) fn level_for(max: Option<LevelFilter>) -> LogLevel {
    match max {
        Some(LevelFilter::OFF) => LogLevel::Fatal,
        Some(LevelFilter::ERROR) => LogLevel::Error,
        Some(LevelFilter::WARN) => LogLevel::Warn,
        Some(LevelFilter::INFO) => LogLevel::Info,
        Some(LevelFilter::DEBUG) => LogLevel::Debug,
        _ => LogLevel::Trace,
    }
}

/// Installs the logger and sets iceoryx2's level; false if iceoryx2 had already chosen a logger
/// (it does so, once and for good, at its first message or an earlier `set_logger`).
pub(crate) fn route(max: Option<LevelFilter>) -> bool {
    iceoryx2_log::set_log_level(level_for(max));
    iceoryx2_log::set_logger(&TO_TRACING)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levels_map_one_to_one() {
        assert_eq!(level_for(Some(LevelFilter::INFO)), LogLevel::Info);
        assert_eq!(level_for(Some(LevelFilter::TRACE)), LogLevel::Trace);
        assert_eq!(level_for(Some(LevelFilter::OFF)), LogLevel::Fatal);
        assert_eq!(level_for(None), LogLevel::Trace);
    }
}
