//! What every service is started with (`omav service NAME ...`, built by the supervisor).

use crate::ServiceError;
use std::path::PathBuf;

/// Where the drivers' raw frames come from, parsed once from the manifest's `run.source`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SourceKind {
    /// The plant's `hw/*` topics.
    Sim,
    /// The plant speaks the wire protocols: MAVLink to the IMU driver and the bridge, NatNet
    /// to the mocap driver, EtherCAT to the FT driver.
    SimWire,
    /// The vehicle: the drivers talk to the real devices named by `--device`, no plant runs,
    /// and the set's clock is the clock service's (a device's own time stamps nothing: each
    /// sample is stamped with the set's time at its receipt).
    Hardware,
}

impl SourceKind {
    pub fn parse(s: &str) -> Result<SourceKind, ServiceError> {
        match s {
            "sim" => Ok(SourceKind::Sim),
            "sim-wire" => Ok(SourceKind::SimWire),
            "hardware" => Ok(SourceKind::Hardware),
            other => Err(ServiceError::UnknownSource(other.to_string())),
        }
    }

    pub const fn name(self) -> &'static str {
        match self {
            SourceKind::Sim => "sim",
            SourceKind::SimWire => "sim-wire",
            SourceKind::Hardware => "hardware",
        }
    }

    /// Is this run on the wire protocols?
    pub const fn wired(self) -> bool {
        matches!(self, SourceKind::SimWire | SourceKind::Hardware)
    }

    /// Do the devices' own clocks stand apart from the set's? On the vehicle they do: a
    /// driver stamps each sample with the set's time at its receipt
    /// ([`crate::clock::SetTime`]); the simulator's devices count on the plant's clock.
    pub const fn restamps(self) -> bool {
        matches!(self, SourceKind::Hardware)
    }
}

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
    pub source: SourceKind,
    /// sim-wire: put the EtherCAT link on this network interface (a raw socket: the plant's
    /// SubDevice on one end of a veth pair, the FT driver's MainDevice on the other) instead
    /// of the UDP virtual wire. Needs CAP_NET_RAW.
    pub ethercat_interface: Option<String>,
    /// The devices this service talks to (`--device`, the manifest's `args`): on the vehicle
    /// always; in simulation over the wire, the plant's emulated devices on a transport other
    /// than the loopback's unicast (a serial line, multicast).
    pub device: Vec<crate::device::DeviceSpec>,
    /// The plant as the rig: what it does to its devices during the run (`omav up --fault
    /// unplug:` and `noise:`).
    pub rig_faults: Vec<crate::device::RigFault>,
    /// The nice value the service's loop takes once its ports are up (the manifest's `nice`
    /// when it yields, > 0): start-up runs at the set's priority (see
    /// `omav_runtime::Wake::nice_once_running`).
    pub nice: Option<i8>,
    /// How the service's loop waits (the manifest's `wait`).
    pub wait: omav_runtime::WaitStrategy,
    /// The run's MAVLink 2 signing key file (the manifest's `run.mavlink_key`): every MAVLink
    /// endpoint signs what it sends and takes only frames signed with it.
    pub mavlink_key: Option<PathBuf>,
    /// The set is flown by the operator's commands (`omav up --operator`, the vehicle): the
    /// flight chain waits for `system/mode.operator` to arm, take off and start.
    pub operator: bool,
    /// The plant as the rig of a vehicle's set (`omav hil`): it plays the devices alone, on
    /// the addresses its `--device`s name, waiting for no set's readiness (the set is another
    /// run, in another namespace, perhaps another network namespace).
    pub rig: bool,
    /// The vehicle's own sensors over the task's (`--sensors`: the manifest's `run.sensors`,
    /// `omav hil --sensors`), applied wherever the task is resolved.
    pub sensors: Option<PathBuf>,
    /// The ground link's configuration (the manifest's `run.ground_link`, `omav up
    /// --ground-link`): read by the ground-link service only.
    pub link_config: Option<PathBuf>,
}

impl ServiceArgs {
    /// The flight controller's MAVLink link, if named.
    pub fn mavlink_device(&self) -> Option<&crate::device::DeviceSpec> {
        use crate::device::DeviceSpec as D;
        self.device.iter().find(|d| matches!(d, D::MavlinkSerial { .. } | D::MavlinkUdp { .. }))
    }

    /// The arm's Dynamixel bus (`--device dynamixel:serial:`), if named.
    pub fn dynamixel_device(&self) -> Option<(&std::path::Path, u32)> {
        use crate::device::DeviceSpec as D;
        self.device.iter().find_map(|d| if let D::DynamixelSerial { path, baud } = d { Some((path.as_path(), *baud)) } else { None })
    }

    /// The Rokubi's EtherCAT interface, if named (`--device rokubi-ethercat:`, or the plant's
    /// `--ethercat-interface`).
    pub fn ethercat_device(&self) -> Option<&str> {
        use crate::device::DeviceSpec as D;
        self.device.iter().find_map(|d| if let D::RokubiEthercat { interface } = d { Some(interface.as_str()) } else { None }).or(self.ethercat_interface.as_deref())
    }

    /// The motion-capture server, if named.
    pub fn natnet_device(&self) -> Option<(std::net::SocketAddr, Option<&crate::device::Multicast>)> {
        use crate::device::DeviceSpec as D;
        self.device.iter().find_map(|d| if let D::NatNet { server, multicast } = d { Some((*server, multicast.as_ref())) } else { None })
    }
}

/// The operator's phase a service assumes before the supervisor's first `system/mode`: an
/// operated set's first start waits on the ground (DISARMED); a restart takes the phase from
/// the next `system/mode` and, until it comes, acts as without an operator (the controller),
/// waits (the trajectory) or sends nothing (the bridge: neither spin rotors on the ground nor
/// stop them in the air for want of a message).
pub fn initial_operator_phase(args: &ServiceArgs) -> u8 {
    if args.operator && args.restart == 0 {
        omav_messages::operator::DISARMED
    } else {
        omav_messages::operator::AUTO
    }
}

/// Simulated time of a plant tick, computed as the plant computes it (1 / rate per tick).
pub fn tick_time(res: &omav_flight::Resolved, tick: u64) -> f64 {
    tick as f64 * (1.0 / res.plant.integration.rate_hz)
}
