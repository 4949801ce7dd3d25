//! Whose deadline miss: the machine's or the stack's. The set's tick source (`sim/clock`: the
//! plant in simulation, the clock service on the vehicle) is its highest-priority process and
//! does almost nothing but keep time, so it is the set's own cyclictest: each tick is due at
//! a known instant (tick 0's plus k periods), and a tick published more than a period after it
//! was due means that nothing of the set could run then: the machine stalled (a hypervisor
//! that took the CPU, the kernel, a process of higher priority). No extra wake-up pays for
//! this: the watch reads the clock's samples anyway.
//!
//! A miss is the gap [a, b] over a topic's deadline (a = the last sample's publish time, b =
//! the next one's). It is the machine's when the witness's stalls explain it: the gap less its
//! overlap with the stalls is within the deadline (without the stall, no miss). Otherwise it
//! is the stack's. The rule is strict on purpose: a machine that stalls only the CPU the
//! witness is not on shows no stall, and the miss stays the stack's; a safety case may excuse
//! only what the witness saw. A stop of the tick source itself (an injected `stop:plant`, or
//! `omav fault stop plant`) looks to the witness like the machine: fault runs read their
//! misses with that in mind.

/// A witness tick published more than this after it was due is a stall of the machine (ns):
/// one period of the 1 kHz clock, the tick clock's own definition of a late tick
/// (services/kit/src/clock.rs).
pub const STALL_NS: u64 = 1_000_000;
/// The witness's stalls kept (merged intervals, newest last): far more than the misses still
/// waiting for a verdict can reach back to (a few ticks of the watch).
pub const MAX_STALLS: usize = 256;
/// Misses waiting for their verdict (their gap's end, or the witness's tick due at that end,
/// not yet seen). A watch tick finds a few at most; if full, the oldest is judged at once on
/// what is known.
pub const MAX_PENDING: usize = 64;

/// The stalls of the machine the witness saw, as the runs report them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MachineStalls {
    pub count: u64,
    pub longest_ms: f64,
    pub total_ms: f64,
}

/// One miss waiting for its verdict.
#[derive(Debug, Clone, Copy)]
struct Pending {
    topic: usize,
    deadline_ns: u64,
    from_ns: u64,
    /// The gap's end: the next sample's publish time (None while the silence lasts).
    to_ns: Option<u64>,
}

/// The stall intervals of the witness and the verdicts on the misses.
#[derive(Debug, Clone)]
pub struct MachineWitness {
    /// The smallest (publish − stamp) seen: tick 0's monotonic time plus the clock's own
    /// publish delay (ns). A tick's lateness is its (publish − stamp) less this.
    base_ns: Option<u64>,
    /// The newest witness tick's due time (monotonic ns).
    due_ns: u64,
    stalls: std::collections::VecDeque<(u64, u64)>,
    pending: std::collections::VecDeque<Pending>,
    /// Per topic: misses judged the machine's, and all judged.
    machine: Vec<u64>,
    judged: Vec<u64>,
    /// Stalls seen, the longest and the total (ns).
    pub stall_count: u64,
    pub longest_stall_ns: u64,
    pub total_stall_ns: u64,
}

impl MachineWitness {
    /// Watches one more topic (numbered from 0 in the order added; at start-up).
    pub fn add_topic(&mut self) {
        self.machine.push(0);
        self.judged.push(0);
    }

    /// A witness for `topics` watched topics.
    pub fn new(topics: usize) -> Self {
        Self {
            base_ns: None,
            due_ns: 0,
            stalls: std::collections::VecDeque::with_capacity(MAX_STALLS),
            pending: std::collections::VecDeque::with_capacity(MAX_PENDING),
            machine: vec![0; topics],
            judged: vec![0; topics],
            stall_count: 0,
            longest_stall_ns: 0,
            total_stall_ns: 0,
        }
    }

    /// A witness tick: its set-time stamp and its publish time. Ticks arrive in order; a tick
    /// that comes before the newest's stamp (a restarted clock replaying nothing) is ignored.
    pub fn tick(&mut self, stamp_ns: u64, publish_ns: u64) {
        let offset = publish_ns.saturating_sub(stamp_ns);
        let base = *self.base_ns.get_or_insert(offset);
        // A smaller offset is a truer one (the first ticks may come late, at the start-up).
        let base = if offset < base {
            self.base_ns = Some(offset);
            offset
        } else {
            base
        };
        let due = base + stamp_ns;
        self.due_ns = self.due_ns.max(due);
        let late = publish_ns.saturating_sub(due);
        if late <= STALL_NS {
            return;
        }
        // The witness could not run from when the tick was due until it went out. A burst of
        // catch-up ticks after one stall gives overlapping windows: merged into one.
        match self.stalls.back_mut() {
            Some(last) if due <= last.1 => {
                if publish_ns > last.1 {
                    self.total_stall_ns += publish_ns - last.1;
                    last.1 = publish_ns;
                    self.longest_stall_ns = self.longest_stall_ns.max(last.1 - last.0);
                }
            }
            _ => {
                if self.stalls.len() == MAX_STALLS {
                    self.stalls.pop_front();
                }
                self.stalls.push_back((due, publish_ns));
                self.stall_count += 1;
                self.total_stall_ns += late;
                self.longest_stall_ns = self.longest_stall_ns.max(late);
            }
        }
    }

    /// A miss on topic `topic` began at `from_ns` (its last sample's publish time); `to_ns` is
    /// the gap's end when known (a gap found between two samples), None for a silence said at a
    /// tick (its end comes with [`MachineWitness::resumed`]).
    pub fn missed(&mut self, topic: usize, deadline_ns: u64, from_ns: u64, to_ns: Option<u64>) {
        if self.pending.len() == MAX_PENDING {
            let p = self.pending.pop_front().expect("full");
            self.judge(p, p.to_ns.unwrap_or(self.due_ns));
        }
        self.pending.push_back(Pending { topic, deadline_ns, from_ns, to_ns });
    }

    /// Topic `topic`'s silence ended: its next sample was published at `publish_ns`.
    pub fn resumed(&mut self, topic: usize, publish_ns: u64) {
        for p in self.pending.iter_mut().filter(|p| p.topic == topic && p.to_ns.is_none()) {
            p.to_ns = Some(publish_ns);
        }
    }

    /// Judges the misses whose gap has ended and whose end the witness has ticked past: every
    /// stall that could overlap them is known.
    pub fn settle(&mut self) {
        let mut i = 0;
        while i < self.pending.len() {
            match self.pending[i].to_ns {
                Some(to) if self.due_ns >= to => {
                    let p = self.pending.remove(i).expect("in range");
                    self.judge(p, to);
                }
                _ => i += 1,
            }
        }
    }

    /// The run's end at monotonic `now_ns`: what is still waiting is judged on what is known
    /// (a silence still open ends now).
    pub fn finish(&mut self, now_ns: u64) {
        while let Some(p) = self.pending.pop_front() {
            self.judge(p, p.to_ns.unwrap_or(now_ns));
        }
    }

    fn judge(&mut self, p: Pending, to_ns: u64) {
        let (a, b) = (p.from_ns, to_ns.max(p.from_ns));
        let overlap: u64 = self.stalls.iter().map(|&(s, e)| e.min(b).saturating_sub(s.max(a))).sum();
        self.judged[p.topic] += 1;
        if (b - a).saturating_sub(overlap) <= p.deadline_ns {
            self.machine[p.topic] += 1;
        }
    }

    /// The stalls seen so far.
    pub fn stalls(&self) -> MachineStalls {
        MachineStalls { count: self.stall_count, longest_ms: self.longest_stall_ns as f64 * 1e-6, total_ms: self.total_stall_ns as f64 * 1e-6 }
    }

    /// Misses of topic `topic` judged the machine's.
    pub fn machine_misses(&self, topic: usize) -> u64 {
        self.machine[topic]
    }

    /// Misses of topic `topic` judged (the machine's and the stack's).
    pub fn judged_misses(&self, topic: usize) -> u64 {
        self.judged[topic]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;
    /// Tick 0 at 1 s of the monotonic clock; the clock publishes 20 µs after a tick is due.
    const T0: u64 = 1_000 * MS;
    const DELAY: u64 = 20_000;

    /// Ticks `k0..k1` on time.
    fn on_time(w: &mut MachineWitness, k0: u64, k1: u64) {
        for k in k0..k1 {
            w.tick(k * MS, T0 + k * MS + DELAY);
        }
    }

    /// The witness stalled from tick `k0` for `ms`: the ticks due meanwhile go out in a burst
    /// at its end (as the tick clock catches up).
    fn stall(w: &mut MachineWitness, k0: u64, ms: u64) {
        let end = T0 + (k0 + ms) * MS + DELAY;
        for k in k0..=k0 + ms {
            w.tick(k * MS, end + (k - k0) * 1_000);
        }
    }

    /// A 30 ms stall of the witness explains a 35 ms gap on a 20 ms-deadline topic (the stall
    /// is one, however many late ticks it made), and a gap of the same length when the witness
    /// ran on time is the stack's.
    #[test]
    fn a_gap_the_witness_stalled_through_is_the_machines_and_one_it_did_not_is_the_stacks() {
        let mut w = MachineWitness::new(2);
        on_time(&mut w, 0, 100);
        stall(&mut w, 100, 30);
        on_time(&mut w, 131, 200);
        assert_eq!(w.stall_count, 1);
        assert!(w.longest_stall_ns >= 30 * MS && w.longest_stall_ns < 31 * MS, "{}", w.longest_stall_ns);
        // Topic 0: silent from 2 ms before the stall to 3 ms after it.
        w.missed(0, 20 * MS, T0 + 98 * MS, None);
        w.resumed(0, T0 + 133 * MS);
        // Topic 1: a gap of the same length later, the witness on time throughout.
        w.missed(1, 20 * MS, T0 + 150 * MS, Some(T0 + 185 * MS));
        w.settle();
        assert_eq!((w.machine_misses(0), w.judged_misses(0)), (1, 1));
        assert_eq!((w.machine_misses(1), w.judged_misses(1)), (0, 1));
    }

    /// A gap the stall explains only in part (longer than the stall by more than the
    /// deadline) is the stack's: the set was late beyond what the machine took.
    #[test]
    fn a_gap_longer_than_the_stall_by_more_than_the_deadline_is_the_stacks() {
        let mut w = MachineWitness::new(1);
        on_time(&mut w, 0, 100);
        stall(&mut w, 100, 10);
        on_time(&mut w, 111, 200);
        w.missed(0, 5 * MS, T0 + 99 * MS, Some(T0 + 117 * MS));
        w.settle();
        assert_eq!((w.machine_misses(0), w.judged_misses(0)), (0, 1), "18 ms gap, 10 ms of stall, 5 ms deadline");
    }

    /// A verdict waits for the witness: a stall that began inside the gap but whose late
    /// tick has not come yet must not be missed. Lateness is read against the earliest
    /// offset, so late first ticks (the start-up) do not hide the stalls after them.
    #[test]
    fn a_verdict_waits_for_the_witness_to_tick_past_the_gaps_end() {
        let mut w = MachineWitness::new(1);
        // The first two ticks late (the start-up), then on time.
        w.tick(0, T0 + 5 * MS);
        w.tick(MS, T0 + 5 * MS + 10_000);
        on_time(&mut w, 2, 50);
        // The topic's gap from 48 ms to 70 ms; the witness is still at its tick 49.
        w.missed(0, 5 * MS, T0 + 48 * MS, Some(T0 + 70 * MS));
        w.settle();
        assert_eq!(w.judged_misses(0), 0, "not judged before the witness has ticked past 70 ms");
        stall(&mut w, 50, 19);
        on_time(&mut w, 70, 80);
        w.settle();
        assert_eq!((w.machine_misses(0), w.judged_misses(0)), (1, 1));
    }

    /// The run's end judges what is left: an open silence ends then, and the witness on time
    /// through it makes it the stack's; an on-time run has no stall at all.
    #[test]
    fn the_end_judges_what_is_left_and_an_on_time_witness_sees_no_stall() {
        let mut w = MachineWitness::new(1);
        on_time(&mut w, 0, 300);
        assert_eq!(w.stall_count, 0);
        w.missed(0, 5 * MS, T0 + 200 * MS, None);
        w.finish(T0 + 300 * MS);
        assert_eq!((w.machine_misses(0), w.judged_misses(0)), (0, 1));
    }
}
