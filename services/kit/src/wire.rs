//! The wire protocols' links in the process set (`run.source = "sim-wire"`): the flight
//! controller (the plant) and its companion-side peers (the IMU driver, the actuator bridge)
//! talk MAVLink 2 over UDP on the loopback instead of the `hw/imu` and `hw/actuators` topics.
//!
//! Addresses: a server (the flight controller's MAVLink port) binds an ephemeral port and
//! writes `run_dir/NAME.addr`; its peers read it at start (so parallel runs never meet). On
//! the vehicle the addresses come from the manifest's arguments instead.

use crate::ServiceError;
use omav_runtime::UdpLink;
use omav_wire::mavlink::{LinkStats, MavHeader, MavMessage, Sender, Signing, MAX_FRAME};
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

/// MAVLink 2 signing link ids, one per sending endpoint (a stream is its link id, system
/// and component: each keeps its own timestamps).
pub const LINK_ID_FC: u8 = 0;
pub const LINK_ID_IMU_DRIVER: u8 = 1;
pub const LINK_ID_BRIDGE: u8 = 2;

/// Why a MAVLink signing key file cannot be used (each names the file).
#[derive(Debug, thiserror::Error)]
pub enum KeyFileError {
    /// It cannot be read (missing, a directory, no permission).
    #[error("MAVLink signing key {path}: {source}")]
    Io { path: std::path::PathBuf, source: std::io::Error },
    /// Others than its owner may read or write it: a key the whole machine can read signs
    /// nothing.
    #[error("MAVLink signing key {path}: mode {mode:o}, others than its owner may read it (chmod 600)")]
    Mode { path: std::path::PathBuf, mode: u32 },
    /// Owned by another user than this process's (or root): someone else can change it.
    #[error("MAVLink signing key {path}: owned by uid {owner}, not by this user or root")]
    Owner { path: std::path::PathBuf, owner: u32 },
    /// It is not a regular file, or does not hold 64 hex digits (32 bytes), with an optional newline.
    #[error("MAVLink signing key {path}: {what} (64 hex digits, 32 bytes, expected; `omav mavlink-key FILE` writes one)")]
    Format { path: std::path::PathBuf, what: String },
}

/// Reads a MAVLink 2 signing key: 64 hex digits in a file only its owner may read (opened
/// without following a symlink).
pub fn read_signing_key(path: &Path) -> Result<[u8; 32], KeyFileError> {
    use std::io::Read;
    use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
    let io = |source| KeyFileError::Io { path: path.to_path_buf(), source };
    // Non-blocking: a FIFO planted at the path must not hang `omav up --check`.
    let mut f = std::fs::OpenOptions::new().read(true).custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK).open(path).map_err(io)?;
    let meta = f.metadata().map_err(io)?;
    let format = |what: String| KeyFileError::Format { path: path.to_path_buf(), what };
    if !meta.file_type().is_file() {
        return Err(format("not a regular file".into()));
    }
    let mode = meta.mode() & 0o777;
    if mode & 0o077 != 0 {
        return Err(KeyFileError::Mode { path: path.to_path_buf(), mode });
    }
    let me = omav_runtime::effective_uid();
    if meta.uid() != me && meta.uid() != 0 {
        return Err(KeyFileError::Owner { path: path.to_path_buf(), owner: meta.uid() });
    }
    let mut text = String::with_capacity(66);
    // At most one byte past a key and its newline: a longer file is refused, not truncated.
    f.by_ref().take(66).read_to_string(&mut text).map_err(io)?;
    let hex = text.strip_suffix('\n').unwrap_or(&text);
    if hex.len() != 64 {
        return Err(format(format!("{} bytes", hex.len())));
    }
    if let Some(i) = hex.bytes().position(|b| !b.is_ascii_hexdigit()) {
        return Err(format(format!("not hex at character {}", i + 1)));
    }
    let mut key = [0u8; 32];
    for (i, b) in key.iter_mut().enumerate() {
        *b = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).map_err(|_| format(format!("not hex at character {}", 2 * i + 1)))?;
    }
    Ok(key)
}

/// Writes a new random signing key (from the kernel's random source) to a new file, mode
/// 0600; an existing file is never overwritten.
pub fn write_signing_key(path: &Path) -> Result<(), KeyFileError> {
    use std::io::{Read, Write};
    use std::os::unix::fs::OpenOptionsExt;
    let io = |source| KeyFileError::Io { path: path.to_path_buf(), source };
    let mut key = [0u8; 32];
    std::fs::File::open("/dev/urandom").and_then(|mut r| r.read_exact(&mut key)).map_err(io)?;
    let mut hex = String::with_capacity(65);
    for b in key {
        hex.push_str(&format!("{b:02x}"));
    }
    hex.push('\n');
    let mut f = std::fs::OpenOptions::new().write(true).create_new(true).mode(0o600).custom_flags(libc::O_NOFOLLOW).open(path).map_err(io)?;
    f.write_all(hex.as_bytes()).and_then(|()| f.sync_all()).map_err(io)
}

/// The signing of a MAVLink endpoint: its link id with the run's key, if the manifest names
/// one (`run.mavlink_key`).
pub fn signing(args: &crate::ServiceArgs, link_id: u8) -> Result<Option<Signing>, KeyFileError> {
    args.mavlink_key.as_deref().map(|p| read_signing_key(p).map(|k| Signing::new(&k, link_id))).transpose()
}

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

/// Binds a UDP link for talking to `peer`: on the loopback if the peer is there, else on
/// every address of its family (the route picks the NIC), on an ephemeral port.
pub fn bind_towards(peer: SocketAddr) -> Result<UdpLink, ServiceError> {
    if peer.ip().is_loopback() {
        return bind_local();
    }
    let any: SocketAddr = if peer.is_ipv4() { "0.0.0.0:0" } else { "[::]:0" }.parse().expect("a literal address");
    UdpLink::bind(any).map_err(|source| ServiceError::Wire { what: format!("cannot bind a UDP socket towards {peer}"), source })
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
    /// Signs what it sends and takes only signed frames, when the run has a key.
    signing: Option<Signing>,
    buf: [u8; MAX_FRAME],
    rx: [u8; 2048],
    /// Datagrams the socket refused to send (a peer not yet listening).
    pub send_errors: u64,
    /// Datagrams from a socket that is not a pinned peer, or frames with another peer's (or
    /// no peer's) system and component ids: counted and dropped.
    pub foreign: u64,
}

impl MavEndpoint {
    pub fn new(component_id: u8, signing: Option<Signing>) -> Self {
        Self { stats: LinkStats::default(), sender: Sender::new(SYSTEM_ID, component_id), signing, buf: [0; MAX_FRAME], rx: [0; 2048], send_errors: 0, foreign: 0 }
    }

    /// The endpoint's signing, if its link is signed.
    pub fn signing(&self) -> Option<&Signing> {
        self.signing.as_ref()
    }

    /// The next valid frame `deframer` finds in a line's bytes, counted in this endpoint's
    /// link counters (and checked against its key).
    pub fn next_in(&mut self, deframer: &mut omav_wire::mavlink::stream::StreamDeframer) -> Option<(MavHeader, MavMessage)> {
        deframer.next(&mut self.stats, self.signing.as_ref())
    }

    /// Encodes `msg` as the endpoint's next frame (for a transport other than its socket).
    pub fn frame(&mut self, msg: &MavMessage) -> &[u8] {
        let n = self.sender.frame(msg, &mut self.buf, self.signing.as_ref());
        &self.buf[..n]
    }

    pub fn send(&mut self, link: &UdpLink, msg: &MavMessage, to: SocketAddr) {
        let n = self.sender.frame(msg, &mut self.buf, self.signing.as_ref());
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
        self.recv_with(link, |from| Ok(peers.iter().position(|p| p.addr == from).map(|i| (i, peers[i]))))
    }

    /// [`Self::recv`] for an endpoint whose peers pin themselves as they start: a datagram
    /// from a socket not in `peers` first calls `learn` (which reads the address files that
    /// have appeared since). A peer publishes its address before it sends, so its first
    /// datagram always finds its file: without the second look, a datagram that arrived
    /// between the last look and this drain would be counted as a stranger's.
    pub fn recv_learning(
        &mut self,
        link: &UdpLink,
        peers: &mut Vec<Peer>,
        mut learn: impl FnMut(&mut Vec<Peer>) -> Result<(), omav_runtime::RuntimeError>,
    ) -> Result<Option<(MavHeader, MavMessage, usize)>, omav_runtime::RuntimeError> {
        self.recv_with(link, |from| {
            if !peers.iter().any(|p| p.addr == from) {
                learn(peers)?;
            }
            Ok(peers.iter().position(|p| p.addr == from).map(|i| (i, peers[i])))
        })
    }

    fn recv_with(
        &mut self,
        link: &UdpLink,
        mut find: impl FnMut(SocketAddr) -> Result<Option<(usize, Peer)>, omav_runtime::RuntimeError>,
    ) -> Result<Option<(MavHeader, MavMessage, usize)>, omav_runtime::RuntimeError> {
        loop {
            match link.try_recv(&mut self.rx).map_err(|e| omav_runtime::RuntimeError::Io { topic: "mavlink", reason: e.to_string() })? {
                None => return Ok(None),
                Some((n, from)) => {
                    let Some((i, peer)) = find(from)? else {
                        self.foreign += 1;
                        continue;
                    };
                    if let Ok((h, m)) = self.stats.receive(&self.rx[..n], self.signing.as_ref()) {
                        if h.system_id != peer.system_id || h.component_id != peer.component_id {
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
            signed: self.signing.is_some(),
            unsigned: s.unsigned,
            bad_signatures: s.bad_signatures,
            sequence_gaps: s.sequence_gaps,
            frames_lost: s.frames_lost,
            send_errors: self.send_errors,
            foreign: self.foreign,
            serial: None,
            acks_accepted: 0,
            acks_refused: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    #[test]
    fn a_signing_key_is_64_hex_digits_only_its_owner_reads() {
        let dir = std::env::temp_dir().join(format!("omav-key-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let key = dir.join("mavlink.key");
        write_signing_key(&key).unwrap();
        assert_eq!(std::fs::metadata(&key).unwrap().permissions().mode() & 0o777, 0o600);
        let k = read_signing_key(&key).unwrap();
        assert_ne!(k, [0u8; 32]);
        assert!(matches!(write_signing_key(&key), Err(KeyFileError::Io { .. })), "an existing key is never overwritten");
        assert_eq!(read_signing_key(&key).unwrap(), k);
        // Readable by others; too short; not hex; a symlink; missing.
        std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o640)).unwrap();
        let e = read_signing_key(&key).unwrap_err();
        assert!(matches!(e, KeyFileError::Mode { mode: 0o640, .. }) && e.to_string().contains("mavlink.key"), "{e}");
        let bad = |name: &str, text: &str| {
            let p = dir.join(name);
            std::fs::write(&p, text).unwrap();
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).unwrap();
            read_signing_key(&p).unwrap_err()
        };
        assert!(matches!(bad("short", "abcd\n"), KeyFileError::Format { .. }));
        assert!(matches!(bad("long", &"a".repeat(70)), KeyFileError::Format { .. }));
        assert!(matches!(bad("nothex", &format!("{}zz\n", "a".repeat(62))), KeyFileError::Format { .. }));
        assert!(matches!(bad("plus", &format!("+f{}\n", "a".repeat(62))), KeyFileError::Format { .. }), "from_str_radix would take a sign");
        assert!(matches!(bad("utf8", &format!("é{}\n", "a".repeat(62))), KeyFileError::Format { .. }), "a multibyte character, no panic");
        let fifo = dir.join("fifo");
        assert!(std::process::Command::new("mkfifo").arg(&fifo).status().unwrap().success());
        assert!(matches!(read_signing_key(&fifo), Err(KeyFileError::Format { .. })), "a FIFO neither hangs nor is taken");
        let link = dir.join("link");
        std::os::unix::fs::symlink(&key, &link).unwrap();
        assert!(matches!(read_signing_key(&link), Err(KeyFileError::Io { .. })), "a symlink is not followed");
        assert!(matches!(read_signing_key(&dir.join("missing")), Err(KeyFileError::Io { .. })));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// The race CI hit: the endpoint looked for its peers' files, then a peer published its
    /// address and sent before the drain. Its datagram is the peer's, never a stranger's;
    /// a stranger's is still foreign, and a stranger never makes the endpoint look again
    /// once every peer is pinned.
    #[test]
    fn a_peer_that_published_after_the_last_look_is_pinned_by_its_first_datagram() {
        let dir = std::env::temp_dir().join(format!("omav-pin-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let me = bind_local().unwrap();
        let mut ep = MavEndpoint::new(COMP_FC, None);
        let (peer, stranger) = (bind_local().unwrap(), bind_local().unwrap());
        let mut peers = Vec::new();
        let mut looks = 0;
        let mut learn = |p: &mut Vec<Peer>| {
            looks += 1;
            if p.is_empty() {
                if let Some(addr) = try_addr(&dir, "peer").unwrap() {
                    p.push(Peer { addr, system_id: SYSTEM_ID, component_id: COMP_BRIDGE });
                }
            }
            Ok(())
        };
        // The last look before the peer started: nothing there.
        learn(&mut peers).unwrap();
        publish_addr(&dir, "peer", peer.local_addr().unwrap()).unwrap();
        let mut tx = MavEndpoint::new(COMP_BRIDGE, None);
        tx.send(&peer, &omav_wire::mavlink::companion_heartbeat(), me.local_addr().unwrap());
        let mut got = None;
        let t0 = std::time::Instant::now();
        while got.is_none() && t0.elapsed() < std::time::Duration::from_secs(5) {
            got = ep.recv_learning(&me, &mut peers, &mut learn).unwrap();
        }
        assert_eq!(got.map(|(h, _, i)| (h.component_id, i)), Some((COMP_BRIDGE, 0)));
        assert_eq!(ep.foreign, 0);
        let mut forger = MavEndpoint::new(COMP_BRIDGE, None);
        forger.send(&stranger, &omav_wire::mavlink::companion_heartbeat(), me.local_addr().unwrap());
        let t0 = std::time::Instant::now();
        while ep.foreign == 0 && t0.elapsed() < std::time::Duration::from_secs(5) {
            assert!(ep.recv_learning(&me, &mut peers, &mut learn).unwrap().is_none());
        }
        assert_eq!(ep.foreign, 1, "the stranger's frame is foreign");
        assert_eq!(looks, 3, "the stranger asked for one more look (the learner reads no file once pinned)");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
