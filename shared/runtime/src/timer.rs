//! Wake sources for a service loop besides iceoryx2's: a deadline at microsecond precision
//! ([`TickTimer`], a Linux timerfd on CLOCK_MONOTONIC armed at an absolute time) and a
//! doorbell another thread rings ([`Doorbell`], an eventfd: the EtherCAT MainDevice's thread
//! rings it at each cycle's return), both woken on by a WaitSet like a socket.
//!
//! Why not the WaitSet's own interval: iceoryx2's WaitSet on Linux waits in `epoll_wait`,
//! whose timeout is whole milliseconds (iceoryx2 rounds a shorter one up), so a loop with a
//! 100 µs interval woke about once per millisecond at an unrelated phase. The clock's 1 kHz
//! ticks then left up to a period late (4.6–5.7 % more than a period, on the rig), and a
//! driver that stamps a device's sample with the set's time saw that time up to a millisecond
//! stale. A timerfd's expiry is an hrtimer: the loop wakes at the tick.

use iceoryx2_bb_posix::file_descriptor::FileDescriptor;
use rustix::fd::{AsRawFd, OwnedFd};
use rustix::time::{timerfd_create, timerfd_settime, Itimerspec, TimerfdClockId, TimerfdFlags, TimerfdTimerFlags, Timespec};

/// A one-shot timer on CLOCK_MONOTONIC (the clock of [`crate::monotonic_ns`]).
#[derive(Debug)]
pub struct TickTimer {
    // A non-owning view for a WaitSet (declared first: dropped before the descriptor).
    view: FileDescriptor,
    fd: OwnedFd,
}

impl TickTimer {
    pub fn new() -> std::io::Result<Self> {
        let fd = timerfd_create(TimerfdClockId::Monotonic, TimerfdFlags::NONBLOCK | TimerfdFlags::CLOEXEC)?;
        Ok(Self { view: view_of(&fd)?, fd })
    }

    /// Expire once at monotonic `at_ns` (at once if it has passed). Replaces an earlier arming.
    pub fn arm_at(&self, at_ns: u64) -> std::io::Result<()> {
        // 0 disarms a timerfd: a deadline at 0 ns (never a real one) is 1 ns.
        let at_ns = at_ns.max(1);
        let value = Timespec { tv_sec: (at_ns / 1_000_000_000) as i64, tv_nsec: (at_ns % 1_000_000_000) as i64 };
        let spec = Itimerspec { it_interval: Timespec { tv_sec: 0, tv_nsec: 0 }, it_value: value };
        timerfd_settime(&self.fd, TimerfdTimerFlags::ABSTIME, &spec)?;
        Ok(())
    }

    /// Take the expiry, if there was one (the descriptor stays readable until then, and a
    /// WaitSet would wake on it again at once). True when it had expired.
    pub fn clear(&self) -> std::io::Result<bool> {
        take_count(&self.fd)
    }
}

impl iceoryx2_bb_posix::file_descriptor::FileDescriptorBased for TickTimer {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.view
    }
}
impl iceoryx2_bb_posix::file_descriptor_set::SynchronousMultiplexing for TickTimer {}

/// An eventfd another thread of the process rings: the loop wakes at once instead of at its
/// next event or interval (the FT driver took each EtherCAT cycle at the next clock tick, so
/// every FT sample reached the estimator a tick late on the vehicle).
#[derive(Debug)]
pub struct Doorbell {
    view: FileDescriptor,
    fd: OwnedFd,
}

impl Doorbell {
    pub fn new() -> std::io::Result<Self> {
        let fd = rustix::event::eventfd(0, rustix::event::EventfdFlags::NONBLOCK | rustix::event::EventfdFlags::CLOEXEC)?;
        Ok(Self { view: view_of(&fd)?, fd })
    }

    /// Wakes the loop (from any thread). Rings that come before the loop takes them are one.
    pub fn ring(&self) {
        // Only an overflow of the 64-bit counter fails (EAGAIN), and the loop is awake then.
        let _ = rustix::io::write(&self.fd, &1u64.to_ne_bytes());
    }

    /// Takes the rings, if any; true when it had rung.
    pub fn clear(&self) -> std::io::Result<bool> {
        take_count(&self.fd)
    }
}

impl iceoryx2_bb_posix::file_descriptor::FileDescriptorBased for Doorbell {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.view
    }
}
impl iceoryx2_bb_posix::file_descriptor_set::SynchronousMultiplexing for Doorbell {}

/// A non-owning view of `fd` for a WaitSet.
fn view_of(fd: &OwnedFd) -> std::io::Result<FileDescriptor> {
    FileDescriptor::non_owning_new(fd.as_raw_fd()).ok_or_else(|| std::io::Error::other("the descriptor is not valid"))
}

/// Reads a timerfd's or an eventfd's 8-byte count, if it has one: true when it had.
fn take_count(fd: &OwnedFd) -> std::io::Result<bool> {
    let mut buf = [0u8; 8];
    match rustix::io::read(fd, &mut buf) {
        Ok(_) => Ok(true),
        Err(rustix::io::Errno::AGAIN) => Ok(false),
        Err(e) => Err(e.into()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::monotonic_ns;

    #[test]
    fn it_expires_once_at_its_deadline_and_not_before() {
        let t = TickTimer::new().unwrap();
        assert!(!t.clear().unwrap(), "not armed: nothing to take");
        let at = monotonic_ns() + 2_000_000;
        t.arm_at(at).unwrap();
        assert!(!t.clear().unwrap(), "not yet");
        while !t.clear().unwrap() {
            std::thread::yield_now();
        }
        assert!(monotonic_ns() >= at, "never before its deadline");
        assert!(!t.clear().unwrap(), "one expiry, taken once");
        t.arm_at(0).unwrap();
        while !t.clear().unwrap() {
            std::thread::yield_now();
        }
    }

    #[test]
    fn a_doorbell_rung_from_another_thread_is_taken_once() {
        let b = std::sync::Arc::new(Doorbell::new().unwrap());
        assert!(!b.clear().unwrap());
        let b2 = b.clone();
        std::thread::spawn(move || {
            b2.ring();
            b2.ring();
        })
        .join()
        .unwrap();
        assert!(b.clear().unwrap(), "rung");
        assert!(!b.clear().unwrap(), "two rings before the take are one");
    }
}
