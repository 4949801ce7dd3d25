//! `imu-driver`: the flight controller's IMU into `sensors/imu`. In simulation from the
//! plant's `hw/imu` topic (`omav_kit::driver::run_topic`); on the wire from HIGHRES_IMU and
//! the flight controller's HEARTBEAT over MAVLink 2 ([`fc_link`]).

mod fc_link;

use omav_flight::Resolved;
use omav_kit::{driver, ServiceArgs, ServiceError};
use omav_runtime::LoopEnd;

pub fn run(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    if args.source.wired() && !args.lockstep {
        fc_link::run(args)
    } else {
        driver::run_topic::<omav_drivers::ImuDriver>(res, args)
    }
}
