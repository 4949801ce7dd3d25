//! Topic names and their payload types, declared once. The manifest is checked against
//! [`all`]: one payload type and size per topic.

use crate::types::*;
use crate::Message;
use core::marker::PhantomData;

/// A topic: its name, typed by its payload.
#[derive(Debug)]
pub struct Topic<T: Message> {
    pub name: &'static str,
    _payload: PhantomData<T>,
}

impl<T: Message> Clone for Topic<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T: Message> Copy for Topic<T> {}

impl<T: Message> Topic<T> {
    pub const fn new(name: &'static str) -> Self {
        Self { name, _payload: PhantomData }
    }
    pub fn info(&self) -> TopicInfo {
        TopicInfo { name: self.name, type_name: T::SHORT_NAME, size_bytes: core::mem::size_of::<T>() }
    }
}

/// What the manifest check and the tools need to know of a topic without its type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TopicInfo {
    pub name: &'static str,
    pub type_name: &'static str,
    pub size_bytes: usize,
}

/// Calls `$m!(topic_const, Type)` once per topic (both as full paths), so code generic over every topic (the recorder,
/// the manifest check) cannot forget one.
#[macro_export]
macro_rules! for_each_topic {
    ($m:ident) => {
        $m!($crate::topics::SIM_CLOCK, $crate::SimClock);
        $m!($crate::topics::HW_FT, $crate::HwFt);
        $m!($crate::topics::HW_MOCAP, $crate::HwMocap);
        $m!($crate::topics::HW_IMU, $crate::HwImu);
        $m!($crate::topics::HW_ACTUATORS, $crate::HwActuators);
        $m!($crate::topics::SENSORS_FT, $crate::SensorsFt);
        $m!($crate::topics::SENSORS_MOCAP, $crate::SensorsMocap);
        $m!($crate::topics::SENSORS_WORKPIECES, $crate::SensorsWorkpieces);
        $m!($crate::topics::SENSORS_IMU, $crate::SensorsImu);
        $m!($crate::topics::ARM_JOINT_STATE, $crate::ArmJointState);
        $m!($crate::topics::ARM_COMMAND, $crate::ArmCommand);
        $m!($crate::topics::REFERENCE_SETPOINT, $crate::ReferenceSetpoint);
        $m!($crate::topics::ESTIMATE_STATE, $crate::EstimateState);
        $m!($crate::topics::CONTROL_WRENCH, $crate::ControlWrench);
        $m!($crate::topics::ACTUATORS_COMMAND, $crate::ActuatorsCommand);
        $m!($crate::topics::SYSTEM_MODE, $crate::SystemMode);
        $m!($crate::topics::SYSTEM_HEALTH, $crate::SystemHealth);
        $m!($crate::topics::SYSTEM_LINK, $crate::LinkStatus);
        $m!($crate::topics::SIM_TRUTH, $crate::SimTruth);
        $m!($crate::topics::SIM_ACK, $crate::TickAck);
    };
}

pub const SIM_CLOCK: Topic<SimClock> = Topic::new("sim/clock");
pub const HW_FT: Topic<HwFt> = Topic::new("hw/ft");
pub const HW_MOCAP: Topic<HwMocap> = Topic::new("hw/mocap");
pub const HW_IMU: Topic<HwImu> = Topic::new("hw/imu");
pub const HW_ACTUATORS: Topic<HwActuators> = Topic::new("hw/actuators");
pub const SENSORS_FT: Topic<SensorsFt> = Topic::new("sensors/ft");
pub const SENSORS_MOCAP: Topic<SensorsMocap> = Topic::new("sensors/mocap");
pub const SENSORS_WORKPIECES: Topic<SensorsWorkpieces> = Topic::new("sensors/workpieces");
pub const SENSORS_IMU: Topic<SensorsImu> = Topic::new("sensors/imu");
pub const ARM_JOINT_STATE: Topic<ArmJointState> = Topic::new("arm/joint_state");
pub const ARM_COMMAND: Topic<ArmCommand> = Topic::new("arm/command");
pub const REFERENCE_SETPOINT: Topic<ReferenceSetpoint> = Topic::new("reference/setpoint");
pub const ESTIMATE_STATE: Topic<EstimateState> = Topic::new("estimate/state");
pub const CONTROL_WRENCH: Topic<ControlWrench> = Topic::new("control/wrench");
pub const ACTUATORS_COMMAND: Topic<ActuatorsCommand> = Topic::new("actuators/command");
pub const SYSTEM_MODE: Topic<SystemMode> = Topic::new("system/mode");
pub const SYSTEM_HEALTH: Topic<SystemHealth> = Topic::new("system/health");
pub const SYSTEM_LINK: Topic<LinkStatus> = Topic::new("system/link");
pub const SIM_TRUTH: Topic<SimTruth> = Topic::new("sim/truth");
pub const SIM_ACK: Topic<TickAck> = Topic::new("sim/ack");

/// Every topic, in declaration order.
pub fn all() -> Vec<TopicInfo> {
    let mut v = Vec::new();
    macro_rules! push {
        ($c:expr, $t:ty) => {
            v.push($c.info());
        };
    }
    for_each_topic!(push);
    v
}

/// Looks a topic up by name.
pub fn find(name: &str) -> Option<TopicInfo> {
    all().into_iter().find(|t| t.name == name)
}
