//! `omav experiment`'s engine: the plant and the flight cores in one process, in lockstep,
//! as fast as the CPU allows. Deterministic for a seed; the process set reproduces it.

pub mod eval;
pub mod runner;

/// The flight cores, now in [`omav_flight`]; the old paths stay.
pub mod flight {
    pub use omav_flight::bridge::*;
    pub use omav_flight::controller::*;
    pub use omav_flight::ekf::*;
    pub use omav_flight::failsafe::*;
    pub use omav_flight::initial_joints;
    pub use omav_flight::trajectory::*;
}
pub use omav_flight::scenario;

pub use omav_plant::params::MAX_CONTACT_STIFFNESS_N_PER_M;
pub use runner::{
    control_period, joint_state, n_ticks, plant_config, plant_control_inputs, run, run_metadata, run_observed, scene_setup, Metrics, NoSink, Report, RunError, Sink, StepView, NEES_WARMUP_S,
};
pub use scenario::{resolve, Resolved, Scenario};
