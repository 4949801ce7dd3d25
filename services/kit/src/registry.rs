//! The one list of the set's services. The manifest check, the supervisor, `omav service`,
//! `omav fault` and the publishers' wake-ups all read it, so a service is added here and in
//! its own folder (`services/<name>/`), and the compiler then points at the one `match` in
//! `omav service` that runs it.

use omav_messages::{lost, safety};

/// A service of the process set, by the name the manifest and `omav service` use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Service {
    Plant,
    FtDriver,
    ImuDriver,
    MocapDriver,
    Ekf,
    Trajectory,
    Controller,
    ActuatorBridge,
    Recorder,
    /// The vehicle's clock: `sim/clock` on CLOCK_MONOTONIC where no plant ticks.
    Clock,
    /// The delta arm's joint servos on their Dynamixel bus (the vehicle's and the rig's
    /// sets; in simulation the plant publishes the joints).
    ArmDriver,
    /// The set's topics to a ground station over Zenoh, and the operator's commands back
    /// (services/ground-link; not in every set).
    GroundLink,
}

/// What docs/safety.md expects in effect once a service is lost: a safety state at the
/// bridge at least this strong, or (the bridge itself lost) the flight controller out of
/// OFFBOARD.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Expect {
    Safety(u8),
    FcTakesOver,
}

/// Who acknowledges a tick on `sim/ack` (the lockstep barrier's bits).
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
    /// The supervisor's figures (a thread of `omav up`, not a service).
    Collector = 10,
    Clock = 11,
    ArmDriver = 12,
    /// Never acknowledges a tick (it polls, as `omav view` does); its id names it.
    GroundLink = 13,
}

impl ServiceId {
    /// This id's bit in an acknowledgement set.
    pub const fn bit(self) -> u32 {
        1 << self as u32
    }
}

/// Every topic the recorder logs (all but the lockstep's acknowledgements).
const RECORDED: &[&str] = &[
    "sim/clock",
    "hw/ft",
    "hw/imu",
    "hw/mocap",
    "sim/truth",
    "arm/joint_state",
    "sensors/ft",
    "sensors/imu",
    "sensors/mocap",
    "sensors/workpieces",
    "estimate/state",
    "reference/setpoint",
    "arm/command",
    "control/wrench",
    "actuators/command",
    "hw/actuators",
    "system/mode",
    "system/health",
    "system/link",
];

/// Consumers that are not services: the supervisor's figures (`collector`) and
/// `omav latency`, which may attach to a running set at any time.
const OTHER_CONSUMERS: [(&str, &[&str]); 2] =
    [("collector", &["sim/clock", "sim/truth", "estimate/state", "actuators/command"]), ("latency", &["sim/clock", "estimate/state", "control/wrench", "actuators/command", "hw/actuators"])];

impl Service {
    /// Every service, in the order the manifests list them.
    pub const ALL: [Service; 12] = [
        Service::Plant,
        Service::FtDriver,
        Service::ImuDriver,
        Service::MocapDriver,
        Service::Ekf,
        Service::Trajectory,
        Service::Controller,
        Service::ActuatorBridge,
        Service::Recorder,
        Service::Clock,
        Service::ArmDriver,
        Service::GroundLink,
    ];

    pub const fn name(self) -> &'static str {
        match self {
            Service::Plant => "plant",
            Service::FtDriver => "ft-driver",
            Service::ImuDriver => "imu-driver",
            Service::MocapDriver => "mocap-driver",
            Service::Ekf => "ekf",
            Service::Trajectory => "trajectory",
            Service::Controller => "controller",
            Service::ActuatorBridge => "actuator-bridge",
            Service::Recorder => "recorder",
            Service::Clock => "clock",
            Service::ArmDriver => "arm-driver",
            Service::GroundLink => "ground-link",
        }
    }

    /// The service of that name, or an error listing the names there are.
    pub fn from_name(name: &str) -> Result<Service, crate::ServiceError> {
        Service::ALL.into_iter().find(|s| s.name() == name).ok_or_else(|| crate::ServiceError::UnknownService(name.to_string()))
    }

    /// The names, for messages.
    pub fn names() -> String {
        Service::ALL.map(|s| s.name()).join(", ")
    }

    /// Its main acknowledgement id (the EKF also acknowledges its step as `EkfStep`).
    pub const fn id(self) -> ServiceId {
        match self {
            Service::Plant => ServiceId::Plant,
            Service::FtDriver => ServiceId::FtDriver,
            Service::ImuDriver => ServiceId::ImuDriver,
            Service::MocapDriver => ServiceId::MocapDriver,
            Service::Ekf => ServiceId::Ekf,
            Service::Trajectory => ServiceId::Trajectory,
            Service::Controller => ServiceId::Controller,
            Service::ActuatorBridge => ServiceId::Bridge,
            Service::Recorder => ServiceId::Recorder,
            Service::Clock => ServiceId::Clock,
            Service::ArmDriver => ServiceId::ArmDriver,
            Service::GroundLink => ServiceId::GroundLink,
        }
    }

    /// The [`lost`] bit that names it on `system/mode` and in the safety fields.
    pub const fn lost_bit(self) -> u32 {
        match self {
            Service::Plant => lost::PLANT,
            Service::FtDriver => lost::FT,
            Service::ImuDriver => lost::IMU,
            Service::MocapDriver => lost::MOCAP,
            Service::Ekf => lost::ESTIMATE,
            Service::Trajectory => lost::SETPOINT,
            Service::Controller => lost::CONTROL,
            Service::ActuatorBridge => lost::ACTUATORS,
            Service::Recorder => lost::RECORDER,
            Service::Clock => lost::CLOCK,
            Service::ArmDriver => lost::ARM,
            Service::GroundLink => lost::GROUND_LINK,
        }
    }

    /// The failsafe in effect once it is lost (docs/safety.md); none for the plant, the
    /// simulated world.
    pub const fn policy(self) -> Option<Expect> {
        match self {
            // Without the clock the estimator and the trajectory stop stepping: the hold of a
            // lost estimate.
            Service::Ekf | Service::Trajectory | Service::FtDriver | Service::MocapDriver | Service::Clock => Some(Expect::Safety(safety::HOLD)),
            Service::Controller => Some(Expect::Safety(safety::FC_HOLD)),
            Service::ActuatorBridge => Some(Expect::FcTakesOver),
            // The servos hold their last goal with the torque on, and the estimator and the
            // controller keep the last joints they read: the tool is where they think it is.
            // The ground link: the chain never waited for it, and the operator on the vehicle's
            // own `omav ctl` still commands.
            Service::ImuDriver | Service::Recorder | Service::ArmDriver | Service::GroundLink => Some(Expect::Safety(safety::DEGRADED)),
            Service::Plant => None,
        }
    }

    /// The topics it reads (and so is woken by).
    pub const fn consumes(self) -> &'static [&'static str] {
        match self {
            Service::Plant => &["reference/setpoint", "actuators/command", "hw/actuators", "sim/ack"],
            Service::FtDriver => &["sim/clock", "hw/ft"],
            Service::ImuDriver => &["sim/clock", "hw/imu"],
            Service::MocapDriver => &["sim/clock", "hw/mocap"],
            Service::Ekf => &["sim/clock", "arm/joint_state", "sensors/ft", "sensors/imu", "sensors/mocap", "control/wrench", "sim/ack"],
            Service::Trajectory => &["sim/clock"],
            Service::Controller => &["sim/clock", "sim/truth", "arm/joint_state", "estimate/state", "reference/setpoint", "system/mode", "sim/ack"],
            Service::ActuatorBridge => &["control/wrench", "system/mode"],
            Service::Recorder => RECORDED,
            Service::Clock => &[],
            Service::ArmDriver => &["sim/clock", "arm/command"],
            // It polls: no publisher wakes it.
            Service::GroundLink => &[],
        }
    }
}

/// Which processes consume a topic (and so are woken when it is published), by the name of
/// their wake-up event: the services, then the supervisor's collector and `omav latency`.
pub fn consumers(topic: &str) -> Vec<&'static str> {
    let services = Service::ALL.into_iter().filter(|s| s.consumes().contains(&topic)).map(|s| s.name());
    let others = OTHER_CONSUMERS.iter().filter(|(_, t)| t.contains(&topic)).map(|(n, _)| *n);
    services.chain(others).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_are_unique() {
        for s in Service::ALL {
            assert_eq!(Service::from_name(s.name()).unwrap(), s);
        }
        let mut n: Vec<_> = Service::ALL.iter().map(|s| s.name()).collect();
        n.sort();
        n.dedup();
        assert_eq!(n.len(), Service::ALL.len());
        assert!(Service::from_name("ekf2").is_err());
    }

    #[test]
    fn every_topic_has_a_consumer_and_lost_bits_are_distinct() {
        for t in omav_messages::topics::all() {
            assert!(!consumers(t.name).is_empty(), "{} has no consumer", t.name);
        }
        let bits: u32 = Service::ALL.iter().map(|s| s.lost_bit()).fold(0, |a, b| {
            assert_eq!(a & b, 0, "lost bits overlap");
            a | b
        });
        assert_eq!(bits.count_ones() as usize, Service::ALL.len());
    }

    #[test]
    fn the_table_matches_the_set_as_it_was() {
        // The wake-up table before the registry, for the topics whose consumers matter most.
        assert_eq!(consumers("control/wrench"), ["ekf", "actuator-bridge", "recorder", "latency"]);
        assert_eq!(consumers("sim/ack"), ["plant", "ekf", "controller"]);
        assert_eq!(consumers("actuators/command"), ["plant", "recorder", "collector", "latency"]);
        assert_eq!(consumers("sim/clock").len(), 10);
    }
}
