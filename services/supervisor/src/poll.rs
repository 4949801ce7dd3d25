//! What the watch reads at each tick: every service's heartbeat (an iceoryx2 event, read with
//! `try_wait`) and every watched topic's samples (a subscriber, of which only the header's
//! `publish_ns` is used, and `sim/clock`'s stamps: the machine's witness, [`crate::witness`]).
//! A deadline miss is a gap between two consecutive samples' publish
//! times over the topic's `deadline_ms`, or a silence that long at a tick; a stall is no
//! heartbeat within `stall_ms`. Until issue 16 each of these was a WaitSet deadline on an
//! event every publisher notified: one syscall per sample in every service and ≈ 6000
//! supervisor wake-ups a second. Polled, the supervisor wakes once per tick, the flight chain
//! notifies nothing extra, and the gaps come from the publishers' own clock (exact, however
//! late the supervisor's tick is).

use crate::witness::MachineWitness;
use omav_kit::ServiceError;
use omav_messages::{for_each_topic, Message};
use omav_runtime::{EventListener, Ports, RuntimeError, TypedSubscriber};

/// What one tick saw of one watched item (heartbeats first, by service, then topics).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Watch {
    /// Item i was heard from (a heartbeat, a sample).
    Seen(usize),
    /// Item i missed its deadline: a heartbeat missing for `stall_ms` (said again every
    /// `stall_ms` while it lasts), or a topic's gap or silence over `deadline_ms` (once per
    /// gap).
    Missed(usize),
}

/// A service's heartbeat.
struct Beat {
    listener: EventListener,
    stall_ns: u64,
    /// The last tick that heard it (or, while it is silent, that said so).
    last_ns: u64,
}

/// Reads a topic's samples, calling back with each one's publish time and stamp.
type Reader = Box<dyn FnMut(&mut dyn FnMut(u64, u64)) -> Result<(), RuntimeError>>;

/// A watched topic.
struct Tap {
    read: Reader,
    deadline_ns: u64,
    /// The newest sample's publish time (0: none yet).
    last_pub_ns: u64,
    /// The current silence was already said at a tick (its gap is not said again).
    silence_said: bool,
    /// Samples read since the start.
    samples: u64,
}

/// Everything the watch polls, and the events of the last tick (allocated once).
pub struct Polled {
    beats: Vec<Beat>,
    taps: Vec<Tap>,
    events: Vec<Watch>,
    /// Whose each miss is: the set's tick source (`sim/clock`, when watched) as the witness
    /// of the machine's stalls.
    witness: MachineWitness,
    witness_tap: Option<usize>,
}

/// The topic whose ticks witness the machine's stalls ([`MachineWitness`]).
pub const WITNESS_TOPIC: &str = "sim/clock";

impl Polled {
    pub fn new() -> Self {
        Self { beats: Vec::new(), taps: Vec::new(), events: Vec::new(), witness: MachineWitness::new(0), witness_tap: None }
    }

    /// Watches a service's heartbeat, silent past `stall_ns`, from `now_ns`.
    pub fn heartbeat(&mut self, p: &Ports, service: &str, stall_ns: u64, now_ns: u64) -> Result<(), ServiceError> {
        assert!(self.taps.is_empty(), "heartbeats are numbered first");
        self.beats.push(Beat { listener: p.heartbeat_listener(service)?, stall_ns, last_ns: now_ns });
        self.events.reserve(2);
        Ok(())
    }

    /// Watches a topic's samples, a gap past `deadline_ns` being a miss. False if no topic has
    /// this name (the manifest is checked against the topics before this).
    pub fn topic(&mut self, p: &Ports, name: &str, deadline_ns: u64) -> Result<bool, ServiceError> {
        let Some(read) = reader(p, name)? else { return Ok(false) };
        if name == WITNESS_TOPIC {
            self.witness_tap = Some(self.taps.len());
        }
        self.taps.push(Tap { read, deadline_ns, last_pub_ns: 0, silence_said: false, samples: 0 });
        self.witness.add_topic();
        self.events.reserve(2);
        Ok(true)
    }

    /// One tick at `now_ns`: reads every heartbeat and every topic, says what happened.
    pub fn poll(&mut self, now_ns: u64) -> Result<&[Watch], RuntimeError> {
        self.events.clear();
        for (i, b) in self.beats.iter_mut().enumerate() {
            let mut heard = false;
            b.listener.try_wait(|_| heard = true).map_err(|e| RuntimeError::Transfer { topic: "alive", source: e.into() })?;
            if heard {
                b.last_ns = now_ns;
                self.events.push(Watch::Seen(i));
            } else if now_ns.saturating_sub(b.last_ns) >= b.stall_ns {
                // Said again one stall period later while the silence lasts.
                b.last_ns = now_ns;
                self.events.push(Watch::Missed(i));
            }
        }
        let n = self.beats.len();
        let witness = &mut self.witness;
        for (j, tap) in self.taps.iter_mut().enumerate() {
            let (mut seen, mut gap) = (false, false);
            let (deadline, said) = (tap.deadline_ns, tap.silence_said);
            let is_witness = self.witness_tap == Some(j);
            let (last, samples) = (&mut tap.last_pub_ns, &mut tap.samples);
            (tap.read)(&mut |publish_ns, stamp_ns| {
                *samples += 1;
                if is_witness {
                    witness.tick(stamp_ns, publish_ns);
                }
                if *last != 0 && publish_ns.saturating_sub(*last) > deadline {
                    if said {
                        // The silence said at a tick ends with this sample.
                        witness.resumed(j, publish_ns);
                    } else if !gap {
                        gap = true;
                        witness.missed(j, deadline, *last, Some(publish_ns));
                    }
                }
                *last = (*last).max(publish_ns);
                seen = true;
            })?;
            if gap {
                self.events.push(Watch::Missed(n + j));
            }
            if seen {
                tap.silence_said = false;
                self.events.push(Watch::Seen(n + j));
            }
            if tap.last_pub_ns != 0 && !tap.silence_said && now_ns.saturating_sub(tap.last_pub_ns) > tap.deadline_ns {
                tap.silence_said = true;
                witness.missed(j, deadline, tap.last_pub_ns, None);
                self.events.push(Watch::Missed(n + j));
            }
        }
        witness.settle();
        Ok(&self.events)
    }
}

impl Polled {
    /// Samples read of the `j`-th watched topic since the start.
    pub fn samples(&self, j: usize) -> u64 {
        self.taps[j].samples
    }

    /// The run's end at `now_ns`: the misses still waiting for a verdict are judged; then the
    /// witness's verdicts and stalls.
    pub fn finish_witness(&mut self, now_ns: u64) -> &MachineWitness {
        self.witness.finish(now_ns);
        &self.witness
    }

    /// Whether the machine's witness ([`WITNESS_TOPIC`]) is watched.
    pub fn has_witness(&self) -> bool {
        self.witness_tap.is_some()
    }
}

impl Default for Polled {
    fn default() -> Self {
        Self::new()
    }
}

/// A subscriber of the topic `name` (its own payload type), read for its headers' publish
/// times and stamps only.
fn reader(p: &Ports, name: &str) -> Result<Option<Reader>, ServiceError> {
    fn boxed<M: Message>(mut s: TypedSubscriber<M>) -> Reader {
        Box::new(move |f: &mut dyn FnMut(u64, u64)| {
            while let Some(m) = s.receive()? {
                f(m.header().publish_ns, m.header().stamp_ns);
            }
            Ok(())
        })
    }
    macro_rules! try_topic {
        ($c:expr, $ty:ty) => {
            if $c.name == name {
                return Ok(Some(boxed(p.subscriber(&$c, omav_kit::qos_of($c.name))?)));
            }
        };
    }
    for_each_topic!(try_topic);
    Ok(None)
}

#[cfg(test)]
mod tests {
    use super::*;
    use omav_kit::Out;
    use omav_messages::topics as t;
    use omav_messages::SensorsFt;

    fn ft(publish_ns: u64) -> SensorsFt {
        let mut m = SensorsFt::default();
        m.header.publish_ns = publish_ns;
        m
    }

    /// Gaps are measured on the publishers' clock: a late tick that finds several samples
    /// says nothing if none of their gaps is over the deadline, and one gap over it is one
    /// miss, said once (not again when the silence was already said at a tick).
    #[test]
    fn a_gap_over_the_deadline_is_one_miss_and_a_late_tick_is_none() {
        let ns = format!("polltest{}", std::process::id());
        let p = Ports::new("omav-polltest", &ns).unwrap();
        let mut w = Polled::new();
        assert!(w.topic(&p, t::SENSORS_FT.name, 5_000_000).unwrap());
        assert!(!w.topic(&p, "no/such", 5_000_000).unwrap());
        let mut o = Out::new(&p, &t::SENSORS_FT, &omav_kit::TOPIC_QOS, true, "polltest").unwrap();
        // Nothing yet: no miss before the first sample.
        assert_eq!(w.poll(100_000_000).unwrap(), &[]);
        for k in 0..5u64 {
            o.send(ft(1_000_000_000 + k * 1_000_000)).unwrap();
        }
        // The tick comes 50 ms after the last sample was published, but read by publish time
        // the samples came every 1 ms; the silence since is the tick's to say.
        assert_eq!(w.poll(1_004_000_000 + 2_000_000).unwrap(), &[Watch::Seen(0)]);
        assert_eq!(w.poll(1_004_000_000 + 6_000_000).unwrap(), &[Watch::Missed(0)], "silent 6 ms past a 5 ms deadline");
        assert_eq!(w.poll(1_004_000_000 + 20_000_000).unwrap(), &[], "said once");
        // The silence ends: the gap is the one already said.
        o.send(ft(1_030_000_000)).unwrap();
        assert_eq!(w.poll(1_031_000_000).unwrap(), &[Watch::Seen(0)]);
        // A gap no tick saw (the supervisor late): said from the samples.
        o.send(ft(1_040_000_000)).unwrap();
        o.send(ft(1_041_000_000)).unwrap();
        assert_eq!(w.poll(1_042_000_000).unwrap(), &[Watch::Missed(0), Watch::Seen(0)]);
    }
}
