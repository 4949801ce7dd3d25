//! The wire protocols' links in the process set (`run.source = "sim-wire"`): the flight
//! controller (the plant) and its companion-side peers (the IMU driver, the actuator bridge)
//! talk MAVLink 2 over UDP on the loopback instead of the `hw/imu` and `hw/actuators` topics.
//!
//! Addresses: a server (the flight controller's MAVLink port) binds an ephemeral port and
//! writes `run_dir/NAME.addr`; its peers read it at start (so parallel runs never meet). On
//! the vehicle the addresses come from the manifest's arguments instead.

use crate::ServiceError;
use omav_runtime::UdpLink;
use omav_wire::mavlink::{LinkStats, MavHeader, MavMessage, Sender, MAX_FRAME};
use std::net::SocketAddr;
use std::path::Path;

/// How long a peer waits for its server's address at start (the plant writes it before its
/// readiness barrier, so this is start-up time only).
pub const ADDR_WAIT: std::time::Duration = std::time::Duration::from_secs(10);
/// The flight controller's MAVLink endpoint's address file.
pub const FC_MAVLINK: &str = "fc-mavlink";
/// The FT sensor's EtherCAT link: in simulation the Ethernet frames travel whole in UDP
/// datagrams on the loopback (a virtual wire: no raw socket, no root); on the vehicle
/// ethercrab's raw-socket task on the NIC.
pub const ETHERCAT: &str = "ethercat";
/// The motion-capture server's NatNet command port's address file.
pub const NATNET: &str = "natnet";
/// The vehicle's rigid body in the motion-capture system: its streaming id and name.
pub const MOCAP_BODY_ID: i32 = 1;
pub const MOCAP_BODY_NAME: &str = "omav";
/// The server's high-resolution clock (ticks per second): nanoseconds.
pub const NATNET_CLOCK_HZ: u64 = 1_000_000_000;
/// MAVLink system and component ids: the vehicle is system 1; the flight controller is its
/// autopilot (component 1), the IMU driver and the bridge are onboard computers 191 and 192.
pub const SYSTEM_ID: u32 = 1;
pub const COMP_FC: u8 = 1;
pub const COMP_IMU_DRIVER: u8 = 191;
pub const COMP_BRIDGE: u8 = 192;

/// The companion-side MAVLink endpoints' and the clients' own address files: the flight
/// controller and the simulated devices pin their peers to these (a datagram from any other
/// socket is counted as foreign and dropped). The run directory is private to the set
/// (0700, created fresh), so what is in it was written by the set.
pub const IMU_DRIVER_MAVLINK: &str = "imu-driver-mavlink";
pub const BRIDGE_MAVLINK: &str = "bridge-mavlink";
pub const MOCAP_NATNET: &str = "mocap-driver-natnet";
pub const FT_ETHERCAT: &str = "ft-driver-ethercat";

/// The one peer a MAVLink endpoint takes frames from: its socket address and its MAVLink
/// system and component ids. Anything else is foreign: counted, never decoded further.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Peer {
    pub addr: SocketAddr,
    pub system_id: u32,
    pub component_id: u8,
}

impl Peer {
    /// The vehicle's flight controller at `addr`.
    pub fn flight_controller(addr: SocketAddr) -> Self {
        Peer { addr, system_id: SYSTEM_ID, component_id: COMP_FC }
    }
}

/// Binds a loopback UDP link on an ephemeral port.
pub fn bind_local() -> Result<UdpLink, ServiceError> {
    UdpLink::bind("127.0.0.1:0".parse().expect("a literal address")).map_err(|source| ServiceError::Wire { what: "cannot bind a UDP socket on 127.0.0.1".into(), source })
}

/// Writes a server's address for its peers (atomically: a peer never reads half a file).
pub fn publish_addr(run_dir: &Path, name: &str, addr: SocketAddr) -> Result<(), ServiceError> {
    let tmp = run_dir.join(format!("{name}.addr.tmp"));
    crate::files::write_private(&tmp, addr.to_string().as_bytes()).map_err(|source| ServiceError::File { path: tmp.clone(), source })?;
    std::fs::rename(&tmp, run_dir.join(format!("{name}.addr")))?;
    Ok(())
}

/// Reads a peer's address if its file is there yet (a peer that starts after this service);
/// an unparsable file is an error.
pub fn try_addr(run_dir: &Path, name: &str) -> Result<Option<SocketAddr>, ServiceError> {
    let path = run_dir.join(format!("{name}.addr"));
    match std::fs::read_to_string(&path) {
        Ok(t) => t.trim().parse().map(Some).map_err(|e| ServiceError::Peer(format!("{} does not hold an address: {e}", path.display()))),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(source) => Err(ServiceError::File { path, source }),
    }
}

/// Reads a server's address, waiting for it up to [`ADDR_WAIT`].
pub fn wait_addr(run_dir: &Path, name: &str) -> Result<SocketAddr, ServiceError> {
    let path = run_dir.join(format!("{name}.addr"));
    let t0 = std::time::Instant::now();
    loop {
        if let Ok(t) = std::fs::read_to_string(&path) {
            return t.trim().parse().map_err(|e| ServiceError::Peer(format!("{} does not hold an address: {e}", path.display())));
        }
        if t0.elapsed() > ADDR_WAIT {
            return Err(ServiceError::Peer(format!("{} did not appear within {:?}: is the plant (the flight controller's MAVLink endpoint) running?", path.display(), ADDR_WAIT)));
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
}

/// A MAVLink endpoint's codec state: its sequence counter, its link counters and buffers
/// (the socket, a [`UdpLink`], stays with the loop's WaitSet).
pub struct MavEndpoint {
    pub stats: LinkStats,
    sender: Sender,
    buf: [u8; MAX_FRAME],
    rx: [u8; 2048],
    /// Datagrams the socket refused to send (a peer not yet listening).
    pub send_errors: u64,
    /// Datagrams from a socket that is not a pinned peer, or frames with another peer's (or
    /// no peer's) system and component ids: counted and dropped.
    pub foreign: u64,
}

impl MavEndpoint {
    pub fn new(component_id: u8) -> Self {
        Self { stats: LinkStats::default(), sender: Sender::new(SYSTEM_ID, component_id), buf: [0; MAX_FRAME], rx: [0; 2048], send_errors: 0, foreign: 0 }
    }

    pub fn send(&mut self, link: &UdpLink, msg: &MavMessage, to: SocketAddr) {
        let n = self.sender.frame(msg, &mut self.buf);
        if link.send_to(&self.buf[..n], to).is_err() {
            self.send_errors += 1;
        }
    }

    /// The next valid frame from one of `peers`, with the index of the peer it came from.
    /// A datagram from any other socket is counted in [`Self::foreign`] before it is decoded
    /// (a stranger's bytes never reach the link's error counters); a valid frame from a
    /// peer's socket with other ids is foreign too; invalid frames from a peer are counted in
    /// [`Self::stats`]. None of them is returned.
    pub fn recv(&mut self, link: &UdpLink, peers: &[Peer]) -> Result<Option<(MavHeader, MavMessage, usize)>, omav_runtime::RuntimeError> {
        loop {
            match link.try_recv(&mut self.rx).map_err(|e| omav_runtime::RuntimeError::Io { topic: "mavlink", reason: e.to_string() })? {
                None => return Ok(None),
                Some((n, from)) => {
                    let Some(i) = peers.iter().position(|p| p.addr == from) else {
                        self.foreign += 1;
                        continue;
                    };
                    if let Ok((h, m)) = self.stats.receive(&self.rx[..n]) {
                        if h.system_id != peers[i].system_id || h.component_id != peers[i].component_id {
                            self.foreign += 1;
                            continue;
                        }
                        return Ok(Some((h, m, i)));
                    }
                }
            }
        }
    }

    pub fn counters(&self) -> crate::counters::Mavlink {
        let s = &self.stats;
        crate::counters::Mavlink {
            frames: s.frames,
            crc_errors: s.crc_errors,
            framing_errors: s.framing_errors,
            unknown_messages: s.unknown_messages,
            payload_errors: s.payload_errors,
            sequence_gaps: s.sequence_gaps,
            frames_lost: s.frames_lost,
            send_errors: self.send_errors,
            foreign: self.foreign,
        }
    }
}
