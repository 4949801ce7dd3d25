//! The event loops: a WaitSet per process that sleeps until something it consumes was
//! published, a link has a frame, or its interval passes, then runs the service's step. The
//! loop also beats the process's heartbeat and tells a real SIGINT or SIGTERM (which end it)
//! from the EINTR a SIGSTOP/SIGCONT pair leaves behind (which does not). [`watch_loop`] is the
//! supervisor's: it waits on other processes' heartbeats and topics' deadlines.

use crate::error::{RuntimeError, WaitSetError};
use crate::links::{RawLink, UdpLink};
use crate::ports::Wake;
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
pub fn run_loop_io_raw<F: FnMut() -> Result<bool, RuntimeError>>(wake: &Wake, links: &[&UdpLink], raw: Option<&RawLink>, interval: core::time::Duration, mut step: F) -> Result<LoopEnd, RuntimeError> {
    let ws = WaitSetBuilder::new().create::<ipc::Service>().map_err(WaitSetError::from)?;
    let _event = ws.attach_notification(&wake.listener).map_err(WaitSetError::attach("wake event"))?;
    let mut _links = Vec::with_capacity(links.len());
    for l in links {
        _links.push(ws.attach_notification(*l).map_err(WaitSetError::attach("udp link"))?);
    }
    let _raw = match raw {
        Some(r) => Some(ws.attach_notification(r).map_err(WaitSetError::attach("raw link"))?),
        None => None,
    };
    let _tick = ws.attach_interval(interval).map_err(WaitSetError::attach("interval"))?;
    wake.take_nice()?;
    let mut failure = None;
    let mut done = false;
    loop {
        let r = ws
            .wait_and_process_once(|_id| {
                // Empty the event's counter (the step drains every subscriber anyway); a
                // listener that cannot be read ends the loop rather than spin on it.
                if let Err(e) = wake.listener.try_wait(|_| {}) {
                    failure = Some(RuntimeError::Transfer { topic: "wake", source: e.into() });
                    return CallbackProgression::Stop;
                }
                if let Err(e) = wake.beat() {
                    failure = Some(e);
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
}
