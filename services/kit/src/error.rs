//! Why a service could not run. Each variant keeps the error value it came from.

use crate::Service;

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The scenario or a parameter file is wrong (names the file and key).
    #[error(transparent)]
    Config(#[from] omav_models::ParamError),
    /// A port could not be built or used.
    #[error(transparent)]
    Runtime(#[from] omav_runtime::RuntimeError),
    /// A service's own core failed (the plant's model, the recorder's MCAP writer): the
    /// service's name and the core's error value.
    #[error("{service}: {source}")]
    Core { service: &'static str, source: Box<dyn std::error::Error + Send + Sync> },
    #[error(transparent)]
    Io(#[from] std::io::Error),
    /// A file the service needs (its path) could not be read or written.
    #[error("{path}: {source}")]
    File { path: std::path::PathBuf, source: std::io::Error },
    /// A service's process could not be started.
    #[error("cannot start service {service}: {source}")]
    Spawn { service: String, source: std::io::Error },
    #[error("no service named `{0}` (there are: {names})", names = Service::names())]
    UnknownService(String),
    /// A topic name no message type has (`omav topics` lists them).
    #[error("no topic named `{0}`")]
    UnknownTopic(String),
    #[error("no source `{0}` (there are: sim, sim-wire, hardware)")]
    UnknownSource(String),
    /// A wire protocol's link could not be set up or used: what was tried, and why not.
    #[error("wire: {what}: {source}")]
    Wire { what: String, source: std::io::Error },
    /// A peer's address file did not appear or does not hold an address.
    #[error("wire: {0}")]
    Peer(String),
    /// The EtherCAT MainDevice could not start.
    #[error("EtherCAT: {0}")]
    Ethercat(String),
    /// The MAVLink signing key file cannot be used.
    #[error(transparent)]
    Key(#[from] crate::wire::KeyFileError),
    /// End-of-run counters could not be written or read back.
    #[error(transparent)]
    Counters(#[from] crate::counters::CounterError),
}

impl ServiceError {
    /// A core's error, kept as its value.
    pub fn core(service: Service, e: impl std::error::Error + Send + Sync + 'static) -> Self {
        ServiceError::Core { service: service.name(), source: Box::new(e) }
    }
}
