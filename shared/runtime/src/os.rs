//! The operating-system layer: the monotonic clock, a process's real-time knobs, signals, and
//! waiting for a process that is not our child. Every call goes through `rustix` (checked,
//! typed syscalls); `libc` only for `sched_setscheduler`, which rustix does not wrap. Signal
//! numbers come from the OS crate, never from a table of our own (they differ per
//! architecture).

use rustix::process::{Pid, Signal};

/// SIGTERM, for the supervisor's stop.
pub const SIGTERM: i32 = Signal::TERM.as_raw();
/// SIGINT, what a terminal's Ctrl-C sends to its foreground process group.
pub const SIGINT: i32 = Signal::INT.as_raw();
/// SIGKILL, for a child that ignores SIGTERM past its grace time.
pub const SIGKILL: i32 = Signal::KILL.as_raw();
/// SIGSTOP and SIGCONT, for stall faults.
pub const SIGSTOP: i32 = Signal::STOP.as_raw();
pub const SIGCONT: i32 = Signal::CONT.as_raw();

/// CLOCK_MONOTONIC in nanoseconds: the stack's wall clock for `publish_ns` and latency.
/// This process's parent's pid (0 if it has none): a supervised service's parent is its
/// supervisor until that dies, then init or a subreaper.
pub fn parent_pid() -> u32 {
    rustix::process::getppid().map_or(0, |p| p.as_raw_nonzero().get() as u32)
}

/// This process's effective user id.
pub fn effective_uid() -> u32 {
    rustix::process::geteuid().as_raw()
}

pub fn monotonic_ns() -> u64 {
    // CLOCK_MONOTONIC cannot fail (rustix's clock_gettime returns the value, not a Result),
    // and never goes below zero: the casts are exact.
    let ts = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Real-time knobs for this process: pin to a CPU, SCHED_FIFO at a priority, lock memory.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RtKnobs {
    pub cpu: Option<usize>,
    /// 1–99; None keeps the normal scheduler.
    pub fifo_priority: Option<u8>,
    pub mlockall: bool,
    /// Nice value (−20..19) for a process that must yield to the flight chain (the recorder).
    pub nice: Option<i8>,
    /// The normal scheduler's slice for every thread of this process (ns; EEVDF's custom
    /// slice, Linux 6.12 on): a task with a shorter slice than the one running preempts it
    /// on wake-up instead of waiting out the other's slice (docs/runtime.md "Slices").
    /// Ignored under SCHED_FIFO, which has no slice.
    pub slice_ns: Option<u64>,
}

/// The kernel's bounds on a custom slice (ns): sched_setattr clamps to these.
pub const SLICE_NS_MIN: u64 = 100_000;
pub const SLICE_NS_MAX: u64 = 100_000_000;

/// Applies what is permitted and says, for each knob, what happened (an unprivileged
/// process on a shared machine gets EPERM for SCHED_FIFO and mlockall: reported, not fatal).
pub fn apply_rt(k: &RtKnobs) -> Vec<String> {
    let mut report = Vec::new();
    if let Some(cpu) = k.cpu {
        report.push(match set_affinity(cpu) {
            Ok(()) => format!("cpu affinity {cpu}: applied"),
            Err(e) => format!("cpu affinity {cpu}: not applied ({e})"),
        });
    }
    if let Some(p) = k.fifo_priority {
        report.push(match set_fifo(p) {
            Ok(()) => format!("SCHED_FIFO {p}: applied"),
            Err(e) => format!("SCHED_FIFO {p}: not permitted ({e}), normal scheduler"),
        });
    }
    if let Some(n) = k.nice {
        // None: this process.
        report.push(match rustix::process::setpriority_process(None, n as i32) {
            Ok(()) => format!("nice {n}: applied"),
            Err(e) => format!("nice {n}: not permitted ({e})"),
        });
    }
    if let (Some(ns), None) = (k.slice_ns, k.fifo_priority) {
        report.push(match set_slice(ns) {
            Ok(n) => format!("slice {} us: applied to {n} thread(s)", ns / 1000),
            Err(e) => format!("slice {} us: not applied ({e})", ns / 1000),
        });
    }
    if k.mlockall {
        use rustix::mm::MlockAllFlags;
        report.push(match rustix::mm::mlockall(MlockAllFlags::CURRENT | MlockAllFlags::FUTURE) {
            Ok(()) => "mlockall: applied".to_string(),
            Err(e) => format!("mlockall: not permitted ({e})"),
        });
    }
    report
}

/// Pins the calling thread to one CPU.
fn set_affinity(cpu: usize) -> std::io::Result<()> {
    // CpuSet::set would index past its mask: refuse a CPU the kernel's set cannot name.
    if cpu >= rustix::thread::CpuSet::MAX_CPU {
        return Err(std::io::Error::new(std::io::ErrorKind::InvalidInput, format!("cpu {cpu} is beyond the {} a cpu set holds", rustix::thread::CpuSet::MAX_CPU)));
    }
    let mut set = rustix::thread::CpuSet::new();
    set.set(cpu);
    // None: the calling thread.
    rustix::thread::sched_setaffinity(None, &set)?;
    Ok(())
}

/// SCHED_FIFO at priority `p` for this process (rustix does not wrap sched_setscheduler).
fn set_fifo(p: u8) -> std::io::Result<()> {
    let param = libc::sched_param { sched_priority: p as i32 };
    // SAFETY: `param` is a valid sched_param that lives for the call; pid 0 is this process;
    // the call reads nothing else and keeps no pointer.
    let r = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if r == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// The normal scheduler's custom slice `ns` for every thread of this process (threads made
/// later inherit it from theirs), each keeping its nice value. Returns the threads set.
fn set_slice(ns: u64) -> std::io::Result<usize> {
    let mut n = 0;
    for t in std::fs::read_dir("/proc/self/task")? {
        let Some(tid) = t?.file_name().to_str().and_then(|s| s.parse::<i32>().ok()) else { continue };
        let nice = rustix::process::getpriority_process(Pid::from_raw(tid)).unwrap_or(0);
        let attr = libc::sched_attr {
            size: std::mem::size_of::<libc::sched_attr>() as u32,
            sched_policy: libc::SCHED_OTHER as u32,
            sched_flags: 0,
            sched_nice: nice,
            sched_priority: 0,
            sched_runtime: ns,
            sched_deadline: 0,
            sched_period: 0,
        };
        // SAFETY: sched_setattr(tid, &attr, 0) reads a valid, fully initialised sched_attr
        // whose size field is its own, for the duration of the call; it keeps no pointer.
        let r = unsafe { libc::syscall(libc::SYS_sched_setattr, tid, &attr as *const libc::sched_attr, 0u32) };
        if r != 0 {
            return Err(std::io::Error::last_os_error());
        }
        n += 1;
    }
    Ok(n)
}

/// A pid as the kernel takes it: positive and within i32.
fn pid(pid: u32) -> std::io::Result<Pid> {
    i32::try_from(pid).ok().and_then(Pid::from_raw).ok_or_else(|| std::io::Error::new(std::io::ErrorKind::InvalidInput, format!("{pid} is not a process id")))
}

/// Blocks until process `pid` (not necessarily a child) has ended, through a pidfd: what a
/// supervisor that adopted a set uses in place of waitpid. Err if the pid cannot be opened
/// (already gone, or no permission), or if polling its pidfd fails.
pub fn wait_exit(pid: u32) -> std::io::Result<()> {
    use rustix::event::{PollFd, PollFlags};
    let fd = rustix::process::pidfd_open(self::pid(pid)?, rustix::process::PidfdFlags::empty())?;
    loop {
        let mut fds = [PollFd::new(&fd, PollFlags::IN)];
        // None: no timeout. The pidfd becomes readable when the process has ended.
        match rustix::event::poll(&mut fds, None) {
            Ok(n) if n > 0 => return Ok(()),
            Ok(_) | Err(rustix::io::Errno::INTR) => continue,
            Err(e) => return Err(e.into()),
        }
    }
}

/// The signal named by `sig`, if the OS has one by that number.
fn signal_of(sig: i32) -> std::io::Result<Signal> {
    Signal::from_named_raw(sig).ok_or_else(|| std::io::Error::new(std::io::ErrorKind::InvalidInput, format!("{sig} is not a signal")))
}

/// Sends a signal to a process, saying why it could not (ESRCH: it is already gone).
/// Signal 0 sends nothing and only tests that the process exists, as with kill(2).
pub fn try_signal(pid: u32, sig: i32) -> std::io::Result<()> {
    let pid = self::pid(pid)?;
    if sig == 0 {
        rustix::process::test_kill_process(pid)?;
    } else {
        rustix::process::kill_process(pid, signal_of(sig)?)?;
    }
    Ok(())
}

/// Sends a signal to a process (the supervisor's stop); false if it is already gone (or the
/// pid or signal is not valid: see [`try_signal`] for the reason).
pub fn signal(pid: u32, sig: i32) -> bool {
    try_signal(pid, sig).is_ok()
}

/// Sends a signal to a whole process group, as a terminal does. Refuses groups 0 and 1 (the
/// caller's own group and "every process"), which no caller here means.
pub fn try_signal_group(pgid: u32, sig: i32) -> std::io::Result<()> {
    if pgid <= 1 {
        return Err(std::io::Error::new(std::io::ErrorKind::InvalidInput, format!("process group {pgid} is refused")));
    }
    let pgid = pid(pgid)?;
    if sig == 0 {
        rustix::process::test_kill_process_group(pgid)?;
    } else {
        rustix::process::kill_process_group(pgid, signal_of(sig)?)?;
    }
    Ok(())
}

/// [`try_signal_group`] as a bool: false if the group is refused or gone.
pub fn signal_group(pgid: u32, sig: i32) -> bool {
    try_signal_group(pgid, sig).is_ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn signal_numbers_are_the_os_ones() {
        assert_eq!(SIGTERM, libc::SIGTERM);
        assert_eq!(SIGINT, libc::SIGINT);
        assert_eq!(SIGKILL, libc::SIGKILL);
        assert_eq!(SIGSTOP, libc::SIGSTOP);
        assert_eq!(SIGCONT, libc::SIGCONT);
    }

    #[test]
    fn signalling_refuses_what_is_not_a_process() {
        assert!(!signal(0, SIGCONT));
        assert!(!signal(u32::MAX, SIGCONT));
        assert!(!signal_group(1, SIGCONT));
        assert!(!signal(std::process::id(), 0x7fff));
        // SIGCONT to ourselves is harmless and must be delivered.
        assert!(signal(std::process::id(), SIGCONT));
        assert!(signal(std::process::id(), 0), "signal 0 tests that the process exists");
    }

    #[test]
    fn the_clock_moves_forward() {
        let a = monotonic_ns();
        let b = monotonic_ns();
        assert!(a > 0 && b >= a);
    }
}
