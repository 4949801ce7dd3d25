//! `omav experiment`'s engine: the plant and the flight cores in one process, in lockstep,
//! as fast as the CPU allows. Deterministic for a seed; the process set reproduces it.

pub mod eval;
pub mod flight;
pub mod runner;
pub mod scenario;

pub use runner::{control_period, joint_state, n_ticks, plant_config, plant_control_inputs, run, run_metadata, run_observed, Metrics, NoSink, Report, RunError, Sink, StepView, NEES_WARMUP_S};
pub use scenario::{resolve, Resolved, Scenario};
