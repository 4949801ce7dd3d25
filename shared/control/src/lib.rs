//! Control of the OMAV as pure step functions: no IO, no framework types, no allocation. The
//! controller service and `omav experiment` call the same code.
//!
//! Now: the geometric motion controller of eq. 18–23 ([`motion`]). The force controller and
//! the hybrid law (eq. 24–37) build on it.

pub mod motion;

pub use motion::{MotionController, MotionGains, MotionOutput, MotionReference, RigidState};
