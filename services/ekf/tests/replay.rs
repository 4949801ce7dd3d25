//! The EKF shell's lockstep sequencing ([`Lockstep`]) fed from a recorded MCAP: an
//! in-process run (`omav experiment --log`) is recorded, its sensor samples, joint states,
//! wrenches and clocks are replayed tick by tick through the same [`TickIo`] the service's
//! ports implement, and every estimate the shell publishes equals, bit for bit, the one the
//! in-process run recorded.

use omav_estimation::Meas;
use omav_flight::EkfCore;
use omav_messages::topics::{self as t, Topic};
use omav_messages::*;
use omav_svc_ekf::shell::{Lockstep, TickIo};
use std::collections::VecDeque;
use std::path::Path;

#[derive(Default)]
struct Replay {
    clocks: VecDeque<SimClock>,
    ft: VecDeque<SensorsFt>,
    imu: VecDeque<SensorsImu>,
    mocap: VecDeque<SensorsMocap>,
    js: VecDeque<ArmJointState>,
    cw: VecDeque<ControlWrench>,
    published: Vec<EstimateState>,
    stepped: Vec<u64>,
    done: u64,
}

impl Replay {
    /// The stamp of the tick being handled: what the drivers published during it is theirs.
    fn now(&self) -> u64 {
        self.clocks.front().map_or(u64::MAX, |c| c.header.stamp_ns)
    }
}

/// Takes the front messages published by `now` (the MCAP's log time is the publish time).
fn take_until<M: Message>(q: &mut VecDeque<M>, now: u64, mut f: impl FnMut(M)) {
    while q.front().is_some_and(|m| m.header().publish_ns <= now) {
        f(q.pop_front().unwrap());
    }
}

impl TickIo for Replay {
    type Error = std::convert::Infallible;
    fn front_clock(&mut self) -> Result<Option<SimClock>, Self::Error> {
        Ok(self.clocks.front().copied())
    }
    fn pop_clock(&mut self) {
        self.clocks.pop_front();
    }
    fn drivers_done(&mut self, _tick: u64) -> Result<bool, Self::Error> {
        Ok(true) // a recording has every sample of the tick
    }
    fn samples(&mut self, push: &mut dyn FnMut(Meas)) -> Result<(), Self::Error> {
        let now = self.now();
        take_until(&mut self.ft, now, |m| push(Meas::Ft(m)));
        take_until(&mut self.imu, now, |m| push(Meas::Imu(m)));
        take_until(&mut self.mocap, now, |m| push(Meas::Mocap(m)));
        Ok(())
    }
    fn joint_state(&mut self) -> Result<Option<ArmJointState>, Self::Error> {
        let mut last = None;
        let now = self.now();
        take_until(&mut self.js, now, |j| last = Some(j));
        Ok(last)
    }
    fn wrench(&mut self, stamp_ns: u64) -> Result<Option<ControlWrench>, Self::Error> {
        let mut found = None;
        take_until(&mut self.cw, stamp_ns, |w| found = found.or((w.header.stamp_ns == stamp_ns).then_some(w)));
        Ok(found)
    }
    fn publish(&mut self, e: EstimateState) -> Result<(), Self::Error> {
        self.published.push(e);
        Ok(())
    }
    fn stepped(&mut self, tick: u64) -> Result<(), Self::Error> {
        self.stepped.push(tick);
        Ok(())
    }
    fn done(&mut self, _tick: u64) -> Result<(), Self::Error> {
        self.done += 1;
        Ok(())
    }
}

fn decode_into<M: Message>(topic: &Topic<M>, channel: &str, data: &[u8], q: &mut VecDeque<M>) {
    if channel.strip_prefix('/') == Some(topic.name) {
        q.push_back(M::decode_cdr(data).unwrap_or_else(|e| panic!("{channel}: {e}")));
    }
}

#[test]
fn replayed_recording_gives_the_in_process_estimates_bit_for_bit() {
    let scenario = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/scenarios/static_push.toml");
    let res = omav_experiment::resolve(&scenario).unwrap();
    // Record the in-process run, as `omav experiment --log` does.
    let path = std::env::temp_dir().join(format!("omav-ekf-replay-{}.mcap", std::process::id()));
    let mut log = omav_log::McapLog::new(std::io::BufWriter::new(std::fs::File::create(&path).unwrap())).unwrap();
    omav_experiment::run(&res, 3, &mut log).unwrap();
    log.finish().unwrap();
    let bytes = std::fs::read(&path).unwrap();
    std::fs::remove_file(&path).unwrap();

    let mut r = Replay::default();
    let mut recorded = VecDeque::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let (ch, d) = (m.channel.topic.as_str(), &m.data[..]);
        decode_into(&t::SIM_CLOCK, ch, d, &mut r.clocks);
        decode_into(&t::SENSORS_FT, ch, d, &mut r.ft);
        decode_into(&t::SENSORS_IMU, ch, d, &mut r.imu);
        decode_into(&t::SENSORS_MOCAP, ch, d, &mut r.mocap);
        decode_into(&t::ARM_JOINT_STATE, ch, d, &mut r.js);
        decode_into(&t::CONTROL_WRENCH, ch, d, &mut r.cw);
        decode_into(&t::ESTIMATE_STATE, ch, d, &mut recorded);
    }
    let ticks = r.clocks.len() as u64;
    assert_eq!(ticks, omav_experiment::n_ticks(&res), "one clock per tick in the recording");

    let mut core = EkfCore::new(&res);
    let mut seq = Lockstep::new(omav_experiment::control_period(&res), ticks);
    assert!(!seq.run(&mut core, &mut r).unwrap(), "the replay reaches the run's last tick");
    assert_eq!(r.done, ticks);
    assert_eq!(r.stepped.len() as u64, ticks.div_ceil(omav_experiment::control_period(&res)));
    assert_eq!(r.published.len(), recorded.len(), "as many estimates as the run recorded");
    assert!(r.published.len() > 1000, "a whole flight of estimates ({})", r.published.len());
    let contact = r.published.iter().map(|e| e.force_i_b_n.iter().map(|v| v * v).sum::<f64>().sqrt()).fold(0.0, f64::max);
    assert!(contact > 1.0, "the push is in the recording ({contact} N)");
    for (i, (a, b)) in r.published.iter().zip(&recorded).enumerate() {
        assert_eq!(format!("{a:?}"), format!("{b:?}"), "estimate {i} differs");
    }
}
