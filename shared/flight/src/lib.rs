//! The flight services' pure step functions: messages in, messages out, no IO, no clock and no
//! iceoryx2. The process set (`services/`, one process per service over iceoryx2) and
//! `omav experiment` (all of them in one loop) call exactly these, in the same order for each
//! plant tick, so a lockstep run of the process set reproduces an experiment bit for bit. The
//! shells own the transport and the clocks; what they know about their inputs' freshness comes
//! in as arguments ([`Freshness`], the supervisor's [`lost`](omav_messages::lost) bits).
//!
//! - [`TrajectoryCore`]: the task reference at a time → `reference/setpoint` (and the arm's
//!   tool target, `arm/command`).
//! - [`EkfCore`]: `sensors/*`, `arm/joint_state` and `control/wrench` in → `estimate/state`.
//! - [`ControllerCore`]: `estimate/state` (or `sim/truth`), `reference/setpoint` and
//!   `arm/joint_state` → `control/wrench`.
//! - [`BridgeCore`]: `control/wrench` → allocation → `actuators/command` and `hw/actuators`,
//!   with the virtual disturbance of eq. 75–76 added at the actuators.
//! - [`failsafe`]: the bounds of the failsafe (docs/safety.md) the controller and the bridge
//!   apply.
//! - [`scenario`]: the scenario files the cores are built from ([`resolve`] reads one and its
//!   parameter files, before any run starts), and the plant ticks they imply.
//!
//! Allocation happens once, in `new`; the steps allocate nothing.

mod arm;
pub mod bridge;
pub mod controller;
pub mod ekf;
pub mod failsafe;
pub mod scenario;
pub mod trajectory;

pub use arm::initial_joints;
pub use bridge::{virtual_at, BridgeCore, BridgeOutput};
pub use controller::{ControllerCore, Freshness};
pub use ekf::EkfCore;
pub use failsafe::{FC_HOLD_MAX_S, HOLD_ON_LAST_ESTIMATE_NS, RESUME_NS, RETREAT_M};
pub use omav_control::hybrid::SLIDE_SPEED_MPS;
pub use scenario::{control_period, n_ticks, resolve, takeoff_end_s, Resolved, Scenario};
pub use trajectory::TrajectoryCore;
