//! The ports every service shell builds: publishers that wake their topic's consumers and
//! notify its "published" event (the supervisor's deadline watch), the lockstep's tick
//! acknowledgements and readiness, and the wire drivers' `system/link` reports. Every queue
//! depth and limit is a named constant here, passed explicitly.

use crate::{consumers, ServiceArgs, ServiceError, ServiceId};
use omav_messages::topics as t;
use omav_messages::{Header, LinkStatus, TickAck};
use omav_runtime::{Ports, Qos, RuntimeError, TypedPublisher, TypedSubscriber, Wake, Waker};

/// A tick value on `sim/ack` meaning "my ports are up" (sent until the first clock arrives).
pub const READY_TICK: u64 = u64::MAX;

/// How often a waiting service wakes without an event (to resend readiness and to notice a
/// stalled peer).
pub const IDLE_INTERVAL: core::time::Duration = core::time::Duration::from_millis(10);

/// Topic queue sizes of the process set. A lockstep tick puts at most two messages of a topic
/// in flight. In real time at 1 kHz, a consumer may fall 256 ms behind before the oldest sample
/// is overwritten (and then shows as a sequence gap): the recorder runs at nice 10 and under a
/// loaded machine lost samples with 32. Seven services, the collector, the watch and the
/// latency tool may read `sim/clock`; a restarted recorder opens its ports beside its dead
/// predecessor's (the supervisor does not wait for the cleaning): twelve.
pub const TOPIC_QOS: Qos = Qos { history_size: 0, subscriber_buffer: 256, max_publishers: 1, max_subscribers: 12, max_nodes: 16, safe_overflow: true };

/// `system/link` has a publisher in each wire driver (three) and a spare.
pub const LINK_QOS: Qos = Qos { history_size: 0, subscriber_buffer: 64, max_publishers: 4, max_subscribers: 4, max_nodes: 8, safe_overflow: true };

/// `sim/ack` has a publisher in every service.
pub const ACK_QOS: Qos = Qos { history_size: 0, subscriber_buffer: 256, max_publishers: 14, max_subscribers: 4, max_nodes: 16, safe_overflow: true };

/// The limits a topic's iceoryx2 service is opened with, by its name.
pub fn qos_of(topic: &str) -> &'static Qos {
    if topic == t::SIM_ACK.name {
        &ACK_QOS
    } else if topic == t::SYSTEM_LINK.name {
        &LINK_QOS
    } else {
        &TOPIC_QOS
    }
}

/// How often a wire driver reports its link on `system/link` (ns).
pub const LINK_REPORT_PERIOD_NS: u64 = 100_000_000;

/// The next sample's time after one sent at `now_ns` that was due at `due_ns`: a period
/// after it was due, so that the poll's lateness does not lower the rate (a 100 Hz topic
/// polled every 5 ms would go at 67-100 Hz from its send time; the ground link and `omav view`
/// decimate with it), but never a burst to catch
/// up a period missed (then a period from now).
pub fn due_next(due_ns: u64, now_ns: u64, period_ns: u64) -> u64 {
    let next = due_ns.saturating_add(period_ns);
    if next > now_ns {
        next
    } else {
        now_ns.saturating_add(period_ns)
    }
}

/// A service's node (named `omav-<me>` in the run's namespace) and its wake-up listener.
pub fn open(args: &ServiceArgs, me: &str) -> Result<(Ports, Wake), ServiceError> {
    let p = Ports::new(&format!("omav-{me}"), &args.namespace)?;
    let wake = p.wake_listener(me)?;
    if let Some(n) = args.nice {
        wake.nice_once_running(n);
    }
    wake.set_wait(args.wait);
    // The plant ends the run itself; every other service ends with it even when nobody is
    // left to stop it.
    if me != crate::Service::Plant.name() {
        wake.end_when(ORPHAN_POLL, orphan_rule(args.namespace.clone(), me));
    } else if args.lockstep {
        // In lockstep the plant waits for the collector's acknowledgement of every tick, and
        // the collector is the supervisor's: with the supervisor gone the run cannot go on.
        let parent = omav_runtime::parent_pid();
        wake.end_when(ORPHAN_POLL, move || omav_runtime::parent_pid() != parent);
    }
    Ok((p, wake))
}

/// How long a service whose supervisor died goes on once its set's plant is gone (the end of
/// the run, or the plant's death): the bridge's failsafe frames have gone out by then.
pub const ORPHAN_GRACE_NS: u64 = 1_000_000_000;
/// How often the orphan rule looks: its parent on every look, /proc only once orphaned.
pub const ORPHAN_POLL: core::time::Duration = core::time::Duration::from_millis(100);

/// A service ends by itself when its supervisor (its parent at start) has died and its
/// set's plant has been gone for [`ORPHAN_GRACE_NS`]: with the supervisor alive, stopping is
/// the supervisor's; with the plant alive, the set flies on (a new supervisor may adopt it).
fn orphan_rule(namespace: String, me: &str) -> impl FnMut() -> bool + 'static {
    let parent = omav_runtime::parent_pid();
    let me = me.to_string();
    let mut plant_gone_since: Option<u64> = None;
    let mut told = false;
    move || {
        if omav_runtime::parent_pid() == parent {
            return false;
        }
        if !told {
            told = true;
            tracing::warn!(service = %me, supervisor = parent, "the supervisor is gone: this service ends when its set's plant does");
        }
        if crate::procs::plant_alive(&namespace) {
            plant_gone_since = None;
            return false;
        }
        let now = omav_runtime::monotonic_ns();
        let ended = now.saturating_sub(*plant_gone_since.get_or_insert(now)) >= ORPHAN_GRACE_NS;
        if ended {
            tracing::warn!(service = %me, "the supervisor and the plant are gone: ending");
        }
        ended
    }
}

/// Consumers that read in real time by polling, not woken by the samples they read.
pub const POLLED_IN_REAL_TIME: [&str; 1] = ["collector"];

/// A publisher and the wakers of its topic's consumers.
pub struct Out<M: omav_messages::Message> {
    publ: TypedPublisher<M>,
    wakers: Vec<Waker>,
    /// Keep the producer's header (lockstep) or stamp seq and publish time here (real time).
    as_is: bool,
}

impl<M: omav_messages::Message> Out<M> {
    pub fn new(ports: &Ports, topic: &t::Topic<M>, q: &Qos, as_is: bool, me: &str) -> Result<Self, RuntimeError> {
        let publ = ports.publisher(topic, q)?;
        let mut wakers = Vec::new();
        // In real time the supervisor's collector polls (`COLLECTOR_INTERVAL` in
        // omav-supervisor): it is not woken by each sample. In lockstep it acknowledges every
        // tick, so it is.
        for c in consumers(topic.name).into_iter().filter(|c| *c != me && (as_is || !POLLED_IN_REAL_TIME.contains(c))) {
            wakers.push(ports.waker(c)?);
        }
        Ok(Self { publ, wakers, as_is })
    }

    pub fn send(&mut self, m: M) -> Result<(), RuntimeError> {
        if self.as_is {
            self.publ.send_as_is(m)?;
        } else {
            // Real time: seq and publish time stamped here; the sample's origin is kept.
            self.publ.publish(m)?;
        }
        for w in &self.wakers {
            w.wake()?;
        }
        Ok(())
    }
}

/// The tick acknowledgements a service sends.
pub struct Acks {
    out: Out<TickAck>,
    id: ServiceId,
}

impl Acks {
    pub fn new(ports: &Ports, id: ServiceId, me: &str) -> Result<Self, RuntimeError> {
        Ok(Self { out: Out::new(ports, &t::SIM_ACK, &ACK_QOS, true, me)?, id })
    }

    pub fn ack(&mut self, tick: u64) -> Result<(), RuntimeError> {
        self.out.send(TickAck { header: Header { seq: 0, stamp_ns: 0, origin_ns: 0, publish_ns: omav_runtime::monotonic_ns() }, tick, service: self.id as u8 })
    }
}

/// Readiness: until its first clock (or first input), a service says "my ports are up" at
/// every wake-up, at most every [`READY_POKE_NS`] (a spinning loop wakes continuously); the
/// plant starts only when every service has, so nothing of tick 0 is lost.
#[derive(Debug, Default)]
pub struct Ready {
    pub seen: bool,
    /// When it last said so (monotonic ns; 0: never).
    poked_ns: u64,
}

/// The shortest time between two readiness acknowledgements of one service (ns).
pub const READY_POKE_NS: u64 = 1_000_000;

impl Ready {
    pub fn poke(&mut self, acks: &mut Acks) -> Result<(), RuntimeError> {
        if !self.seen {
            let now = omav_runtime::monotonic_ns();
            if self.poked_ns == 0 || now.saturating_sub(self.poked_ns) >= READY_POKE_NS {
                self.poked_ns = now;
                acks.ack(READY_TICK)?;
            }
        }
        Ok(())
    }
}

/// A wire driver's clock: the set's ticks into its [`crate::clock::Stamper`], and its
/// readiness said until the first tick is seen. [`Self::tick`] at every wake-up.
pub struct ClockIn {
    sub: TypedSubscriber<omav_messages::SimClock>,
    acks: Acks,
    ready: Ready,
    pub stamper: crate::clock::Stamper,
}

impl ClockIn {
    pub fn new(ports: &Ports, service: crate::Service, args: &ServiceArgs) -> Result<Self, RuntimeError> {
        Ok(Self {
            sub: ports.subscriber(&t::SIM_CLOCK, &TOPIC_QOS)?,
            acks: Acks::new(ports, service.id(), service.name())?,
            ready: Ready::default(),
            stamper: crate::clock::Stamper::new(args.source.restamps()),
        })
    }

    /// Readiness (until the clock is seen), and the ticks that came.
    pub fn tick(&mut self) -> Result<(), RuntimeError> {
        self.ready.poke(&mut self.acks)?;
        let (ready, stamper) = (&mut self.ready, &mut self.stamper);
        drain(&mut self.sub, |c| {
            ready.seen = true;
            stamper.on_clock(&c);
        })
    }
}

/// Where a driver's raw frames come from. In simulation: the plant's `hw/*` topic. On the
/// wire: the device (Rokubi over EtherCAT, NatNet, MAVLink), behind the same trait.
pub trait Source<M> {
    /// The next frame, if one is waiting.
    fn next_frame(&mut self) -> Result<Option<M>, RuntimeError>;
}

impl<M: omav_messages::Message> Source<M> for TypedSubscriber<M> {
    fn next_frame(&mut self) -> Result<Option<M>, RuntimeError> {
        self.receive()
    }
}

/// Drains a subscriber into a callback, in arrival order.
pub fn drain<M: omav_messages::Message, F: FnMut(M)>(sub: &mut TypedSubscriber<M>, mut f: F) -> Result<(), RuntimeError> {
    while let Some(m) = sub.receive()? {
        f(m);
    }
    Ok(())
}

/// What a link is, from what its driver says and how long ago its last frame came.
fn fresh_state(said: u8, silent_ns: u64) -> u8 {
    if said == omav_messages::link::UP && silent_ns > LINK_STALE_NS {
        omav_messages::link::DOWN
    } else {
        said
    }
}

/// A wire driver's `system/link` publisher, at most every [`LINK_REPORT_PERIOD_NS`].
/// It is up only on fresh traffic: a link its driver calls up whose frame count has not moved
/// for [`LINK_STALE_NS`] is reported down (a server that stopped streaming, a SubDevice that
/// no longer answers), whatever its handshake said once.
pub struct LinkOut {
    out: Out<LinkStatus>,
    link: u8,
    at: u64,
    state: Option<u8>,
    me: &'static str,
    frames_seen: u64,
    fresh_at: u64,
}

/// A link with no new frame for this long is down (ns): ten frames of the slowest stream
/// (the motion capture's, 100 Hz), so a loaded machine's jitter does not flap it.
pub const LINK_STALE_NS: u64 = 100_000_000;

impl LinkOut {
    pub fn new(p: &Ports, link: u8, me: &'static str) -> Result<Self, ServiceError> {
        Ok(Self { out: Out::new(p, &t::SYSTEM_LINK, &LINK_QOS, false, me)?, link, at: 0, state: None, me, frames_seen: 0, fresh_at: 0 })
    }

    /// Reports the link (at most every [`LINK_REPORT_PERIOD_NS`]): `state` as its driver sees
    /// it, `frames` the good frames so far (their count's movement is the freshness).
    pub fn report(&mut self, state: u8, frames: u64, errors: u64, lost: u64, wkc_errors: u64) -> Result<(), RuntimeError> {
        let now = omav_runtime::monotonic_ns();
        if frames != self.frames_seen {
            self.frames_seen = frames;
            self.fresh_at = now;
        }
        if now.saturating_sub(self.at) < LINK_REPORT_PERIOD_NS {
            return Ok(());
        }
        let state = fresh_state(state, now.saturating_sub(self.fresh_at));
        if self.state != Some(state) {
            // A transition: logged. A flapping link logs at most once per report period,
            // since a state is only taken when it is reported.
            let name = omav_messages::link::state_name(state);
            tracing::info!(service = self.me, link = self.link, state = name, frames, errors, lost, "link {name}");
        }
        self.state = Some(state);
        self.at = now;
        let c = |v: u64| v.min(u32::MAX as u64) as u32;
        self.out.send(LinkStatus {
            header: Header { seq: 0, stamp_ns: now, origin_ns: now, publish_ns: now },
            link: self.link,
            state,
            frames,
            errors: c(errors),
            lost: c(lost),
            wkc_errors: c(wkc_errors),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_rate_is_kept_on_average_whatever_the_poll_and_never_caught_up_in_a_burst() {
        // 100 Hz polled every 5 ms with up to 3 ms of lateness: 100 sends a second.
        let (period, mut due, mut sent) = (10_000_000u64, 0u64, 0u32);
        for k in 0..200u64 {
            let now = k * 5_000_000 + (k * 7 % 4) * 1_000_000;
            if now >= due {
                due = due_next(due, now, period);
                sent += 1;
            }
        }
        assert!((99..=101).contains(&sent), "{sent} in 1 s");
        // After a second without a poll: one sample, then the period again.
        assert_eq!(due_next(10_000_000, 1_000_000_000, period), 1_010_000_000);
    }

    use omav_messages::link;

    #[test]
    fn a_link_is_up_only_on_fresh_traffic() {
        assert_eq!(fresh_state(link::UP, 0), link::UP);
        assert_eq!(fresh_state(link::UP, LINK_STALE_NS), link::UP);
        assert_eq!(fresh_state(link::UP, LINK_STALE_NS + 1), link::DOWN, "its handshake once succeeded, its frames stopped");
        assert_eq!(fresh_state(link::CONNECTING, 10 * LINK_STALE_NS), link::CONNECTING);
    }
}
