//! The process set: one process per service, each a thin IO shell around a flight core of
//! `omav_experiment::flight` (or the plant, or a driver core), exchanging fixed-size messages
//! over iceoryx2 shared memory through `omav_runtime`. `omav service NAME` runs one of them;
//! `omav up` (the supervisor) spawns the set from the manifest.
//!
//! Two clock modes:
//! - **lockstep**: the plant advances tick k only when every service has acknowledged it on
//!   `sim/ack`, and every service processes tick k in the order `omav experiment` does. The
//!   figures and payloads then equal the in-process run's, bit for bit.
//! - **real time**: the plant ticks on CLOCK_MONOTONIC at its rate; every other service reacts
//!   to what arrives. Headers carry the sensor sample's monotonic time as `origin_ns`, so the
//!   bridge's frame tells the end-to-end latency.
//!
//! Every service loop is `omav_runtime::run_loop`: a WaitSet on the process's wake-up event
//! (publishers notify the consumers of what they publish) and an interval; SIGINT and SIGTERM
//! end it cleanly.

pub mod collector;
pub mod manifest;
pub mod realtime;
pub mod latency;
pub mod services;
pub mod supervisor;
pub mod wire;
pub mod ethercat_master;

use omav_messages::topics as t;
use omav_messages::{Header, TickAck};
use omav_runtime::{Ports, Qos, RuntimeError, TypedPublisher, TypedSubscriber, Waker};
use std::path::PathBuf;

/// Who acknowledges a tick on `sim/ack`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum ServiceId {
    Plant = 0,
    FtDriver = 1,
    ImuDriver = 2,
    MocapDriver = 3,
    /// The estimator has stepped for a control tick (the controller may go on).
    EkfStep = 4,
    /// The estimator has everything for the tick, the controller's command included.
    Ekf = 5,
    Trajectory = 6,
    Controller = 7,
    Bridge = 8,
    Recorder = 9,
    Collector = 10,
}

/// The services of the set, by the name the manifest and `omav service` use.
pub const SERVICES: [&str; 9] = ["plant", "ft-driver", "imu-driver", "mocap-driver", "ekf", "trajectory", "controller", "actuator-bridge", "recorder"];

/// A tick value on `sim/ack` meaning "my ports are up" (sent until the first clock arrives).
pub const READY_TICK: u64 = u64::MAX;

/// How often a waiting service wakes without an event (to resend readiness and to notice a
/// stalled peer).
pub const IDLE_INTERVAL: core::time::Duration = core::time::Duration::from_millis(10);

/// Topic queue sizes of the process set. A lockstep tick puts at most two messages of a topic
/// in flight. In real time at 1 kHz, a consumer may fall 256 ms behind before the oldest sample
/// is overwritten (and then shows as a sequence gap): the recorder runs at nice 10 and under a
/// loaded machine lost samples with 32. Eight processes read `sim/clock`.
pub const TOPIC_QOS: Qos = Qos { history_size: 0, subscriber_buffer: 256, max_publishers: 1, max_subscribers: 10, max_nodes: 14, safe_overflow: true };

/// `system/link` has a publisher in each wire driver (three) and a spare.
pub const LINK_QOS: Qos = Qos { history_size: 0, subscriber_buffer: 64, max_publishers: 4, max_subscribers: 4, max_nodes: 8, safe_overflow: true };

/// `sim/ack` has a publisher in every service.
pub const ACK_QOS: Qos = Qos { history_size: 0, subscriber_buffer: 256, max_publishers: 14, max_subscribers: 4, max_nodes: 16, safe_overflow: true };

/// What every service is started with.
#[derive(Debug, Clone)]
pub struct ServiceArgs {
    pub scenario: PathBuf,
    pub seed: u64,
    /// iceoryx2 service-name namespace of this run (so runs never meet).
    pub namespace: String,
    pub lockstep: bool,
    /// Where a service writes its end-of-run counters (`NAME.json`) and the recorder its MCAP.
    pub run_dir: PathBuf,
    /// Real time: stop after this long (s); lockstep stops at the scenario's end.
    pub duration_s: Option<f64>,
    /// How many times the supervisor has restarted this service (0: the first start). A
    /// restarted EKF takes the flight's calibration; a restarted recorder writes a new file.
    pub restart: u32,
    /// The manifest's `run.source`: "sim" (the plant's `hw/*` topics) or "sim-wire" (the
    /// plant speaks the wire protocols: MAVLink to the IMU driver and the bridge).
    pub source: String,
    /// sim-wire: put the EtherCAT link on this network interface (a raw socket: the plant's
    /// SubDevice on one end of a veth pair, the FT driver's MainDevice on the other) instead
    /// of the UDP virtual wire. Needs CAP_NET_RAW.
    pub ethercat_interface: Option<String>,
}

/// Why a service could not run.
#[derive(Debug)]
pub enum ServiceError {
    /// The scenario or a parameter file is wrong (names the file and key).
    Config(omav_models::ParamError),
    /// A port could not be built or used.
    Runtime(RuntimeError),
    Plant(omav_plant::PlantError),
    Log(omav_log::LogError),
    Io(std::io::Error),
    UnknownService(String),
    /// A wire protocol's link could not be set up or used.
    Wire(String),
}

impl std::fmt::Display for ServiceError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ServiceError::Config(e) => write!(f, "{e}"),
            ServiceError::Runtime(e) => write!(f, "{e}"),
            ServiceError::Plant(e) => write!(f, "plant: {e}"),
            ServiceError::Log(e) => write!(f, "log: {e}"),
            ServiceError::Io(e) => write!(f, "{e}"),
            ServiceError::Wire(e) => write!(f, "wire: {e}"),
            ServiceError::UnknownService(n) => write!(f, "no service named `{n}` (there are: {})", SERVICES.join(", ")),
        }
    }
}

impl std::error::Error for ServiceError {}

impl From<RuntimeError> for ServiceError {
    fn from(e: RuntimeError) -> Self {
        ServiceError::Runtime(e)
    }
}
impl From<omav_models::ParamError> for ServiceError {
    fn from(e: omav_models::ParamError) -> Self {
        ServiceError::Config(e)
    }
}
impl From<std::io::Error> for ServiceError {
    fn from(e: std::io::Error) -> Self {
        ServiceError::Io(e)
    }
}
impl From<omav_log::LogError> for ServiceError {
    fn from(e: omav_log::LogError) -> Self {
        ServiceError::Log(e)
    }
}

/// Which processes consume a topic (and so are woken when it is published). `latency` is
/// `omav latency`, which may attach to a running set at any time.
pub fn consumers(topic: &str) -> &'static [&'static str] {
    match topic {
        "sim/clock" => &["ft-driver", "imu-driver", "mocap-driver", "ekf", "trajectory", "controller", "recorder", "collector", "latency"],
        "hw/ft" => &["ft-driver", "recorder"],
        "hw/imu" => &["imu-driver", "recorder"],
        "hw/mocap" => &["mocap-driver", "recorder"],
        "sim/truth" => &["controller", "recorder", "collector"],
        "arm/joint_state" => &["ekf", "controller", "recorder"],
        "sensors/ft" | "sensors/imu" | "sensors/mocap" => &["ekf", "recorder"],
        "estimate/state" => &["controller", "recorder", "collector", "latency"],
        "reference/setpoint" => &["controller", "plant", "recorder"],
        "arm/command" => &["recorder"],
        "control/wrench" => &["ekf", "actuator-bridge", "recorder", "latency"],
        "actuators/command" => &["plant", "recorder", "collector", "latency"],
        "hw/actuators" => &["plant", "recorder", "latency"],
        "system/mode" => &["controller", "actuator-bridge", "recorder"],
        "system/health" => &["recorder"],
        "system/link" => &["recorder"],
        "sim/ack" => &["plant", "ekf", "controller"],
        _ => &[],
    }
}

/// A publisher and the wakers of its topic's consumers.
pub struct Out<M: omav_messages::Message> {
    publ: TypedPublisher<M>,
    wakers: Vec<Waker>,
    /// The topic's "published" event, which the supervisor watches with the topic's deadline
    /// (none on `sim/ack`, which every service publishes).
    published: Option<Waker>,
    /// Keep the producer's header (lockstep) or stamp seq and publish time here (real time).
    as_is: bool,
}

impl<M: omav_messages::Message> Out<M> {
    pub fn new(ports: &Ports, topic: &t::Topic<M>, q: &Qos, as_is: bool, me: &str) -> Result<Self, RuntimeError> {
        let publ = ports.publisher(topic, q)?;
        let mut wakers = Vec::new();
        for c in consumers(topic.name).iter().filter(|c| **c != me) {
            wakers.push(ports.waker(c)?);
        }
        // A topic with several publishers (sim/ack, system/link) has no deadline of its own.
        let published = if q.max_publishers > 1 { None } else { Some(ports.published_notifier(topic.name)?) };
        Ok(Self { publ, wakers, published, as_is })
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
        if let Some(p) = &self.published {
            p.wake()?;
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

/// Where a driver's raw frames come from. In simulation: the plant's `hw/*` topic. On the
/// vehicle: the device (Rokubi over EtherCAT, NatNet, MAVLink; issue 7), behind the same trait.
pub trait Source<M> {
    /// The next frame, if one is waiting.
    fn next_frame(&mut self) -> Result<Option<M>, RuntimeError>;
}

impl<M: omav_messages::Message> Source<M> for TypedSubscriber<M> {
    fn next_frame(&mut self) -> Result<Option<M>, RuntimeError> {
        self.receive()
    }
}

/// Simulated time of a plant tick, computed as the plant computes it (1 / rate per tick).
pub fn tick_time(res: &omav_experiment::Resolved, tick: u64) -> f64 {
    tick as f64 * (1.0 / res.plant.integration.rate_hz)
}

/// Drains a subscriber into a callback, in arrival order.
pub fn drain<M: omav_messages::Message, F: FnMut(M)>(sub: &mut TypedSubscriber<M>, mut f: F) -> Result<(), RuntimeError> {
    while let Some(m) = sub.receive()? {
        f(m);
    }
    Ok(())
}

/// Runs the named service until its work is done or a signal stops it.
pub fn run(name: &str, args: &ServiceArgs) -> Result<omav_runtime::LoopEnd, ServiceError> {
    let res = omav_experiment::resolve(&args.scenario)?;
    match name {
        "plant" => services::plant(&res, args),
        "ft-driver" => services::ft_driver(&res, args),
        "imu-driver" => services::imu_driver(&res, args),
        "mocap-driver" => services::mocap_driver(&res, args),
        "ekf" => services::ekf(&res, args),
        "trajectory" => services::trajectory(&res, args),
        "controller" => services::controller(&res, args),
        "actuator-bridge" => services::bridge(&res, args),
        "recorder" => services::recorder(&res, args),
        other => Err(ServiceError::UnknownService(other.to_string())),
    }
}

/// Writes a service's end-of-run counters to `run_dir/NAME.json`.
pub fn write_counters(args: &ServiceArgs, name: &str, v: serde_json::Value) -> Result<(), ServiceError> {
    std::fs::write(args.run_dir.join(format!("{name}.json")), v.to_string())?;
    Ok(())
}
