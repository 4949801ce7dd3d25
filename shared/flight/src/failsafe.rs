//! The failsafe's bounds (docs/safety.md): how far a hold backs off, how long the controller
//! holds on a stale estimate and takes to resume, how long the flight controller holds before
//! it lands. The decisions are in [`ControllerCore::step_guarded`](crate::ControllerCore::step_guarded),
//! [`BridgeCore::step_guarded`](crate::BridgeCore::step_guarded) and
//! [`BridgeCore::timeout`](crate::BridgeCore::timeout).

/// How far a hold backs off from the surface the tool pressed on (m): past the tool's
/// compliance and the surface's, so the contact force is released.
pub const RETREAT_M: f64 = 0.05;
/// The controller holds pose on its last estimate at most this long (ns) before it asks the
/// flight controller to hold: beyond it the stale state is no longer fit to fly on.
pub const HOLD_ON_LAST_ESTIMATE_NS: u64 = 100_000_000;

/// After a hold the reference blends from the hold pose back to the plan over this long (ns):
/// the plan moved on meanwhile, and a step back onto it would be a kick.
pub const RESUME_NS: u64 = 1_000_000_000;

/// The flight controller holds at most this long (s) for the chain to come back; then it
/// lands.
pub const FC_HOLD_MAX_S: f64 = 10.0;
