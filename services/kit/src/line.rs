//! MAVLink 2 on a serial line, as the IMU driver and the actuator bridge use it on the vehicle
//! (`--device mavlink:serial:PATH:BAUD`): the driver reads the line and nothing else, the
//! bridge writes it and nothing else (a serial line has one byte stream each way, so each
//! direction has one owner: no process steals another's bytes or interleaves its frames with
//! another's; docs/protocols.md).
//!
//! A line that cannot be opened, or hangs up (the flight controller unplugged or rebooting,
//! the rig's end closed), is a lost link: counted, logged once, tried again every
//! [`LINE_RETRY_NS`], never a crash. [`run_on_line`] is the service loop around it: a
//! hung-up tty stays readable for ever, so the loop is rebuilt without it, and with it again
//! once it reopens.

use crate::counters;
use crate::wire::{MavEndpoint, Peer};
use omav_runtime::{monotonic_ns, run_loop_on, IoSources, LineAccess, LineRead, LineWriteError, LoopEnd, RuntimeError, SerialLink, Wake};
use omav_wire::mavlink::stream::StreamDeframer;
use omav_wire::mavlink::{MavHeader, MavMessage};
use std::path::PathBuf;

/// How often a closed line is tried again (ns).
pub const LINE_RETRY_NS: u64 = 500_000_000;

/// What a line's reader finds its protocol's frames with (MAVLink's, Dynamixel's).
pub trait Deframe: Default {
    /// Where the next read goes.
    fn space(&mut self) -> &mut [u8];
    /// `n` bytes were read into [`Self::space`].
    fn filled(&mut self, n: usize);
    /// Gives up what waits unread (a hung-up line's torn frame never completes), counted.
    fn clear(&mut self);
}

macro_rules! deframe {
    ($t:ty) => {
        impl Deframe for $t {
            fn space(&mut self) -> &mut [u8] {
                <$t>::space(self)
            }
            fn filled(&mut self, n: usize) {
                <$t>::filled(self, n)
            }
            fn clear(&mut self) {
                <$t>::clear(self)
            }
        }
    };
}
deframe!(StreamDeframer);
deframe!(omav_wire::dynamixel::Deframer);

/// One end of a serial line: its path, rate and direction, the deframer of what it reads
/// (`D`: its protocol's), and what happened to it.
pub struct Line<D: Deframe> {
    pub path: PathBuf,
    pub baud: u32,
    access: LineAccess,
    pub deframer: D,
    next_try_ns: u64,
    /// The line hung up under the loop: it must be rebuilt without it.
    hung: bool,
    /// The line reopened while the loop ran without it: it must be rebuilt with it.
    fresh: Option<SerialLink>,
    pub counters: counters::SerialLine,
    /// The last open failure's text, so that a line that stays absent is logged once.
    last_failure: Option<String>,
}

/// A MAVLink line (the flight controller's).
pub type MavLine = Line<StreamDeframer>;

impl<D: Deframe> Line<D> {
    pub fn new(path: PathBuf, baud: u32, access: LineAccess) -> Self {
        Self { path, baud, access, deframer: D::default(), next_try_ns: 0, hung: false, fresh: None, counters: counters::SerialLine::default(), last_failure: None }
    }

    /// Tries to open the line now: counted, and a failure logged when it is new.
    pub fn open_now(&mut self) -> Option<SerialLink> {
        match SerialLink::open(&self.path, self.baud, self.access) {
            Ok(l) => {
                self.counters.opens += 1;
                self.last_failure = None;
                tracing::info!(path = %self.path.display(), baud = self.baud, access = ?self.access, "serial line open");
                Some(l)
            }
            Err(e) => {
                self.counters.open_failures += 1;
                let text = e.to_string();
                if self.last_failure.as_deref() != Some(text.as_str()) {
                    tracing::warn!(error = %text, retry_ms = LINE_RETRY_NS / 1_000_000, "serial line cannot be opened");
                    self.last_failure = Some(text);
                }
                self.next_try_ns = monotonic_ns().saturating_add(LINE_RETRY_NS);
                None
            }
        }
    }

    /// While the line is closed: tries it again when its time has come.
    pub fn retry(&mut self, now_ns: u64) {
        if self.fresh.is_none() && now_ns >= self.next_try_ns {
            self.fresh = self.open_now();
        }
    }

    /// Reads what the line has into the deframer; false when nothing more is there now (or
    /// the line hung up: the loop is to be rebuilt).
    pub fn fill(&mut self, link: &SerialLink) -> Result<bool, RuntimeError> {
        if self.hung {
            return Ok(false);
        }
        match link.read(self.deframer.space()).map_err(|e| RuntimeError::Io { topic: "serial line", reason: e.to_string() })? {
            LineRead::Bytes(n) => {
                self.deframer.filled(n);
                Ok(true)
            }
            LineRead::Empty => Ok(false),
            LineRead::HungUp => {
                self.hang_up();
                Ok(false)
            }
        }
    }

    /// Writes `bytes` on `link`; false when they did not all go (a short write is counted, a
    /// hang-up rebuilds the loop).
    pub fn write(&mut self, link: &SerialLink, bytes: &[u8]) -> bool {
        if self.hung {
            return false;
        }
        match link.write(bytes) {
            Ok(n) if n == bytes.len() => true,
            Ok(_) => {
                self.counters.short_writes += 1;
                false
            }
            Err(LineWriteError::HungUp) => {
                self.hang_up();
                false
            }
            Err(LineWriteError::Io(e)) => {
                tracing::warn!(error = %e, "serial line write failed");
                false
            }
        }
    }

    fn hang_up(&mut self) {
        if !self.hung {
            self.hung = true;
            self.counters.hangups += 1;
            tracing::warn!(path = %self.path.display(), "serial line hung up: the device is gone, trying again every {} ms", LINE_RETRY_NS / 1_000_000);
        }
    }

    /// The loop must be rebuilt (the line hung up, or it reopened).
    fn must_relink(&self) -> bool {
        self.hung || self.fresh.is_some()
    }
}

impl MavLine {
    /// The next frame from `peer` (its ids: a line has no sender address) on `link`; frames
    /// with other ids are foreign, counted in `ep` and dropped. On a hang-up: None, and the
    /// loop is to be rebuilt.
    pub fn recv(&mut self, link: &SerialLink, ep: &mut MavEndpoint, peer: &Peer) -> Result<Option<(MavHeader, MavMessage)>, RuntimeError> {
        loop {
            if let Some((h, m)) = ep.next_in(&mut self.deframer) {
                if h.system_id != peer.system_id || h.component_id != peer.component_id {
                    ep.foreign += 1;
                    continue;
                }
                return Ok(Some((h, m)));
            }
            self.counters.skipped_bytes = self.deframer.skipped_bytes;
            self.counters.split_frames = self.deframer.split_frames;
            if !self.fill(link)? {
                return Ok(None);
            }
        }
    }

    /// Sends one frame on `link`; a write the line's queue cut short is counted (the far end's
    /// deframer gives the torn frame up); a hang-up rebuilds the loop.
    pub fn send(&mut self, link: &SerialLink, ep: &mut MavEndpoint, msg: &MavMessage) {
        // The frame is built in the endpoint's buffer, then written.
        let ok = {
            let frame = ep.frame(msg);
            self.write(link, frame)
        };
        if !ok {
            ep.send_errors += 1;
        }
    }
}

/// A line in the run directory (`--device mavlink:serial:` with a relative path) is the
/// simulator's or the rig's pseudo-terminal, linked there when the emulated flight controller
/// starts: waited for, like an address file, up to [`crate::wire::ADDR_WAIT`], so that the
/// set's start is not counted as a lost line. A line elsewhere (a device) is never waited
/// for: it is opened, and tried again while it is not there.
pub fn wait_for_rig_line(spec_path: &std::path::Path, run_dir: &std::path::Path) -> Result<(), crate::ServiceError> {
    if spec_path.is_absolute() {
        return Ok(());
    }
    let path = &run_dir.join(spec_path);
    let t0 = std::time::Instant::now();
    while std::fs::symlink_metadata(path).is_err() {
        if t0.elapsed() > crate::wire::ADDR_WAIT {
            return Err(crate::ServiceError::Peer(format!(
                "{} did not appear within {:?}: is the plant (the flight controller on its pseudo-terminal) running?",
                path.display(),
                crate::wire::ADDR_WAIT
            )));
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    Ok(())
}

/// A service loop on a serial line: `step` runs on every wake-up with the line if it is open
/// (None while it is down: the loop then tries to reopen it every [`LINE_RETRY_NS`]). A line
/// this process reads is in the WaitSet, so a frame wakes the loop at once.
pub fn run_on_line<D: Deframe, F>(wake: &Wake, line: &mut Line<D>, interval: core::time::Duration, mut step: F) -> Result<LoopEnd, RuntimeError>
where
    F: FnMut(Option<&SerialLink>, &mut Line<D>) -> Result<bool, RuntimeError>,
{
    let mut link = line.open_now();
    loop {
        let reads = line.access != LineAccess::Write;
        let mut stopped = false;
        let lines: Vec<&SerialLink> = link.iter().filter(|_| reads).collect();
        let end = run_loop_on(wake, IoSources { serial: &lines, ..Default::default() }, interval, || {
            if link.is_none() {
                line.retry(monotonic_ns());
            }
            stopped = !step(link.as_ref(), line)?;
            Ok(!stopped && !line.must_relink())
        })?;
        if stopped || end != LoopEnd::Done || !line.must_relink() {
            return Ok(end);
        }
        if line.hung {
            link = None;
            line.hung = false;
            line.deframer.clear();
            line.next_try_ns = monotonic_ns().saturating_add(LINE_RETRY_NS);
        } else {
            link = line.fresh.take();
        }
    }
}
