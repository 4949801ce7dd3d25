//! The three sensor drivers' common shell: a driver core (`omav_drivers`) fed from a
//! [`Source`] of raw frames, its samples published or its rejections counted. On the `hw/*`
//! topics (simulation) the whole service is [`run_topic`]; a wire driver builds its own
//! source and calls [`feed`].

use crate::{counters, drain, open, Acks, Out, Ready, Service, ServiceArgs, ServiceError, Source, IDLE_INTERVAL, TOPIC_QOS};
use omav_drivers::{FtDriver, ImuDriver, MocapDriver, Rejection};
use omav_messages::topics::{self as t, Topic};
use omav_messages::{HwFt, HwImu, HwMocap, Message, SensorsFt, SensorsImu, SensorsMocap};
use omav_runtime::{run_loop, LoopEnd, RuntimeError};

/// A driver core: a raw frame in, a validated sample out.
pub trait DriverCore: Default {
    type Raw: Message;
    type Sample: Message;
    const SERVICE: Service;
    const RAW: Topic<Self::Raw>;
    const SAMPLE: Topic<Self::Sample>;
    fn step(&mut self, raw: &Self::Raw, now_ns: u64) -> Result<Self::Sample, Rejection>;
}

impl DriverCore for FtDriver {
    type Raw = HwFt;
    type Sample = SensorsFt;
    const SERVICE: Service = Service::FtDriver;
    const RAW: Topic<HwFt> = t::HW_FT;
    const SAMPLE: Topic<SensorsFt> = t::SENSORS_FT;
    fn step(&mut self, raw: &HwFt, now_ns: u64) -> Result<SensorsFt, Rejection> {
        FtDriver::step(self, raw, now_ns)
    }
}

impl DriverCore for ImuDriver {
    type Raw = HwImu;
    type Sample = SensorsImu;
    const SERVICE: Service = Service::ImuDriver;
    const RAW: Topic<HwImu> = t::HW_IMU;
    const SAMPLE: Topic<SensorsImu> = t::SENSORS_IMU;
    fn step(&mut self, raw: &HwImu, now_ns: u64) -> Result<SensorsImu, Rejection> {
        ImuDriver::step(self, raw, now_ns)
    }
}

impl DriverCore for MocapDriver {
    type Raw = HwMocap;
    type Sample = SensorsMocap;
    const SERVICE: Service = Service::MocapDriver;
    const RAW: Topic<HwMocap> = t::HW_MOCAP;
    const SAMPLE: Topic<SensorsMocap> = t::SENSORS_MOCAP;
    fn step(&mut self, raw: &HwMocap, now_ns: u64) -> Result<SensorsMocap, Rejection> {
        MocapDriver::step(self, raw, now_ns)
    }
}

/// At most this many rejections are logged per [`REJECTION_LOG_PERIOD`] (the rest are counted
/// and the next logged line says how many were suppressed).
pub const REJECTION_LOG_BURST: u32 = 5;
pub const REJECTION_LOG_PERIOD: core::time::Duration = core::time::Duration::from_secs(10);

/// A driver's rejected frames: every one counted, a burst of them logged at a bounded rate so
/// that a stream of bad frames cannot flood the log.
#[derive(Debug)]
pub struct Rejections {
    pub count: u64,
    limit: omav_telemetry::RateLimit,
    service: &'static str,
}

impl Rejections {
    pub fn new(service: Service) -> Self {
        Self { count: 0, limit: omav_telemetry::RateLimit::new(REJECTION_LOG_BURST, REJECTION_LOG_PERIOD), service: service.name() }
    }

    pub fn note(&mut self, why: &Rejection) {
        self.count += 1;
        if let omav_telemetry::Allowed::Log { suppressed } = self.limit.allow(omav_runtime::monotonic_ns()) {
            tracing::warn!(service = self.service, reason = ?why, total = self.count, suppressed, "frame rejected");
        }
    }
}

/// Steps the core on one raw frame and publishes the sample with the frame's origin (the
/// moment the sample entered the stack), or counts the rejection.
pub fn feed<C: DriverCore>(core: &mut C, out: &mut Out<C::Sample>, raw: &C::Raw, now_ns: u64, origin_ns: Option<u64>, rejections: &mut Rejections) -> Result<(), RuntimeError> {
    match core.step(raw, now_ns) {
        Ok(mut s) => {
            if let Some(o) = origin_ns {
                s.header_mut().origin_ns = o;
            }
            out.send(s)
        }
        Err(why) => {
            rejections.note(&why);
            Ok(())
        }
    }
}

/// A driver on its `hw/*` topic. Lockstep: every frame of tick k was sent before its clock,
/// so the frames are stepped when the clock arrives, then the tick is acknowledged. Real
/// time: each frame as it arrives, stamped no earlier than the newest clock.
pub fn run_topic<C: DriverCore>(res: &omav_flight::Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = C::SERVICE.name();
    let (p, wake) = open(args, me)?;
    let mut core = C::default();
    let mut s_clock = p.subscriber(&t::SIM_CLOCK, &TOPIC_QOS)?;
    let mut s_hw = p.subscriber(&C::RAW, &TOPIC_QOS)?;
    let mut out = Out::new(&p, &C::SAMPLE, &TOPIC_QOS, args.lockstep, me)?;
    let mut acks = Acks::new(&p, C::SERVICE.id(), me)?;
    let mut ready = Ready::default();
    let n = omav_flight::n_ticks(res);
    let (mut rejections, mut last_tick, mut now) = (Rejections::new(C::SERVICE), None, 0u64);
    let lockstep = args.lockstep;
    let end = run_loop(&wake, IDLE_INTERVAL, || {
        ready.poke(&mut acks)?;
        if lockstep {
            while let Some(c) = s_clock.receive()? {
                ready.seen = true;
                while let Some(hw) = Source::next_frame(&mut s_hw)? {
                    feed(&mut core, &mut out, &hw, c.header.stamp_ns, None, &mut rejections)?;
                }
                acks.ack(c.tick)?;
                last_tick = Some(c.tick);
                if c.tick + 1 == n {
                    return Ok(false);
                }
            }
            return Ok(true);
        }
        drain(&mut s_clock, |c| {
            ready.seen = true;
            now = now.max(c.header.stamp_ns);
        })?;
        while let Some(hw) = Source::next_frame(&mut s_hw)? {
            // The sample entered the stack when the plant sent it.
            feed(&mut core, &mut out, &hw, now.max(hw.header().stamp_ns), Some(hw.header().origin_ns), &mut rejections)?;
        }
        Ok(true)
    })?;
    counters::write(args, C::SERVICE, &counters::Driver { rejections: rejections.count, last_tick, ..Default::default() })?;
    Ok(end)
}
