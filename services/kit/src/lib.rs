//! What every service of the process set shares: the typed registry of services (names,
//! acknowledgement ids, what each consumes, its failsafe policy), the ports every shell builds
//! (publishers that wake their consumers, tick acknowledgements, readiness, link reports),
//! the arguments every service is started with, its error type, its typed end-of-run
//! counters, the manifest, and the wire helpers three services share (MAVLink endpoints and
//! address files).
//!
//! The flight cores (`omav_flight`), the plant and the drivers know nothing of this crate:
//! a service folder (`services/<name>/`) is a thin shell that feeds its core from these ports.
//! No iceoryx2 type is used outside this crate and `omav_runtime`.

pub mod args;
pub mod clock;
pub mod counters;
pub mod device;
pub mod driver;
pub mod error;
pub mod files;
pub mod line;
pub mod manifest;
pub mod ports;
pub mod procs;
pub mod registry;
pub mod wire;

pub use args::{initial_operator_phase, tick_time, ServiceArgs, SourceKind};
pub use error::ServiceError;
pub use ports::{drain, due_next, open, qos_of, Acks, ClockIn, LinkOut, Out, Ready, Source, ACK_QOS, IDLE_INTERVAL, LINK_QOS, READY_TICK, TOPIC_QOS};
pub use registry::{consumers, Expect, Service, ServiceId};
