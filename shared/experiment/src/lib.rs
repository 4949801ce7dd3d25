//! `omav experiment`'s engine: the plant and the flight cores in one process, in lockstep,
//! as fast as the CPU allows. Deterministic for a seed; the process set reproduces it.

pub mod eval;
pub mod runner;
pub mod scenario;

pub use runner::{run, run_metadata, run_observed, NoSink, Report, RunError, Sink, StepView, NEES_WARMUP_S};
pub use scenario::{resolve, Resolved, Scenario};
