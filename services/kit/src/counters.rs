//! Each service's end-of-run counters, typed: written by the service to `run_dir/NAME.json`
//! when its loop ends, read back typed by the supervisor. A missing file or a missing field
//! is an error that names the file, never a silent zero.

use crate::{Service, ServiceArgs};
use serde::{de::DeserializeOwned, Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum CounterError {
    /// The counters could not be written.
    #[error("cannot write {path}: {source}")]
    Write { path: PathBuf, source: std::io::Error },
    /// The file is not there: the service did not end its loop (it was killed, or failed).
    #[error("{path}: no counters (the service did not finish its run): {source}")]
    Missing { path: PathBuf, source: std::io::Error },
    /// The file does not hold this service's counters (a renamed or missing field).
    #[error("{path}: {source}")]
    Malformed { path: PathBuf, source: serde_json::Error },
}

/// The path of a service's counters in a run directory.
pub fn path(run_dir: &Path, service: Service) -> PathBuf {
    run_dir.join(format!("{}.json", service.name()))
}

/// Writes a service's counters to `run_dir/NAME.json`.
pub fn write<T: Serialize>(args: &ServiceArgs, service: Service, c: &T) -> Result<(), CounterError> {
    let path = path(&args.run_dir, service);
    let text = serde_json::to_string(c).expect("counters are plain numbers and strings");
    crate::files::write_private(&path, text.as_bytes()).map_err(|source| CounterError::Write { path, source })
}

/// Reads a service's counters back, typed.
pub fn read<T: DeserializeOwned>(run_dir: &Path, service: Service) -> Result<T, CounterError> {
    let path = path(run_dir, service);
    let text = std::fs::read_to_string(&path).map_err(|source| CounterError::Missing { path: path.clone(), source })?;
    serde_json::from_str(&text).map_err(|source| CounterError::Malformed { path, source })
}

/// A latency distribution's summary (µs).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Latency {
    pub p50: u64,
    pub p90: u64,
    pub p99: u64,
    pub p999: u64,
    pub max: u64,
    pub samples: u64,
}

/// A MAVLink endpoint's link counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Mavlink {
    pub frames: u64,
    pub crc_errors: u64,
    pub framing_errors: u64,
    pub unknown_messages: u64,
    pub payload_errors: u64,
    /// Whether the link signs and takes only signed frames (`run.mavlink_key`).
    pub signed: bool,
    /// On a signed link: frames without a signature, and with a wrong one or a replayed
    /// timestamp.
    pub unsigned: u64,
    pub bad_signatures: u64,
    pub sequence_gaps: u64,
    pub frames_lost: u64,
    pub send_errors: u64,
    /// Datagrams from a socket that is not the pinned peer, or with another's MAVLink ids.
    pub foreign: u64,
    /// On a serial line: what the line itself did.
    pub serial: Option<SerialLine>,
    /// COMMAND_ACKs this end read: accepted, and refused (denied, unsupported, failed).
    pub acks_accepted: u64,
    pub acks_refused: u64,
}

/// A serial line's counters (`omav_kit::line`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct SerialLine {
    /// Times the line was opened (1 for a line that never dropped), failed to open, and
    /// hung up.
    pub opens: u64,
    pub open_failures: u64,
    pub hangups: u64,
    /// Bytes between frames given up (noise, a wrong baud rate, torn frames) and reads that
    /// ended inside a frame (it was completed by the next).
    pub skipped_bytes: u64,
    pub split_frames: u64,
    /// Writes the line's output queue cut short.
    pub short_writes: u64,
}

/// The arm driver's Dynamixel bus (`omav_drivers::arm_bus::BusStats` and its line).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Dynamixel {
    pub requests: u64,
    pub answers: u64,
    /// Rounds with every joint's reading (the arm's joint states published).
    pub rounds: u64,
    /// Rounds and bring-up instructions whose answers did not all come.
    pub timeouts: u64,
    /// Answers with an error byte, and answers nobody asked for.
    pub servo_errors: u64,
    pub unexpected: u64,
    /// Answers that came after their round was given up on (counted in `timeouts`).
    pub late: u64,
    /// Packets that failed their CRC, and lengths no packet has.
    pub crc_errors: u64,
    pub bad_lengths: u64,
    pub goal_writes: u64,
    /// Targets the arm's inverse kinematics could not reach (no goal written for them).
    pub unreachable_targets: u64,
    /// Times the servos were brought up (1 when the bus never dropped).
    pub bring_ups: u64,
    pub serial: Option<SerialLine>,
}

/// The plant's emulated servos (the rig's).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct DynamixelServos {
    pub instructions: u64,
    pub refused: u64,
    pub goals: u64,
    pub crc_errors: u64,
    pub skipped_bytes: u64,
}

/// The plant's NatNet server.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct NatNetServer {
    pub frames_sent: u64,
    pub request_errors: u64,
    /// Clients it streams to at the end.
    pub clients: u64,
    /// Connects refused: the server was serving its most clients.
    pub refused: u64,
}

/// The plant's simulated Rokubi SubDevice.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Subdevice {
    pub frames: u64,
    pub bad_frames: u64,
    pub logical_cycles: u64,
    pub sdo_requests: u64,
    pub sdo_aborts: u64,
    pub eeprom_reads: u64,
    pub al_transitions: u64,
    pub al_errors: u64,
    /// Its AL state at the end (1 INIT, 2 PRE-OP, 4 SAFE-OP, 8 OP).
    pub state: u8,
    /// Frames from a socket that is not the MainDevice's (the UDP wire): never processed.
    pub foreign: u64,
    /// Receives and answers its link refused (the NIC down: ENETDOWN): the device is off the
    /// wire while it is, as a SubDevice behind a pulled cable; never a crash.
    pub link_errors: u64,
}

impl Subdevice {
    pub fn of(d: &omav_wire::ethercat::SubDevice, foreign: u64) -> Self {
        let s = d.stats;
        Subdevice {
            frames: s.frames,
            bad_frames: s.bad_frames,
            logical_cycles: s.logical_cycles,
            sdo_requests: s.sdo_requests,
            sdo_aborts: s.sdo_aborts,
            eeprom_reads: s.eeprom_reads,
            al_transitions: s.al_transitions,
            al_errors: s.al_errors,
            state: d.state(),
            foreign,
            link_errors: 0,
        }
    }
}

/// The most offboard-loss times a plant keeps (allocated at start-up).
pub const MAX_FC_LOSS_TIMES: usize = 64;

/// `plant`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Plant {
    /// Tool targets the arm could not reach.
    pub arm_rejections: u64,
    pub ticks: u64,
    pub wall_s: f64,
    /// Real time: ticks started more than one period late.
    pub late_ticks: u64,
    /// Real time: sensor sample → actuator frame, on every frame the flight controller flies.
    pub latency_e2e_us: Option<Latency>,
    pub collisions: u32,
    pub fc_offboard_losses: u32,
    /// Real time: when each offboard loss engaged the flight controller's hold (monotonic ns,
    /// the clock the set's JSON uses: a rig's fault and the set's answer compare). At most
    /// [`MAX_FC_LOSS_TIMES`] kept.
    pub fc_offboard_loss_ns: Vec<u64>,
    /// sim-wire: the flight controller's MAVLink endpoint.
    pub mavlink: Option<Mavlink>,
    /// sim-wire: actuator frames that failed validation.
    pub wire_rejections: u64,
    pub fc_arm_commands: u64,
    /// COMMAND_LONG MAV_CMD_DO_SET_MODE taken, and commands answered UNSUPPORTED.
    pub fc_mode_commands: u64,
    pub fc_unsupported_commands: u64,
    pub natnet: Option<NatNetServer>,
    pub ethercat_subdevice: Option<Subdevice>,
    /// The rig's Dynamixel servos (the delta arm's, on their pseudo-terminal).
    #[serde(default)]
    pub dynamixel_servos: Option<DynamixelServos>,
    /// What the rig did to its devices (`--fault unplug:`, `noise:`), by the plant's clock
    /// (s into the run).
    pub rig_faults: Vec<RigFaultDone>,
    /// Noise bytes the rig wrote onto the flight controller's line.
    pub noise_bytes: u64,
    /// The truth's summary: what the rig (`omav hil`), which sees no topic of the set's,
    /// reports of the flight.
    pub truth: TruthSummary,
}

/// The flight as the plant's truth saw it, over the run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct TruthSummary {
    /// The body's highest and last position (world, m).
    pub max_height_m: f64,
    pub final_position_w_m: [f64; 3],
    /// The largest tilt of the body from level (deg).
    pub max_tilt_deg: f64,
    /// Time the tool was in contact (s), and how many contacts began.
    pub contact_s: f64,
    pub contacts: u32,
    /// The contact force's magnitude more than [`STEADY_CONTACT_S`] into each contact: its
    /// mean and spread (N), over `steady_contact_s` of samples.
    pub steady_contact_s: f64,
    pub steady_force_mean_n: f64,
    pub steady_force_std_n: f64,
}

/// How long into a contact its force counts as steady (s), for [`TruthSummary`].
pub const STEADY_CONTACT_S: f64 = 0.5;

/// Sums a run's truth into a [`TruthSummary`], sample by sample.
#[derive(Debug, Clone, Copy, Default)]
pub struct TruthTally {
    s: TruthSummary,
    /// The smallest cosine of the tilt so far (the largest tilt: one acos at the summary,
    /// not one per tick).
    min_cos_tilt: Option<f64>,
    in_contact_for_s: f64,
    n: f64,
    sum: f64,
    sum_sq: f64,
}

impl TruthTally {
    /// One truth sample, `dt_s` after the last.
    pub fn add(&mut self, t: &omav_messages::SimTruth, dt_s: f64) {
        let s = &mut self.s;
        s.max_height_m = s.max_height_m.max(t.position_w_m[2]);
        s.final_position_w_m = t.position_w_m;
        // The body's z axis against the world's: R[2][2] = 1 - 2(x² + y²), q = [w, x, y, z].
        let [_, x, y, _] = t.q_wb;
        let c = (1.0 - 2.0 * (x * x + y * y)).clamp(-1.0, 1.0);
        self.min_cos_tilt = Some(self.min_cos_tilt.map_or(c, |m| m.min(c)));
        if t.in_contact == 0 {
            self.in_contact_for_s = 0.0;
            return;
        }
        if self.in_contact_for_s == 0.0 {
            s.contacts += 1;
        }
        self.in_contact_for_s += dt_s;
        s.contact_s += dt_s;
        if self.in_contact_for_s > STEADY_CONTACT_S {
            let f = t.contact_force_b_n;
            let m = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
            self.n += 1.0;
            self.sum += m;
            self.sum_sq += m * m;
            s.steady_contact_s += dt_s;
        }
    }

    pub fn summary(&self) -> TruthSummary {
        let mut s = self.s;
        s.max_tilt_deg = self.min_cos_tilt.map_or(0.0, |c| c.acos().to_degrees());
        if self.n > 0.0 {
            s.steady_force_mean_n = self.sum / self.n;
            s.steady_force_std_n = (self.sum_sq / self.n - s.steady_force_mean_n.powi(2)).max(0.0).sqrt();
        }
        s
    }
}

/// One fault the rig did.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RigFaultDone {
    /// As given: `unplug:fc@3s+500ms`.
    pub fault: String,
    pub device: String,
    pub from_s: f64,
    /// None: not put back before the run ended.
    pub to_s: Option<f64>,
    /// The same moments on CLOCK_MONOTONIC (ns): the supervisor's clock.
    pub from_ns: u64,
    pub to_ns: Option<u64>,
}

/// The NatNet client (the mocap driver on the wire).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct NatNetClient {
    pub connected: bool,
    pub body_found: bool,
    pub frames: u64,
    pub gaps: u64,
    pub frames_lost: u64,
    pub stale: u64,
    pub untracked: u64,
    pub missing_body: u64,
    pub errors: u64,
    /// Datagrams from anyone but the configured server's command socket and data port.
    pub foreign: u64,
    /// Poses that jumped from the last good one (refused), and poses held back while the
    /// stream was being acquired.
    pub jumps: u64,
    pub acquiring: u64,
    /// The frames came multicast (a group joined), not unicast.
    pub multicast: bool,
    /// The task's workpieces whose rigid bodies the model named, and the `sensors/workpieces`
    /// samples published.
    #[serde(default)]
    pub workpieces_found: u64,
    #[serde(default)]
    pub workpieces_sent: u64,
}

/// The trajectory service: the workpieces' frames motion capture located, taken and refused
/// (farther from the task's frame than the tolerance).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    pub workpieces_located: u64,
    pub workpieces_refused: u64,
}

/// The EtherCAT MainDevice (the FT driver on the wire).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Ethercat {
    pub op: bool,
    pub rate_hz: i16,
    pub tare: [f32; 6],
    pub vendor: u32,
    pub product: u32,
    pub serial: u32,
    pub cycles: u64,
    /// Cycles lost while the SubDevice was answering (in flight).
    pub lost: u64,
    /// Cycles lost after its last answer: the SubDevice (the plant) ended first.
    pub lost_at_end: u64,
    pub wkc_errors: u64,
    pub sensor_errors: u64,
    pub saturated: u64,
    /// Why bring-up failed (the stage and ethercrab's error), if it did.
    pub failed: Option<String>,
    /// ethercrab's error on the last lost cycle.
    pub last_error: Option<String>,
    /// Datagrams on the UDP wire from a socket that is not the SubDevice's: dropped, the
    /// cycle goes on.
    pub foreign: u64,
    /// Frames the MainDevice could not match to one in flight: on the UDP wire, the
    /// SubDevice's late answers to cycles already booked in `lost` (a stall of either end);
    /// on an interface, also anyone's frame of our EtherType (a stray master's). Dropped.
    pub unmatched: u64,
    /// Cycles that found the SubDevice out of OP; times it stayed out (and was brought up
    /// again), times it came back; its last AL state seen out of OP.
    pub not_op_cycles: u64,
    pub left_op: u64,
    pub recovered: u64,
    pub last_al_state: u8,
}

/// `ft-driver`, `imu-driver`, `mocap-driver`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Driver {
    /// Frames the driver core refused (invalid, sensor fault, stale).
    pub rejections: u64,
    /// On the vehicle: samples that came before the set's first clock tick (no time in the
    /// set to stamp them with: dropped, counted).
    pub unclocked: u64,
    /// Lockstep: the last tick handled.
    pub last_tick: Option<u64>,
    pub mavlink: Option<Mavlink>,
    pub natnet: Option<NatNetClient>,
    pub ethercat: Option<Ethercat>,
    pub dynamixel: Option<Dynamixel>,
}

/// `clock` (the vehicle's set).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Clock {
    /// Ticks published (from the epoch: a restart goes on from there).
    pub ticks: u64,
    /// Ticks that left more than a period late.
    pub late_ticks: u64,
    /// The set's epoch (monotonic ns of tick 0).
    pub epoch_ns: u64,
}

/// `ekf`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Ekf {
    /// Measurements rejected: gated, too old, non-finite, invalid, overflow.
    pub rejected: u64,
    /// The same, by why: the innovation gate, a stamp older than the history, a non-finite
    /// value, a message that failed validation, the pending queue full.
    pub gated: u64,
    pub too_old: u64,
    pub non_finite: u64,
    pub invalid: u64,
    pub overflow: u64,
}

/// `actuator-bridge`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Bridge {
    pub rejections: u64,
    pub mavlink: Option<Mavlink>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_truths_tally_counts_contacts_and_their_steady_force_only() {
        let mut tally = TruthTally::default();
        let level = omav_messages::SimTruth { q_wb: omav_messages::Q_IDENTITY, position_w_m: [0.0, 0.0, 1.0], ..Default::default() };
        let dt = 0.01;
        for k in 0..300 {
            // A contact from 1 s to 2 s: 2 N for its first 0.48 s, then 3 N (the steady part
            // begins once 0.5 s of contact have passed: the 50th or 51st sample, as the sum
            // of the steps rounds).
            let touching = (100..200).contains(&k);
            let f = if k < 148 { 2.0 } else { 3.0 };
            tally.add(&omav_messages::SimTruth { in_contact: touching as u8, contact_force_b_n: [0.0, 0.0, if touching { f } else { 0.0 }], ..level }, dt);
        }
        // 20° about x: the body's z is 20° from the world's.
        let (s, c) = (10f64.to_radians().sin(), 10f64.to_radians().cos());
        tally.add(&omav_messages::SimTruth { q_wb: [c, s, 0.0, 0.0], position_w_m: [0.5, 0.0, 1.5], ..level }, dt);
        let t = tally.summary();
        assert_eq!(t.contacts, 1);
        assert!((t.contact_s - 1.0).abs() < 1e-9);
        assert!((t.steady_force_mean_n - 3.0).abs() < 1e-9, "only the steady part: {}", t.steady_force_mean_n);
        assert!(t.steady_force_std_n < 1e-6);
        assert!((t.max_tilt_deg - 20.0).abs() < 1e-6, "{}", t.max_tilt_deg);
        assert_eq!((t.max_height_m, t.final_position_w_m), (1.5, [0.5, 0.0, 1.5]));
    }

    fn args(dir: &Path) -> ServiceArgs {
        ServiceArgs {
            scenario: PathBuf::new(),
            seed: 1,
            namespace: String::new(),
            lockstep: true,
            run_dir: dir.to_path_buf(),
            duration_s: None,
            nice: None,
            wait: omav_runtime::WaitStrategy::Event,
            mavlink_key: None,
            operator: false,
            rig: false,
            sensors: None,
            link_config: None,
            restart: 0,
            source: crate::SourceKind::Sim,
            ethercat_interface: None,
            device: Vec::new(),
            rig_faults: Vec::new(),
        }
    }

    #[test]
    fn round_trip_and_missing_is_an_error() {
        let dir = std::env::temp_dir().join(format!("omav-counters-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let a = args(&dir);
        let c = Driver { rejections: 3, last_tick: Some(9), ..Default::default() };
        write(&a, Service::FtDriver, &c).unwrap();
        assert_eq!(read::<Driver>(&dir, Service::FtDriver).unwrap(), c);
        assert!(matches!(read::<Driver>(&dir, Service::ImuDriver), Err(CounterError::Missing { .. })));
        // A renamed field is not read as zero.
        std::fs::write(path(&dir, Service::Ekf), r#"{"rejections": 4}"#).unwrap();
        assert!(matches!(read::<Ekf>(&dir, Service::Ekf), Err(CounterError::Malformed { .. })));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
