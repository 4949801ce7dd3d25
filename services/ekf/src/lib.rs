//! `ekf`: the unified EKF (and the momentum observers) on the drivers' samples, the arm's
//! joints and the controller's wrench, publishing `estimate/state` at the control rate.
//!
//! - [`shell`]: the shell's decisions as plain state machines, unit-tested: when a control
//!   tick's step may run in real time ([`shell::FtWait`]) and the flight's calibration kept
//!   for a restart ([`shell::CalibrationStore`]).
//! - `lockstep`: the tick-by-tick driver whose order equals `omav experiment`'s.
//! - `realtime`: steps on each control clock once its FT sample is in.

mod lockstep;
mod realtime;
pub mod shell;

use omav_flight::EkfCore;
use omav_flight::Resolved;
use omav_kit::{counters, Service, ServiceArgs, ServiceError};
use omav_runtime::LoopEnd;

pub fn run(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let mut core = EkfCore::new(res);
    let end = if args.lockstep { lockstep::run(res, args, &mut core)? } else { realtime::run(res, args, &mut core)? };
    let st = core.est.ekf.as_ref().map(|e| e.stats).unwrap_or_default();
    let (invalid, overflow) = (core.est.stats.invalid, core.est.stats.overflow);
    let rejected = st.rejected() + invalid + overflow;
    counters::write(args, Service::Ekf, &counters::Ekf { rejected, gated: st.gated, too_old: st.too_old, non_finite: st.non_finite, invalid, overflow })?;
    Ok(end)
}
