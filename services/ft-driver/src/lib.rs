//! `ft-driver`: the Rokubi FT sensor's samples into `sensors/ft`. In simulation from the
//! plant's `hw/ft` topic (`omav_kit::driver::run_topic`); on the wire from the sensor over
//! EtherCAT, through an ethercrab MainDevice ([`master`]) whose cycles [`shell::CycleBook`]
//! accounts for.

pub mod master;
mod rokubi;
pub mod shell;

use omav_flight::Resolved;
use omav_kit::{driver, ServiceArgs, ServiceError};
use omav_runtime::LoopEnd;

pub fn run(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    if args.source.wired() && !args.lockstep {
        rokubi::run(args)
    } else {
        driver::run_topic::<omav_drivers::FtDriver>(res, args)
    }
}
