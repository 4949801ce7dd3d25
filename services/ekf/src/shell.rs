//! The EKF shell's decisions, free of ports and clocks: time comes in as numbers.

use omav_estimation::service::Calibration;
use omav_estimation::Meas;
use omav_flight::EkfCore;
use omav_messages::{ArmJointState, ControlWrench, EstimateState, SimClock};
use std::path::PathBuf;

/// What the lockstep EKF reads and writes, so that the same sequencing runs on the set's
/// ports and on a recording (the replay test).
pub trait TickIo {
    type Error;
    /// The oldest clock not yet handled.
    fn front_clock(&mut self) -> Result<Option<SimClock>, Self::Error>;
    /// That clock is done.
    fn pop_clock(&mut self);
    /// The three drivers have acknowledged this tick (their samples of it are in).
    fn drivers_done(&mut self, tick: u64) -> Result<bool, Self::Error>;
    /// Every sample that arrived, in the order `omav experiment` pushes: FT, IMU, mocap.
    fn samples(&mut self, push: &mut dyn FnMut(Meas)) -> Result<(), Self::Error>;
    /// The newest joint state that arrived, if any.
    fn joint_state(&mut self) -> Result<Option<ArmJointState>, Self::Error>;
    /// The controller's wrench of this stamp, once it is in.
    fn wrench(&mut self, stamp_ns: u64) -> Result<Option<ControlWrench>, Self::Error>;
    fn publish(&mut self, e: EstimateState) -> Result<(), Self::Error>;
    /// The filter has stepped this control tick (the controller may go on).
    fn stepped(&mut self, tick: u64) -> Result<(), Self::Error>;
    /// Everything of this tick is in, the controller's wrench included.
    fn done(&mut self, tick: u64) -> Result<(), Self::Error>;
}

/// Lockstep: tick k is handled in the order `omav experiment` handles it. Once the drivers
/// are done with it, its samples are pushed; on a control tick the filter steps, says so,
/// takes the newest joint state, then waits for the controller's wrench of that tick before
/// the tick is done.
#[derive(Debug, Clone)]
pub struct Lockstep {
    period: u64,
    n_ticks: u64,
    waiting_wrench: bool,
    js_last: Option<ArmJointState>,
}

impl Lockstep {
    pub fn new(period: u64, n_ticks: u64) -> Self {
        Self { period, n_ticks, waiting_wrench: false, js_last: None }
    }

    /// Works through every tick whose inputs are in. `Ok(false)`: the run's last tick is done.
    pub fn run<I: TickIo>(&mut self, core: &mut EkfCore, io: &mut I) -> Result<bool, I::Error> {
        loop {
            let Some(c) = io.front_clock()? else { return Ok(true) };
            let now = c.header.stamp_ns;
            if !self.waiting_wrench {
                if !io.drivers_done(c.tick)? {
                    return Ok(true);
                }
                io.samples(&mut |m| core.push(m))?;
                if c.tick % self.period == 0 {
                    if let Some(j) = io.joint_state()? {
                        self.js_last = Some(j);
                    }
                    if let Some(e) = core.step(now) {
                        io.publish(e)?;
                    }
                    io.stepped(c.tick)?;
                    if let Some(j) = &self.js_last {
                        core.on_joint_state(j);
                    }
                    self.waiting_wrench = true;
                }
            }
            if self.waiting_wrench {
                match io.wrench(now)? {
                    Some(w) => core.on_wrench(&w),
                    None => return Ok(true),
                }
                self.waiting_wrench = false;
            }
            io.done(c.tick)?;
            io.pop_clock();
            if c.tick + 1 == self.n_ticks {
                return Ok(false);
            }
        }
    }
}

/// A control tick's step waits for that tick's FT sample (one driver hop behind the clock),
/// at most this long (ns): stepping without it would make every command answer a sample a
/// millisecond old.
pub const FT_WAIT_NS: u64 = 400_000;

/// Real time: when to step for a control tick. A control clock makes a step due; the step
/// runs once the FT sample of that tick (or a newer one) is in, or [`FT_WAIT_NS`] after the
/// clock, whichever comes first. A newer control clock before that steps the old tick at
/// once (never two ticks pending).
#[derive(Debug, Clone, Default)]
pub struct FtWait {
    last_ft_stamp: u64,
    /// The pending tick's stamp and the monotonic time it steps by.
    due: Option<(u64, u64)>,
}

impl FtWait {
    /// An FT sample of this stamp was pushed to the filter.
    pub fn on_ft(&mut self, stamp_ns: u64) {
        self.last_ft_stamp = self.last_ft_stamp.max(stamp_ns);
    }

    /// A control tick's clock arrived at monotonic `now_ns`; returns an older pending tick's
    /// stamp to step now.
    pub fn on_control_clock(&mut self, stamp_ns: u64, now_ns: u64) -> Option<u64> {
        let old = self.due.take().map(|(s, _)| s);
        self.due = Some((stamp_ns, now_ns + FT_WAIT_NS));
        old
    }

    /// The monotonic time the pending tick steps by, if one is pending: the loop's timer
    /// wakes it then (nothing else may come before the next tick).
    pub fn deadline(&self) -> Option<u64> {
        self.due.map(|(_, by)| by)
    }

    /// The pending tick's stamp, if its step is due at monotonic `now_ns`.
    pub fn poll(&mut self, now_ns: u64) -> Option<u64> {
        let (stamp, by) = self.due?;
        if self.last_ft_stamp >= stamp || now_ns >= by {
            self.due = None;
            return Some(stamp);
        }
        None
    }
}

/// The flight's calibration (tare and thrust scale), kept in the run directory: a restarted
/// EKF re-initialises from the current sensors but cannot redo the tare or the thrust
/// calibration in the air. Written once, when the filter first has it.
#[derive(Debug)]
pub struct CalibrationStore {
    path: PathBuf,
    saved: bool,
    /// Why the last write failed, if it did (reported once at the end, not per cycle).
    pub write_error: Option<std::io::Error>,
}

impl CalibrationStore {
    pub fn new(path: PathBuf) -> Self {
        Self { path, saved: false, write_error: None }
    }

    /// The calibration a restarted EKF takes, if the first run saved one. A file that does not
    /// parse is an error, not a silent default.
    pub fn load(&mut self) -> Result<Option<Calibration>, String> {
        let text = match std::fs::read_to_string(&self.path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(format!("{}: {e}", self.path.display())),
        };
        let c = serde_json::from_str(&text).map_err(|e| format!("{}: {e}", self.path.display()))?;
        self.saved = true;
        Ok(Some(c))
    }

    /// Saves the calibration the first time there is one.
    pub fn offer(&mut self, c: Option<Calibration>) {
        if self.saved {
            return;
        }
        if let Some(c) = c {
            self.saved = true;
            let text = serde_json::to_string(&c).expect("a calibration is numbers");
            if let Err(e) = omav_kit::files::write_private(&self.path, text.as_bytes()) {
                self.write_error = Some(e);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steps_when_the_sample_is_in() {
        let mut w = FtWait::default();
        assert_eq!(w.on_control_clock(5_000_000, 100), None);
        assert_eq!(w.poll(200), None, "the tick's FT sample is not in yet");
        w.on_ft(4_000_000);
        assert_eq!(w.poll(300), None, "an older sample does not release the step");
        w.on_ft(5_000_000);
        assert_eq!(w.poll(400), Some(5_000_000));
        assert_eq!(w.poll(500), None, "stepped once");
    }

    #[test]
    fn steps_without_the_sample_after_the_wait() {
        let mut w = FtWait::default();
        w.on_control_clock(5_000_000, 1000);
        assert_eq!(w.poll(1000 + FT_WAIT_NS - 1), None);
        assert_eq!(w.poll(1000 + FT_WAIT_NS), Some(5_000_000));
    }

    #[test]
    fn a_newer_tick_steps_the_old_one_at_once() {
        let mut w = FtWait::default();
        w.on_control_clock(5_000_000, 0);
        assert_eq!(w.on_control_clock(10_000_000, 10), Some(5_000_000));
        w.on_ft(10_000_000);
        assert_eq!(w.poll(20), Some(10_000_000));
    }

    #[test]
    fn calibration_is_saved_once_and_read_back() {
        let dir = std::env::temp_dir().join(format!("omav-ekf-cal-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("ekf-calibration.json");
        let _ = std::fs::remove_file(&path);
        let mut s = CalibrationStore::new(path.clone());
        assert!(s.load().unwrap().is_none());
        let c = Calibration { thrust_scale: 1.02, ft_bias: [0.1; 6] };
        s.offer(Some(c));
        assert!(path.exists() && s.write_error.is_none());
        let mut r = CalibrationStore::new(path.clone());
        assert_eq!(r.load().unwrap(), Some(c));
        std::fs::write(&path, "{").unwrap();
        assert!(CalibrationStore::new(path).load().is_err(), "a corrupt calibration is an error");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
