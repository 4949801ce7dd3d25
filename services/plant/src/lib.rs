//! `plant`: the simulator standing in for the vehicle. It publishes the sensors' raw frames
//! (`hw/*`, or on the wire: the flight controller's MAVLink, Motive's NatNet, the Rokubi's
//! EtherCAT), the clock and the truth, and flies the actuator frames it receives.
//!
//! - [`shell`]: the lockstep barrier and the real-time tick clock, unit-tested.
//! - [`devices`]: the NatNet server and the EtherCAT SubDevice of the wire mode.
//! - `lockstep`: tick k advances when everyone has acknowledged it.
//! - `realtime`: ticks on CLOCK_MONOTONIC and measures the end-to-end latency.

pub mod devices;
mod lockstep;
mod realtime;
pub mod shell;

use omav_experiment::Resolved;
use omav_kit::{ServiceArgs, ServiceError};
use omav_runtime::LoopEnd;

pub fn run(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    if args.lockstep {
        lockstep::run(res, args)
    } else {
        realtime::run(res, args)
    }
}
