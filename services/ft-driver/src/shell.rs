//! The FT driver's bookkeeping on the wire, free of ports and threads: what each EtherCAT
//! cycle brought, the link's state, and which reading becomes the tick's sample.

use crate::master::{Cycle, EXPECTED_WKC, VOID};
use omav_kit::counters;
use omav_messages::link;
use omav_wire::ethercat::Reading;

/// Every cycle's outcome, counted; the newest valid reading kept for the next tick.
#[derive(Debug, Clone, Default)]
pub struct CycleBook {
    pub c: counters::Ethercat,
    /// The newest valid reading and when it came (monotonic ns).
    newest: Option<(Reading, u64)>,
    /// The stamp of the last tick a sample went out for.
    last_sent: u64,
    /// Lost cycles since the last one that answered: if the run ends with them, the
    /// SubDevice went away at the end (the plant ended first), not during the flight.
    trailing_lost: u64,
    /// Cycles in a row that brought no valid process data (lost, a wrong working counter,
    /// or the SubDevice out of OP): past [`BAD_CYCLES_DOWN`] the link is down, whatever
    /// bring-up once reached.
    bad_run: u32,
}

/// Bad cycles in a row that make the link down (10 ms at 1 kHz: one lost frame is not).
pub const BAD_CYCLES_DOWN: u32 = 10;

impl CycleBook {
    pub fn on_cycle(&mut self, cycle: Cycle) {
        match cycle {
            Cycle::Op { vendor, product, serial, rate_hz, tare } => {
                if self.c.left_op > 0 {
                    self.c.recovered += 1;
                    tracing::info!(service = "ft-driver", "EtherCAT: the SubDevice is back in OP");
                }
                self.c.op = true;
                self.bad_run = 0;
                (self.c.vendor, self.c.product, self.c.serial, self.c.rate_hz, self.c.tare) = (vendor, product, serial, rate_hz, tare);
            }
            Cycle::Data { reading, wkc, at_ns } => {
                self.c.cycles += 1;
                self.trailing_lost = 0;
                self.bad_run = if wkc == EXPECTED_WKC { 0 } else { self.bad_run.saturating_add(1) };
                if wkc != EXPECTED_WKC {
                    self.c.wkc_errors += 1;
                } else if reading.warnings_errors_fatals & VOID != 0 {
                    self.c.sensor_errors += 1;
                } else {
                    self.newest = Some((reading, at_ns));
                }
            }
            Cycle::NotOp { al_state } => {
                self.c.not_op_cycles += 1;
                self.c.last_al_state = al_state;
                self.bad_run = self.bad_run.saturating_add(1);
            }
            Cycle::LeftOp { al_state } => {
                // Down until the MainDevice has it in OP again.
                self.c.op = false;
                self.c.left_op += 1;
                self.c.last_al_state = al_state;
                tracing::warn!(service = "ft-driver", al_state, "EtherCAT: the SubDevice left OP; bringing it up again (tare kept)");
            }
            Cycle::Lost(e) => {
                self.c.lost += 1;
                self.trailing_lost += 1;
                self.bad_run = self.bad_run.saturating_add(1);
                if let Some(e) = e {
                    self.c.last_error = Some(e.to_string());
                }
            }
            Cycle::Failed { stage, error } => {
                let why = match error {
                    Some(e) => format!("{stage}: {e}"),
                    None => stage.to_string(),
                };
                tracing::error!(service = "ft-driver", "EtherCAT: {why}");
                self.c.failed = Some(why);
            }
        }
    }

    /// The counters at the end of the run: cycles lost after the last answered one are the
    /// SubDevice's end (`lost_at_end`), the rest were lost in flight (`lost`).
    pub fn finish(mut self) -> counters::Ethercat {
        self.c.lost -= self.trailing_lost;
        self.c.lost_at_end = self.trailing_lost;
        self.c
    }

    /// The link's state for `system/link`.
    pub fn state(&self) -> u8 {
        if self.c.op && self.bad_run >= BAD_CYCLES_DOWN {
            link::DOWN
        } else if self.c.op {
            link::UP
        } else if self.c.failed.is_some() {
            link::DOWN
        } else {
            link::CONNECTING
        }
    }

    /// One sample per simulated tick: the newest valid reading, if a newer tick than the
    /// last sample's has come (`now_ns`: the newest clock's stamp).
    pub fn take_for_tick(&mut self, now_ns: u64) -> Option<Reading> {
        if now_ns <= self.last_sent {
            return None;
        }
        let (r, _) = self.newest.take()?;
        self.last_sent = now_ns;
        if r.force_torque_saturated != 0 {
            self.c.saturated += 1;
        }
        Some(r)
    }

    /// On the vehicle, one sample per good cycle, with the time it came: the sensor's rate,
    /// not the set's clock's (two 1 kHz clocks that are not locked beat, and a sample per
    /// tick loses the cycles that fall between two ticks: 15 % on the rig).
    pub fn take_cycle(&mut self) -> Option<(Reading, u64)> {
        let (r, at) = self.newest.take()?;
        if r.force_torque_saturated != 0 {
            self.c.saturated += 1;
        }
        Some((r, at))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(f: f32, wkc: u16, err: u32) -> Cycle {
        Cycle::Data { reading: Reading { force_n: [0.0, 0.0, f], warnings_errors_fatals: err, ..Default::default() }, wkc, at_ns: 0 }
    }

    #[test]
    fn bad_cycles_are_counted_never_passed_on() {
        let mut b = CycleBook::default();
        assert_eq!(b.state(), link::CONNECTING);
        b.on_cycle(Cycle::Op { vendor: 0xB07A, product: 1, serial: 4711, rate_hz: 1000, tare: [0.0; 6] });
        assert_eq!(b.state(), link::UP);
        b.on_cycle(data(1.0, 2, 0));
        b.on_cycle(data(2.0, EXPECTED_WKC, 1)); // ADC saturated
        b.on_cycle(Cycle::Lost(Some(ethercrab::error::Error::Timeout(ethercrab::error::TimeoutError::Pdu))));
        assert_eq!(b.take_for_tick(1_000_000), None, "no valid reading this tick");
        assert_eq!((b.c.cycles, b.c.wkc_errors, b.c.sensor_errors, b.c.lost), (2, 1, 1, 1));
        b.on_cycle(data(3.0, EXPECTED_WKC, 0));
        b.on_cycle(Cycle::Lost(None));
        b.on_cycle(Cycle::Lost(None));
        assert!(b.c.last_error.as_deref().is_some_and(|e| !e.is_empty()), "ethercrab's error is kept: {:?}", b.c.last_error);
        let c = b.finish();
        assert_eq!((c.lost, c.lost_at_end), (1, 2), "the two after the last answer are the SubDevice's end");
    }

    #[test]
    fn the_link_is_down_while_cycles_fail_and_up_again_when_they_answer() {
        let mut b = CycleBook::default();
        b.on_cycle(Cycle::Op { vendor: 0xB07A, product: 1, serial: 4711, rate_hz: 1000, tare: [0.0; 6] });
        for _ in 0..BAD_CYCLES_DOWN - 1 {
            b.on_cycle(data(1.0, 0, 0)); // the SubDevice out of OP: no process data
        }
        assert_eq!(b.state(), link::UP, "a few bad cycles are not a link fault");
        b.on_cycle(Cycle::Lost(None));
        assert_eq!(b.state(), link::DOWN);
        b.on_cycle(data(1.0, EXPECTED_WKC, 0));
        assert_eq!(b.state(), link::UP);
    }

    #[test]
    fn a_subdevice_out_of_op_is_down_until_it_is_back() {
        let mut b = CycleBook::default();
        let op = Cycle::Op { vendor: 0xB07A, product: 1, serial: 4711, rate_hz: 1000, tare: [0.0; 6] };
        b.on_cycle(op);
        b.on_cycle(Cycle::NotOp { al_state: 1 });
        b.on_cycle(Cycle::LeftOp { al_state: 1 });
        assert_eq!(b.state(), link::CONNECTING, "being brought up again: not up");
        assert_eq!((b.c.left_op, b.c.recovered, b.c.not_op_cycles, b.c.last_al_state), (1, 0, 1, 1));
        b.on_cycle(op);
        assert_eq!(b.state(), link::UP);
        assert_eq!(b.c.recovered, 1);
    }

    #[test]
    fn one_sample_per_tick_the_newest() {
        let mut b = CycleBook::default();
        b.on_cycle(data(1.0, EXPECTED_WKC, 0));
        b.on_cycle(data(2.0, EXPECTED_WKC, 0));
        assert_eq!(b.take_for_tick(1_000_000).unwrap().force_n[2], 2.0);
        b.on_cycle(data(3.0, EXPECTED_WKC, 0));
        assert!(b.take_for_tick(1_000_000).is_none(), "the same tick gets one sample");
        assert_eq!(b.take_for_tick(2_000_000).unwrap().force_n[2], 3.0);
    }

    #[test]
    fn a_failed_bring_up_is_down() {
        let mut b = CycleBook::default();
        b.on_cycle(Cycle::Failed { stage: "no SubDevice found", error: Some(ethercrab::error::Error::Timeout(ethercrab::error::TimeoutError::Pdu)) });
        assert_eq!(b.state(), link::DOWN);
        assert!(b.c.failed.as_deref().is_some_and(|f| f.starts_with("no SubDevice found: ")), "{:?}", b.c.failed);
    }
}
