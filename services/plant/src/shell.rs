//! The plant shell's decisions, free of ports and clocks: the lockstep barrier (when tick k
//! may advance). The real-time tick clock is `omav_kit::clock::TickClock` (the vehicle's
//! clock service ticks on it too).

use omav_kit::{ServiceId, READY_TICK};

/// Lockstep: the plant starts once every service has said its ports are up, and advances
/// tick k once every service that works on tick k has acknowledged it (and, on a control
/// tick, the actuator command and the setpoint of tick k are in).
#[derive(Debug, Clone)]
pub struct Barrier {
    all_ready: u32,
    every_tick: u32,
    control_tick: u32,
    ready: u32,
    acks: u32,
}

impl Barrier {
    pub fn new() -> Self {
        let every_tick = ServiceId::FtDriver.bit() | ServiceId::ImuDriver.bit() | ServiceId::MocapDriver.bit() | ServiceId::Ekf.bit() | ServiceId::Recorder.bit() | ServiceId::Collector.bit();
        let all_ready = every_tick | ServiceId::Trajectory.bit() | ServiceId::EkfStep.bit() | ServiceId::Controller.bit() | ServiceId::Bridge.bit();
        Self { all_ready, every_tick, control_tick: every_tick | ServiceId::Trajectory.bit(), ready: 0, acks: 0 }
    }

    /// An acknowledgement on `sim/ack` while the plant is at tick `k`.
    pub fn on_ack(&mut self, tick: u64, service: u8, k: u64) {
        let Some(bit) = 1u32.checked_shl(service as u32) else { return };
        if tick == READY_TICK {
            self.ready |= bit;
        } else if tick == k {
            self.acks |= bit;
        }
    }

    /// Every service's ports are up.
    pub fn all_ready(&self) -> bool {
        self.ready & self.all_ready == self.all_ready
    }

    /// Tick k is done by everyone who works on it.
    pub fn acknowledged(&self, control: bool) -> bool {
        let need = if control { self.control_tick } else { self.every_tick };
        self.acks & need == need
    }

    /// The plant advanced: acknowledgements start over.
    pub fn next_tick(&mut self) {
        self.acks = 0;
    }
}

impl Default for Barrier {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn all_ready(b: &mut Barrier) {
        for id in 0..=10u8 {
            if id != ServiceId::Plant as u8 {
                b.on_ack(READY_TICK, id, 0);
            }
        }
    }

    #[test]
    fn waits_for_every_service_to_be_ready() {
        let mut b = Barrier::new();
        assert!(!b.all_ready());
        for id in [1u8, 2, 3, 4, 5, 6, 7, 8, 9] {
            b.on_ack(READY_TICK, id, 0);
        }
        assert!(!b.all_ready(), "the collector is not ready yet");
        b.on_ack(READY_TICK, ServiceId::Collector as u8, 0);
        assert!(b.all_ready());
    }

    #[test]
    fn a_control_tick_also_needs_the_trajectory() {
        let mut b = Barrier::new();
        all_ready(&mut b);
        for id in [ServiceId::FtDriver, ServiceId::ImuDriver, ServiceId::MocapDriver, ServiceId::Ekf, ServiceId::Recorder, ServiceId::Collector] {
            b.on_ack(7, id as u8, 7);
        }
        assert!(b.acknowledged(false));
        assert!(!b.acknowledged(true));
        b.on_ack(7, ServiceId::Trajectory as u8, 7);
        assert!(b.acknowledged(true));
        b.next_tick();
        assert!(!b.acknowledged(false), "acknowledgements are per tick");
    }

    #[test]
    fn stale_and_foreign_acknowledgements_do_not_count() {
        let mut b = Barrier::new();
        all_ready(&mut b);
        for id in [ServiceId::FtDriver, ServiceId::ImuDriver, ServiceId::MocapDriver, ServiceId::Ekf, ServiceId::Recorder, ServiceId::Collector] {
            b.on_ack(6, id as u8, 7);
        }
        assert!(!b.acknowledged(false), "tick 6's acknowledgements do not advance tick 7");
        b.on_ack(7, 200, 7);
        assert!(!b.acknowledged(false), "an id past the bit set is ignored, not a panic");
    }
}
