//! The event loops: a WaitSet per process that sleeps until something it consumes was
//! published, a link has a frame, or its interval passes, then runs the service's step. The
//! loop also beats the process's heartbeat and tells a real SIGINT or SIGTERM (which end it)
//! from the EINTR a SIGSTOP/SIGCONT pair leaves behind (which does not). [`watch_loop`] is the
//! supervisor's: it waits on other processes' heartbeats and topics' deadlines.

use crate::error::{RuntimeError, WaitSetError};
use crate::links::{RawLink, UdpLink};
use crate::os::monotonic_ns;
use crate::ports::Wake;
use crate::serial::SerialLink;
use crate::timer::{Doorbell, TickTimer};
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;

/// Why a service loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LoopEnd {
    /// SIGINT (Ctrl-C).
    Interrupt,
    /// SIGTERM (the supervisor's stop).
    Terminate,
    /// The step asked to stop (its work is done).
    Done,
    /// The condition of [`Wake::end_when`] held: nobody is left to stop this process (its
    /// supervisor died and its set ended).
    Orphaned,
}

/// Whether a WaitSet's result ends the loop. `Interrupt` is any EINTR of its wait, and a
/// stopped process that is continued (SIGSTOP, SIGCONT: a stall, or a debugger) gets one
/// without any signal to end it: only a SIGINT or SIGTERM received ends the loop.
fn loop_end(r: WaitSetRunResult) -> Option<LoopEnd> {
    use iceoryx2_bb_posix::signal::{NonFatalFetchableSignal, SignalHandler};
    match r {
        WaitSetRunResult::TerminationRequest => Some(LoopEnd::Terminate),
        WaitSetRunResult::Interrupt => match SignalHandler::last_signal() {
            Some(NonFatalFetchableSignal::Interrupt) => Some(LoopEnd::Interrupt),
            Some(NonFatalFetchableSignal::Terminate) => Some(LoopEnd::Terminate),
            _ => None,
        },
        _ => None,
    }
}

/// The service loop: a WaitSet with the process's wake-up event and an interval attached;
/// `step` runs on every wake-up (an event or the interval) and returns false when the
/// service's work is done. SIGINT and SIGTERM end the loop cleanly: the caller's ports drop
/// after it returns, and iceoryx2 removes what they held.
pub fn run_loop<F: FnMut() -> Result<bool, RuntimeError>>(wake: &Wake, interval: core::time::Duration, step: F) -> Result<LoopEnd, RuntimeError> {
    run_loop_io(wake, &[], interval, step)
}

/// [`run_loop`] that also wakes when a datagram arrives on any of `links` (a wire protocol's
/// socket), so a frame from the network is handled at once rather than at the next interval.
pub fn run_loop_io<F: FnMut() -> Result<bool, RuntimeError>>(wake: &Wake, links: &[&UdpLink], interval: core::time::Duration, step: F) -> Result<LoopEnd, RuntimeError> {
    run_loop_io_raw(wake, links, None, interval, step)
}

/// [`run_loop_io`] that also wakes on a raw Ethernet socket's frames.
pub fn run_loop_io_raw<F: FnMut() -> Result<bool, RuntimeError>>(wake: &Wake, links: &[&UdpLink], raw: Option<&RawLink>, interval: core::time::Duration, step: F) -> Result<LoopEnd, RuntimeError> {
    run_loop_on(wake, IoSources { udp: links, raw, ..Default::default() }, interval, step)
}

/// What a service loop wakes on besides its event and its interval.
#[derive(Default, Clone, Copy)]
pub struct IoSources<'a> {
    pub udp: &'a [&'a UdpLink],
    pub raw: Option<&'a RawLink>,
    pub serial: &'a [&'a SerialLink],
    /// A deadline at µs precision (the WaitSet's interval is whole milliseconds): the loop
    /// takes its expiry before the step of the wake it fired in, and the step arms the next.
    pub timer: Option<&'a TickTimer>,
    /// Rung by another thread of the process; taken before the step of the wake it rang in.
    pub doorbell: Option<&'a Doorbell>,
}

/// [`run_loop`] that also wakes on every source in `io`.
pub fn run_loop_on<F: FnMut() -> Result<bool, RuntimeError>>(wake: &Wake, io: IoSources<'_>, interval: core::time::Duration, mut step: F) -> Result<LoopEnd, RuntimeError> {
    let ws = WaitSetBuilder::new().create::<ipc::Service>().map_err(WaitSetError::from)?;
    let _event = ws.attach_notification(&wake.listener).map_err(WaitSetError::attach("wake event"))?;
    let mut _links = Vec::with_capacity(io.udp.len());
    for l in io.udp {
        _links.push(ws.attach_notification(*l).map_err(WaitSetError::attach("udp link"))?);
    }
    let _raw = match io.raw {
        Some(r) => Some(ws.attach_notification(r).map_err(WaitSetError::attach("raw link"))?),
        None => None,
    };
    let mut _serial = Vec::with_capacity(io.serial.len());
    for l in io.serial {
        _serial.push(ws.attach_notification(*l).map_err(WaitSetError::attach("serial line"))?);
    }
    let timer = match io.timer {
        Some(t) => Some(ws.attach_notification(t).map_err(WaitSetError::attach("timer"))?),
        None => None,
    };
    let doorbell = match io.doorbell {
        Some(d) => Some(ws.attach_notification(d).map_err(WaitSetError::attach("doorbell"))?),
        None => None,
    };
    let _tick = ws.attach_interval(interval).map_err(WaitSetError::attach("interval"))?;
    wake.take_nice()?;
    if wake.wait_strategy() == WaitStrategy::Spin {
        // Never waits: the WaitSet (and its interval) only hold the attachments.
        return Ok(spin(wake, &mut step)?.unwrap_or(LoopEnd::Done));
    }
    let mut failure = None;
    let mut done = false;
    loop {
        let r = ws
            .wait_and_process_once(|id| {
                // Empty what woke it (each is a read: the EKF wakes ≈ 2.6 kHz on its samples,
                // and clearing the timer and the doorbell on every wake cost as many reads
                // again), and the event's listener on every wake whatever woke it: iceoryx2
                // 0.10's event sends a notifier's datagram only when the listener is idle,
                // and a listener that empties its socket while a second notifier is between
                // sending and marking it notified is left marked with nothing to read, deaf
                // to every later notification until it is read (see `drain_wake`). The step
                // drains every subscriber anyway; a listener that cannot be read ends the loop
                // rather than spin on it.
                if let Err(e) = drain_wake(wake) {
                    failure = Some(e);
                    return CallbackProgression::Stop;
                }
                if let Err(e) = wake.beat() {
                    failure = Some(e);
                    return CallbackProgression::Stop;
                }
                if let Some(Err(e)) = io.timer.zip(timer.as_ref()).filter(|(_, g)| id.has_event_from(g)).map(|(t, _)| t.clear()) {
                    failure = Some(RuntimeError::Io { topic: "timer", reason: e.to_string() });
                    return CallbackProgression::Stop;
                }
                if let Some(Err(e)) = io.doorbell.zip(doorbell.as_ref()).filter(|(_, g)| id.has_event_from(g)).map(|(d, _)| d.clear()) {
                    failure = Some(RuntimeError::Io { topic: "doorbell", reason: e.to_string() });
                    return CallbackProgression::Stop;
                }
                match step() {
                    Ok(true) => CallbackProgression::Continue,
                    Ok(false) => {
                        done = true;
                        CallbackProgression::Stop
                    }
                    Err(e) => {
                        failure = Some(e);
                        CallbackProgression::Stop
                    }
                }
            })
            .map_err(WaitSetError::from)?;
        if let Some(e) = failure {
            return Err(e);
        }
        if done {
            return Ok(LoopEnd::Done);
        }
        if let Some(end) = loop_end(r) {
            return Ok(end);
        }
        if wake.should_end() {
            return Ok(LoopEnd::Orphaned);
        }
        if let Some(end) = spin(wake, &mut step)? {
            return Ok(end);
        }
    }
}

/// Reads the wake event's listener. Done on every wake-up, not only the event's own: in
/// iceoryx2 0.10 (iceoryx2-cal `event::common`) a notifier sends its datagram only when the
/// listener's state is idle, marking it notified after the send, and the listener resets the
/// state before emptying its socket; a second notifier's datagram sent in between is emptied
/// with the first's while its mark stays, so every later notifier sees "notified" and sends
/// nothing, and the listener's descriptor never becomes readable again. Only a read resets
/// the mark. Seen as a lockstep run that stepped only on its 10 ms interval (a 7 s run took
/// 100 s to 200 s, a third of the runs here, from the start: strace showed the plant's every
/// wait time out); reading at the interval's wake-up bounds such a loss to one interval.
fn drain_wake(wake: &Wake) -> Result<(), RuntimeError> {
    wake.listener.try_wait(|_| {}).map(|_| ()).map_err(|e| RuntimeError::Transfer { topic: "wake", source: e.into() })
}

/// The spin phase of a [`WaitStrategy`] after a wake-up: `step` again and again, busy, for
/// the strategy's time (for ever with [`WaitStrategy::Spin`]), so a sample that arrives in it
/// is taken without the wake-up's scheduler latency. The wake event is drained at every turn
/// (its notifications would otherwise fill the listener's queue), the heartbeat beats, and a
/// SIGINT or SIGTERM ends the loop as in the WaitSet. `Some` ends the loop.
fn spin<F: FnMut() -> Result<bool, RuntimeError>>(wake: &Wake, step: &mut F) -> Result<Option<LoopEnd>, RuntimeError> {
    use iceoryx2_bb_posix::signal::{NonFatalFetchableSignal, SignalHandler};
    let until = match wake.wait_strategy() {
        WaitStrategy::Event => return Ok(None),
        WaitStrategy::Spin => u64::MAX,
        WaitStrategy::SpinThenEvent { spin_ns } => monotonic_ns().saturating_add(spin_ns),
    };
    let mut drained_ns = 0u64;
    loop {
        match SignalHandler::last_signal() {
            Some(NonFatalFetchableSignal::Interrupt) => return Ok(Some(LoopEnd::Interrupt)),
            Some(NonFatalFetchableSignal::Terminate) => return Ok(Some(LoopEnd::Terminate)),
            _ => {}
        }
        // A read of the listener is a system call: not on every turn.
        let now = monotonic_ns();
        if now.saturating_sub(drained_ns) >= SPIN_DRAIN_NS {
            drained_ns = now;
            drain_wake(wake)?;
        }
        wake.beat()?;
        if !step()? {
            return Ok(Some(LoopEnd::Done));
        }
        if wake.should_end() {
            return Ok(Some(LoopEnd::Orphaned));
        }
        if monotonic_ns() >= until {
            return Ok(None);
        }
        core::hint::spin_loop();
    }
}

/// How a service's loop waits for its next input (the manifest's `wait`, per service).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum WaitStrategy {
    /// Sleep in the WaitSet until an event, a datagram or the interval wakes it: no CPU
    /// while idle, a scheduler wake-up (tens of µs on a loaded core) per sample.
    #[default]
    Event,
    /// Never sleep: step continuously. The lowest latency, a whole core: only for a loop
    /// pinned alone on an isolated core.
    Spin,
    /// After each wake-up, spin this long (ns) before sleeping again: a sample that follows
    /// within it (the next hop's answer, a burst) is taken without a wake-up.
    SpinThenEvent { spin_ns: u64 },
}

/// How often a spinning loop empties its wake event's queue (ns): the notifications of a
/// 1 kHz publisher in a millisecond fit it many times over.
pub const SPIN_DRAIN_NS: u64 = 1_000_000;

/// The longest spin of [`WaitStrategy::SpinThenEvent`] (µs): past a control period it is a
/// spin that never sleeps.
pub const MAX_SPIN_US: u64 = 10_000;

impl WaitStrategy {
    /// "event", "spin" or "spin-then-event:US" (1 ≤ US ≤ [`MAX_SPIN_US`]).
    pub fn parse(s: &str) -> Result<Self, String> {
        match s {
            "event" => Ok(Self::Event),
            "spin" => Ok(Self::Spin),
            _ => {
                let us = s.strip_prefix("spin-then-event:").ok_or_else(|| format!("`{s}`: the wait is \"event\", \"spin\" or \"spin-then-event:US\""))?;
                let us: u64 = us.parse().map_err(|_| format!("`{s}`: the spin time is a whole number of µs"))?;
                if !(1..=MAX_SPIN_US).contains(&us) {
                    return Err(format!("`{s}`: the spin time is 1..={MAX_SPIN_US} µs"));
                }
                Ok(Self::SpinThenEvent { spin_ns: us * 1000 })
            }
        }
    }

    /// The text [`Self::parse`] reads.
    pub fn name(&self) -> String {
        match self {
            Self::Event => "event".into(),
            Self::Spin => "spin".into(),
            Self::SpinThenEvent { spin_ns } => format!("spin-then-event:{}", spin_ns / 1000),
        }
    }
}

/// An event listener (a service's heartbeat) that a poll reads with `try_wait`.
pub type EventListener = Listener<ipc::Service>;

/// The supervisor's loop: a WaitSet with an interval only, `step` at every tick (it returns
/// false to end). Nothing else wakes it: what it watches (heartbeats, topics) it reads at its
/// tick, so a set publishing thousands of samples a second costs it one wake-up per interval,
/// not one per sample. SIGINT and SIGTERM end it as in [`run_loop`].
pub fn poll_loop<F: FnMut() -> Result<bool, RuntimeError>>(interval: core::time::Duration, mut step: F) -> Result<LoopEnd, RuntimeError> {
    let ws = WaitSetBuilder::new().create::<ipc::Service>().map_err(WaitSetError::from)?;
    let _tick = ws.attach_interval(interval).map_err(WaitSetError::attach("interval"))?;
    loop {
        let r = ws.wait_and_process_once(|_| CallbackProgression::Continue).map_err(WaitSetError::from)?;
        if !step()? {
            return Ok(LoopEnd::Done);
        }
        if let Some(end) = loop_end(r) {
            return Ok(end);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::os::monotonic_ns;
    use crate::ports::Ports;

    fn unique() -> String {
        format!("test{}x{}", std::process::id(), monotonic_ns() % 1_000_000_007)
    }

    #[test]
    fn wait_strategies_parse_and_name_themselves() {
        for (t, w) in [("event", WaitStrategy::Event), ("spin", WaitStrategy::Spin), ("spin-then-event:50", WaitStrategy::SpinThenEvent { spin_ns: 50_000 })] {
            assert_eq!(WaitStrategy::parse(t).unwrap(), w);
            assert_eq!(w.name(), t);
        }
        for bad in ["", "poll", "spin-then-event:", "spin-then-event:0", "spin-then-event:-5", "spin-then-event:20000", "spin-then-event:1.5"] {
            assert!(WaitStrategy::parse(bad).is_err(), "{bad}");
        }
    }

    /// A datagram sent from another thread `after`; the loop's step counts its calls and the
    /// times between them, and ends once `frames` datagrams came.
    fn step_stats(strategy: WaitStrategy, frames: usize, after: std::time::Duration) -> (u64, std::time::Duration, std::time::Duration) {
        let ns = unique();
        let ports = Ports::new("omav-runtime-test-spin", &ns).unwrap();
        let wake = ports.wake_listener("spin-test").unwrap();
        wake.set_wait(strategy);
        let link = UdpLink::bind("127.0.0.1:0".parse().unwrap()).unwrap();
        let to = link.local_addr().unwrap();
        let sender = std::thread::spawn(move || {
            let s = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
            for _ in 0..frames {
                std::thread::sleep(after);
                s.send_to(b"frame", to).unwrap();
            }
        });
        let (mut calls, mut got, mut buf) = (0u64, 0usize, [0u8; 64]);
        let (mut last, mut max_gap) = (std::time::Instant::now(), std::time::Duration::ZERO);
        let t0 = std::time::Instant::now();
        // A 10 s interval: only a datagram (or the spin) steps the loop within the test.
        run_loop_io(&wake, &[&link], core::time::Duration::from_secs(10), || {
            calls += 1;
            max_gap = max_gap.max(last.elapsed());
            last = std::time::Instant::now();
            while link.try_recv(&mut buf).map_err(|e| RuntimeError::Io { topic: "udp", reason: e.to_string() })?.is_some() {
                got += 1;
            }
            Ok(got < frames)
        })
        .unwrap();
        sender.join().unwrap();
        (calls, max_gap, t0.elapsed())
    }

    #[test]
    fn a_spinning_loop_steps_without_waiting_and_a_spin_then_event_loop_sleeps_after_its_spin() {
        // Spin: stepped continuously while nothing comes (thousands of calls in 100 ms, never
        // a gap of a scheduler's sleep), and the datagram is taken.
        let (calls, gap, took) = step_stats(WaitStrategy::Spin, 1, std::time::Duration::from_millis(100));
        assert!(calls > 1000 && gap < std::time::Duration::from_millis(50) && took < std::time::Duration::from_secs(5), "{calls} {gap:?} {took:?}");
        // Event: one step per datagram (and none between).
        let (calls, _, took) = step_stats(WaitStrategy::Event, 2, std::time::Duration::from_millis(100));
        assert!(calls <= 4 && took < std::time::Duration::from_secs(5), "{calls} {took:?}");
        // Spin then event, 20 ms: it spins after each datagram, then sleeps until the next
        // (a gap of about the 300 ms between them).
        let (calls, gap, took) = step_stats(WaitStrategy::SpinThenEvent { spin_ns: 20_000_000 }, 2, std::time::Duration::from_millis(300));
        assert!(calls > 100 && gap > std::time::Duration::from_millis(150) && took < std::time::Duration::from_secs(5), "{calls} {gap:?} {took:?}");
    }

    #[test]
    fn a_waitset_wakes_on_a_datagram() {
        let ns = unique();
        let ports = Ports::new("omav-runtime-test4", &ns).unwrap();
        let wake = ports.wake_listener("udp-test").unwrap();
        let link = UdpLink::bind("127.0.0.1:0".parse().unwrap()).unwrap();
        let to = link.local_addr().unwrap();
        let sender = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        sender.send_to(b"frame", to).unwrap();
        let mut got = Vec::new();
        let mut buf = [0u8; 64];
        // A 10 s interval: only the datagram can wake the loop within the test.
        let t0 = std::time::Instant::now();
        run_loop_io(&wake, &[&link], core::time::Duration::from_secs(10), || {
            while let Some((n, _)) = link.try_recv(&mut buf).map_err(|e| RuntimeError::Io { topic: "udp", reason: e.to_string() })? {
                got.push(buf[..n].to_vec());
            }
            Ok(got.is_empty())
        })
        .unwrap();
        assert_eq!(got, vec![b"frame".to_vec()]);
        assert!(t0.elapsed() < std::time::Duration::from_secs(5));
    }

    /// Empties a listener's socket behind iceoryx2's back, as its own drain does when a second
    /// notifier's datagram lands between the first's send and its "notified" mark: the mark
    /// stays with nothing to read.
    fn deafen(wake: &Wake) {
        use iceoryx2_bb_posix::file_descriptor::FileDescriptorBased;
        let fd = unsafe { wake.listener.file_descriptor().native_handle() };
        let mut buf = [0u8; 64];
        while unsafe { libc::recv(fd, buf.as_mut_ptr().cast(), buf.len(), libc::MSG_DONTWAIT) } > 0 {}
    }

    fn readable(wake: &Wake) -> bool {
        use iceoryx2_bb_posix::file_descriptor::FileDescriptorBased;
        let mut p = libc::pollfd { fd: unsafe { wake.listener.file_descriptor().native_handle() }, events: libc::POLLIN, revents: 0 };
        unsafe { libc::poll(&mut p, 1, 0) == 1 }
    }

    #[test]
    fn a_listener_left_marked_with_nothing_to_read_hears_again_after_any_wake_up() {
        let ns = unique();
        let ports = Ports::new("omav-runtime-test-deaf", &ns).unwrap();
        let wake = ports.wake_listener("deaf-test").unwrap();
        let waker = ports.waker("deaf-test").unwrap();
        waker.wake().unwrap();
        deafen(&wake);
        // The state worked around: marked notified, a notification sends nothing.
        waker.wake().unwrap();
        assert!(!readable(&wake), "iceoryx2's event sent a datagram to a listener marked notified: the workaround in drain_wake may go");
        // A datagram wakes the loop (its 10 s interval cannot within the test); the step then
        // notifies the event, which must wake it again: the wake-up read the listener.
        let link = UdpLink::bind("127.0.0.1:0".parse().unwrap()).unwrap();
        std::net::UdpSocket::bind("127.0.0.1:0").unwrap().send_to(b"frame", link.local_addr().unwrap()).unwrap();
        let mut steps = 0;
        let mut buf = [0u8; 64];
        let t0 = std::time::Instant::now();
        run_loop_io(&wake, &[&link], core::time::Duration::from_secs(10), || {
            while link.try_recv(&mut buf).map_err(|e| RuntimeError::Io { topic: "udp", reason: e.to_string() })?.is_some() {}
            steps += 1;
            if steps == 1 {
                waker.wake()?;
            }
            Ok(steps < 2)
        })
        .unwrap();
        assert_eq!(steps, 2);
        assert!(t0.elapsed() < std::time::Duration::from_secs(5), "woken by the interval, not the event: {:?}", t0.elapsed());
    }
}
