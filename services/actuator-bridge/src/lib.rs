//! `actuator-bridge`: allocation of the controller's wrench to rotor speeds and tilts
//! (`BridgeCore`), the last check before the actuators, and the last line of defence: with
//! the controller silent it asks the flight controller to hold, with no supervisor needed.
//! Its frames go on `hw/actuators` or, on the wire, as MAVLink to the flight controller.
//!
//! - [`shell`]: the watchdog's decisions ([`shell::Watchdog`]), unit-tested.
//! - `lockstep`: one frame per wrench, ending at the scenario's last control tick.
//! - `realtime`: the watchdog around `step_guarded` and `timeout`.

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
