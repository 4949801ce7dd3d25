//! `mocap-driver`: the vehicle's pose from motion capture into `sensors/mocap`. In simulation
//! from the plant's `hw/mocap` topic (`omav_kit::driver::run_topic`); on the wire as a NatNet
//! 4.1 client ([`motive`]) whose handshake is [`shell::Session`].

mod motive;
pub mod shell;

use omav_flight::Resolved;
use omav_kit::{driver, ServiceArgs, ServiceError};
use omav_runtime::LoopEnd;

pub fn run(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    if args.source.wired() && !args.lockstep {
        motive::run(res, args)
    } else {
        driver::run_topic::<omav_drivers::MocapDriver>(res, args)
    }
}
