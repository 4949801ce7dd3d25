//! `controller`: the hybrid force-motion controller (`ControllerCore`) on the estimate (or the
//! truth, for a comparison run), the setpoint and the arm's joints, publishing
//! `control/wrench`; in real time also its failsafe (`step_guarded`) when an input is lost.
//!
//! - [`shell`]: when a real-time step runs ([`shell::Trigger`]), unit-tested.
//! - `lockstep`: steps each control tick once the EKF has stepped it and its setpoint is in.
//! - `realtime`: steps on each estimate, and on its own when the estimate is lost.

mod lockstep;
mod realtime;
pub mod shell;

use omav_flight::Resolved;
use omav_kit::{ServiceArgs, ServiceError};
use omav_runtime::LoopEnd;

pub fn run(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    if args.lockstep {
        lockstep::run(res, args)
    } else {
        realtime::run(res, args)
    }
}
