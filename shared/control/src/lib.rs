//! Control of the OMAV as pure step functions: no IO, no framework types, no allocation. The
//! controller service and `omav experiment` call the same code.
//!
//! The geometric motion controller of eq. 18–23 ([`motion`]) and the hybrid force-motion law
//! of eq. 24–37 built on it ([`hybrid`]); the force loop's linear model, for its design
//! ([`design`]).

pub mod design;
pub mod hybrid;
pub mod motion;

pub use hybrid::{dominant_axis, Axis, ForceGains, ForceReference, HybridController, HybridOutput, KnownSurface, Phase, WrenchEstimate};
pub use motion::{MotionController, MotionGains, MotionOutput, MotionReference, RigidState};
