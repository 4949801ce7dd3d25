//! The devices a vehicle's services talk to, as the manifest names them (`--device SPEC` in a
//! driver's or the bridge's `args`): parsed once at start, checked against the machine by
//! `omav up --check` (a tty that is not there, an interface that is down, an address that does
//! not parse are errors naming the manifest's file and key).
//!
//! - `mavlink:serial:PATH:BAUD`: the flight controller on a serial line (raw, 8N1). A
//!   relative PATH is in the run directory: where the hardware-in-the-loop rig and the
//!   simulator's serial flight controller put their pseudo-terminal.
//! - `mavlink:udp:HOST:PORT`: the flight controller's MAVLink UDP port.
//! - `dynamixel:serial:PATH:BAUD`: the delta arm's joint servos (Dynamixel Protocol 2.0) on
//!   their bus adapter's serial line (a U2D2 at /dev/ttyUSB0; X-series servos take 57600 to
//!   4.5 M); a relative PATH is the rig's pseudo-terminal in the run directory.
//! - `rokubi-ethercat:IFACE`: the FT sensor's EtherCAT segment on a network interface.
//! - `natnet:HOST:PORT[?multicast=GROUP:PORT&interface=IFACE]`: the motion-capture server
//!   (OptiTrack Motive) at its command port (1510 by default), its frames unicast to the
//!   client, or multicast to GROUP:PORT (Motive's default 239.255.42.99:1511; port 0: the data
//!   port the server names), joined on IFACE. Port 0 for the server is the simulator's
//!   (its address in the run directory); for the plant (the simulator's Motive) only the
//!   multicast part is read: it multicasts its frames there.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

/// The slowest and fastest serial rates taken (a flight controller's USB CDC-ACM port
/// ignores the rate; a UART runs at 57600 to 3 M).
pub const MIN_BAUD: u32 = 9_600;
pub const MAX_BAUD: u32 = 12_000_000;

/// A device link (see the module's text).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DeviceSpec {
    MavlinkSerial { path: PathBuf, baud: u32 },
    MavlinkUdp { addr: SocketAddr },
    DynamixelSerial { path: PathBuf, baud: u32 },
    RokubiEthercat { interface: String },
    NatNet { server: SocketAddr, multicast: Option<Multicast> },
}

/// Where a NatNet server multicasts its frames, and the interface the client joins it on.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Multicast {
    pub group: std::net::Ipv4Addr,
    /// 0: the data port the server's NAT_SERVERINFO names.
    pub port: u16,
    pub interface: String,
}

impl std::fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DeviceSpec::MavlinkSerial { path, baud } => write!(f, "mavlink:serial:{}:{baud}", path.display()),
            DeviceSpec::MavlinkUdp { addr } => write!(f, "mavlink:udp:{addr}"),
            DeviceSpec::DynamixelSerial { path, baud } => write!(f, "dynamixel:serial:{}:{baud}", path.display()),
            DeviceSpec::RokubiEthercat { interface } => write!(f, "rokubi-ethercat:{interface}"),
            DeviceSpec::NatNet { server, multicast: None } => write!(f, "natnet:{server}"),
            DeviceSpec::NatNet { server, multicast: Some(m) } => write!(f, "natnet:{server}?multicast={}:{}&interface={}", m.group, m.port, m.interface),
        }
    }
}

/// Why a device string is not one.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DeviceSpecError {
    #[error(
        "`{0}`: no such device kind (mavlink:serial:PATH:BAUD, mavlink:udp:HOST:PORT, dynamixel:serial:PATH:BAUD, rokubi-ethercat:IFACE, natnet:HOST:PORT[?multicast=GROUP:PORT&interface=IFACE])"
    )]
    Kind(String),
    #[error("`{spec}`: {why}")]
    Malformed { spec: String, why: String },
}

/// Why a device is not usable on this machine now.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DeviceCheckError {
    #[error("{path}: {why}")]
    Tty { path: PathBuf, why: String },
    #[error("network interface `{interface}`: {why}")]
    Interface { interface: String, why: String },
}

impl DeviceSpec {
    pub fn parse(spec: &str) -> Result<Self, DeviceSpecError> {
        let bad = |why: &str| DeviceSpecError::Malformed { spec: spec.to_string(), why: why.to_string() };
        let serial = |rest: &str, kind: &str| -> Result<(PathBuf, u32), DeviceSpecError> {
            let (path, baud) = rest.rsplit_once(':').ok_or_else(|| bad(&format!("PATH:BAUD expected after {kind}:serial:")))?;
            if path.is_empty() {
                return Err(bad("no tty path"));
            }
            let baud: u32 = baud.parse().map_err(|_| bad(&format!("baud `{baud}` is not a number")))?;
            if !(MIN_BAUD..=MAX_BAUD).contains(&baud) {
                return Err(bad(&format!("baud {baud} outside {MIN_BAUD}..={MAX_BAUD}")));
            }
            Ok((PathBuf::from(path), baud))
        };
        if let Some(rest) = spec.strip_prefix("mavlink:serial:") {
            let (path, baud) = serial(rest, "mavlink")?;
            return Ok(DeviceSpec::MavlinkSerial { path, baud });
        }
        if let Some(rest) = spec.strip_prefix("dynamixel:serial:") {
            let (path, baud) = serial(rest, "dynamixel")?;
            return Ok(DeviceSpec::DynamixelSerial { path, baud });
        }
        if let Some(rest) = spec.strip_prefix("mavlink:udp:") {
            use std::net::ToSocketAddrs;
            // A name resolves once, here: the link is pinned to that one address.
            let addr = rest.to_socket_addrs().map_err(|e| bad(&format!("`{rest}` is not HOST:PORT: {e}")))?.next().ok_or_else(|| bad(&format!("`{rest}` resolves to no address")))?;
            if addr.port() == 0 {
                return Err(bad("port 0"));
            }
            return Ok(DeviceSpec::MavlinkUdp { addr });
        }
        if let Some(iface) = spec.strip_prefix("rokubi-ethercat:") {
            check_interface_name(iface).map_err(|why| bad(&why))?;
            return Ok(DeviceSpec::RokubiEthercat { interface: iface.to_string() });
        }
        if let Some(rest) = spec.strip_prefix("natnet:") {
            use std::net::ToSocketAddrs;
            let (server, options) = rest.split_once('?').unwrap_or((rest, ""));
            let server = server.to_socket_addrs().map_err(|e| bad(&format!("server `{server}` is not HOST:PORT: {e}")))?.next().ok_or_else(|| bad(&format!("`{server}` resolves to no address")))?;
            let (mut group, mut interface) = (None, None);
            for kv in options.split('&').filter(|kv| !kv.is_empty()) {
                match kv.split_once('=') {
                    Some(("multicast", g)) => {
                        let a: std::net::SocketAddrV4 = g.parse().map_err(|_| bad(&format!("multicast `{g}` is not GROUP:PORT")))?;
                        if !a.ip().is_multicast() {
                            return Err(bad(&format!("{} is not a multicast group (224.0.0.0/4)", a.ip())));
                        }
                        group = Some(a);
                    }
                    Some(("interface", i)) => {
                        check_interface_name(i).map_err(|why| bad(&why))?;
                        interface = Some(i.to_string());
                    }
                    _ => return Err(bad(&format!("option `{kv}`: multicast=GROUP:PORT and interface=IFACE are the options"))),
                }
            }
            let multicast = match (group, interface) {
                (Some(g), Some(interface)) => Some(Multicast { group: *g.ip(), port: g.port(), interface }),
                (None, None) => None,
                (Some(_), None) => return Err(bad("multicast needs interface=IFACE (the mocap network's NIC, where the group is joined)")),
                (None, Some(_)) => return Err(bad("interface= without multicast=")),
            };
            return Ok(DeviceSpec::NatNet { server, multicast });
        }
        Err(DeviceSpecError::Kind(spec.to_string()))
    }

    /// Whether `service` talks to this kind of device: the IMU driver, the bridge (and the
    /// plant, as the flight controller's end) to a MAVLink one, the FT driver to the Rokubi.
    pub fn fits(&self, service: crate::Service) -> Result<(), String> {
        use crate::Service as S;
        let ok = match self {
            DeviceSpec::MavlinkSerial { .. } => matches!(service, S::ImuDriver | S::ActuatorBridge | S::Plant),
            DeviceSpec::MavlinkUdp { .. } => matches!(service, S::ImuDriver | S::ActuatorBridge),
            DeviceSpec::DynamixelSerial { .. } => matches!(service, S::ArmDriver | S::Plant),
            DeviceSpec::RokubiEthercat { .. } => matches!(service, S::FtDriver),
            DeviceSpec::NatNet { .. } => matches!(service, S::MocapDriver | S::Plant),
        };
        if ok {
            Ok(())
        } else {
            Err(format!("--device {self}: {} talks to no such device", service.name()))
        }
    }

    /// A serial line's path, resolved against the run directory if relative.
    pub fn tty_path(path: &Path, run_dir: &Path) -> PathBuf {
        if path.is_absolute() {
            path.to_path_buf()
        } else {
            run_dir.join(path)
        }
    }

    /// Whether the device is there now: a tty that exists and is a character device, an
    /// interface that exists and is up. A relative tty path (made by the rig at run time)
    /// and a UDP address are not checked here.
    pub fn check(&self) -> Result<(), DeviceCheckError> {
        match self {
            DeviceSpec::MavlinkSerial { path, .. } | DeviceSpec::DynamixelSerial { path, .. } if path.is_absolute() => {
                use std::os::unix::fs::FileTypeExt;
                let tty = |why: String| DeviceCheckError::Tty { path: path.clone(), why };
                let meta = std::fs::metadata(path).map_err(|e| tty(e.to_string()))?;
                if !meta.file_type().is_char_device() {
                    return Err(tty("not a character device (a serial port is expected)".into()));
                }
                Ok(())
            }
            DeviceSpec::RokubiEthercat { interface } => interface_up(interface),
            DeviceSpec::NatNet { multicast: Some(m), .. } => interface_up(&m.interface),
            _ => Ok(()),
        }
    }
}

/// A device the rig (the plant, playing the vehicle's devices) acts on for a while.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RigDevice {
    /// The flight controller's serial line.
    Fc,
    /// Motive's stream.
    Mocap,
    /// The Rokubi on its EtherCAT segment.
    Ft,
}

impl RigDevice {
    pub const fn name(self) -> &'static str {
        match self {
            RigDevice::Fc => "fc",
            RigDevice::Mocap => "mocap",
            RigDevice::Ft => "ft",
        }
    }
}

/// What the rig does to the device.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RigAction {
    /// Unplugged: the flight controller's end of the pseudo-terminal closes (the set's ends
    /// hang up, the tty's name goes; a new one is linked at the same path when it returns);
    /// Motive streams no frames (its server still answers); the Rokubi answers no frame (a
    /// pulled cable).
    Unplug,
    /// Line noise (the flight controller only): bytes that are not frames between its frames,
    /// as a wrong baud rate or a bad cable gives.
    Noise,
}

/// `unplug:DEVICE@Ts+Dms` or `noise:fc@Ts+Dms` (`omav up --fault`): the rig acts on DEVICE
/// (fc, mocap, ft) T seconds into the run (its clock), for D milliseconds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigFault {
    pub action: RigAction,
    pub device: RigDevice,
    pub at_s: f64,
    pub for_s: f64,
}

impl RigFault {
    /// Parses `unplug:DEVICE@Ts+Dms` or `noise:fc@Ts+Dms`; None if `spec` is another kind of
    /// fault (the supervisor's).
    pub fn parse(spec: &str) -> Option<Result<Self, String>> {
        let (action, rest) = match spec.split_once(':')? {
            ("unplug", rest) => (RigAction::Unplug, rest),
            ("noise", rest) => (RigAction::Noise, rest),
            _ => return None,
        };
        let bad = || format!("--fault `{spec}`: expected unplug:DEVICE@SECONDSs+MILLISECONDSms (DEVICE: fc, mocap, ft) or noise:fc@SECONDSs+MILLISECONDSms, e.g. unplug:fc@5s+500ms");
        Some((|| {
            let (device, when) = rest.split_once('@').ok_or_else(bad)?;
            let device = match device {
                "fc" => RigDevice::Fc,
                "mocap" => RigDevice::Mocap,
                "ft" => RigDevice::Ft,
                _ => return Err(bad()),
            };
            if action == RigAction::Noise && device != RigDevice::Fc {
                return Err(bad());
            }
            let (at, dur) = when.split_once('+').ok_or_else(bad)?;
            let at_s: f64 = at.strip_suffix('s').unwrap_or(at).parse().map_err(|_| bad())?;
            let ms: f64 = dur.strip_suffix("ms").ok_or_else(bad)?.parse().map_err(|_| bad())?;
            if !(at_s.is_finite() && at_s >= 0.0 && ms.is_finite() && ms > 0.0 && ms <= 60_000.0) {
                return Err(bad());
            }
            Ok(RigFault { action, device, at_s, for_s: ms * 1e-3 })
        })())
    }

    /// As `omav up --fault` and `omav service plant --rig-fault` take it.
    pub fn to_arg(&self) -> String {
        let a = match self.action {
            RigAction::Unplug => "unplug",
            RigAction::Noise => "noise",
        };
        format!("{a}:{}@{}s+{}ms", self.device.name(), self.at_s, self.for_s * 1e3)
    }
}

/// What Linux takes as an interface name (IFNAMSIZ: 15 characters and the NUL).
fn check_interface_name(iface: &str) -> Result<(), String> {
    if iface.is_empty() || iface.len() > 15 || iface.contains(['/', ' ', ':', '?', '&', '=']) {
        return Err(format!("`{iface}` is not a network interface name (1-15 characters, no '/', ':' or space)"));
    }
    Ok(())
}

/// An interface is up when the kernel says IFF_UP in its flags (`/sys/class/net/IF/flags`).
pub fn interface_up(interface: &str) -> Result<(), DeviceCheckError> {
    let err = |why: String| DeviceCheckError::Interface { interface: interface.to_string(), why };
    let flags = std::fs::read_to_string(Path::new("/sys/class/net").join(interface).join("flags")).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            err("no such interface".into())
        } else {
            err(e.to_string())
        }
    })?;
    let flags = u32::from_str_radix(flags.trim().trim_start_matches("0x"), 16).map_err(|e| err(format!("flags `{}`: {e}", flags.trim())))?;
    // IFF_UP (linux/if.h).
    if flags & 0x1 == 0 {
        return Err(err("down (`ip link set dev IFACE up`)".into()));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_strings_parse_or_say_what_is_wrong() {
        assert_eq!(DeviceSpec::parse("mavlink:serial:/dev/ttyACM0:921600").unwrap(), DeviceSpec::MavlinkSerial { path: "/dev/ttyACM0".into(), baud: 921_600 });
        assert_eq!(DeviceSpec::parse("mavlink:serial:fc.tty:57600").unwrap(), DeviceSpec::MavlinkSerial { path: "fc.tty".into(), baud: 57_600 });
        assert_eq!(DeviceSpec::parse("mavlink:udp:127.0.0.1:14540").unwrap(), DeviceSpec::MavlinkUdp { addr: "127.0.0.1:14540".parse().unwrap() });
        let d = "dynamixel:serial:/dev/ttyUSB0:1000000";
        assert_eq!(DeviceSpec::parse(d).unwrap(), DeviceSpec::DynamixelSerial { path: "/dev/ttyUSB0".into(), baud: 1_000_000 });
        assert_eq!(DeviceSpec::parse(d).unwrap().to_string(), d);
        assert_eq!(DeviceSpec::parse("rokubi-ethercat:enp2s0").unwrap(), DeviceSpec::RokubiEthercat { interface: "enp2s0".into() });
        assert_eq!(DeviceSpec::parse("natnet:192.168.1.2:1510").unwrap(), DeviceSpec::NatNet { server: "192.168.1.2:1510".parse().unwrap(), multicast: None });
        let m = "natnet:192.168.1.2:1510?multicast=239.255.42.99:1511&interface=enp3s0";
        assert_eq!(
            DeviceSpec::parse(m).unwrap(),
            DeviceSpec::NatNet { server: "192.168.1.2:1510".parse().unwrap(), multicast: Some(Multicast { group: "239.255.42.99".parse().unwrap(), port: 1511, interface: "enp3s0".into() }) }
        );
        assert_eq!(DeviceSpec::parse(m).unwrap().to_string(), m, "printed as written");
        for (s, what) in [
            ("mavlink:/dev/ttyACM0:921600", "no such device kind"),
            ("mavlink:serial:/dev/ttyACM0", "PATH:BAUD expected"),
            ("mavlink:serial:/dev/ttyACM0:fast", "is not a number"),
            ("mavlink:serial:/dev/ttyACM0:300", "outside"),
            ("mavlink:serial::921600", "no tty path"),
            ("dynamixel:serial:/dev/ttyUSB0", "PATH:BAUD expected after dynamixel:serial:"),
            ("dynamixel:serial:/dev/ttyUSB0:20000000", "outside"),
            ("mavlink:udp:127.0.0.1", "is not HOST:PORT"),
            ("mavlink:udp:127.0.0.1:0", "port 0"),
            ("rokubi-ethercat:", "not a network interface"),
            ("rokubi-ethercat:a-very-long-interface-name", "not a network interface"),
            ("natnet:192.168.1.2", "is not HOST:PORT"),
            ("natnet:192.168.1.2:1510?multicast=239.255.42.99:1511", "needs interface="),
            ("natnet:192.168.1.2:1510?multicast=192.168.1.9:1511&interface=eth0", "not a multicast group"),
            ("natnet:192.168.1.2:1510?multicast=239.255.42.99&interface=eth0", "is not GROUP:PORT"),
            ("natnet:192.168.1.2:1510?unicast=1", "are the options"),
            ("natnet:192.168.1.2:1510?interface=eth0", "without multicast"),
            ("motive:192.168.1.2:1510", "no such device kind"),
        ] {
            let e = DeviceSpec::parse(s).unwrap_err().to_string();
            assert!(e.contains(what) && e.contains(s), "{s}: {e}");
        }
    }

    #[test]
    fn rig_faults_parse_or_say_what_is_expected() {
        assert_eq!(RigFault::parse("kill:ekf@5s"), None, "another kind of fault");
        let u = RigFault::parse("unplug:fc@5s+500ms").unwrap().unwrap();
        assert_eq!(u, RigFault { action: RigAction::Unplug, device: RigDevice::Fc, at_s: 5.0, for_s: 0.5 });
        assert_eq!(RigFault::parse(&u.to_arg()).unwrap().unwrap(), u, "round trip");
        assert_eq!(RigFault::parse("unplug:mocap@2.5s+100ms").unwrap().unwrap().device, RigDevice::Mocap);
        assert_eq!(RigFault::parse("unplug:ft@1s+100ms").unwrap().unwrap().device, RigDevice::Ft);
        let n = RigFault::parse("noise:fc@1s+100ms").unwrap().unwrap();
        assert_eq!((n.action, RigFault::parse(&n.to_arg()).unwrap().unwrap()), (RigAction::Noise, n));
        for bad in ["unplug:gps@5s+500ms", "noise:mocap@5s+500ms", "unplug:fc@5s", "unplug:fc@-1s+5ms", "unplug:fc@5s+0ms", "unplug:fc5s+5ms"] {
            assert!(RigFault::parse(bad).unwrap().unwrap_err().contains("DEVICE: fc, mocap, ft"), "{bad}");
        }
    }

    #[test]
    fn the_machine_is_checked_for_the_device() {
        let check = |s: &str| DeviceSpec::parse(s).unwrap().check();
        assert!(check("mavlink:serial:/dev/null:115200").is_ok(), "/dev/null is a character device");
        let e = check("mavlink:serial:/dev/omav-no-tty:115200").unwrap_err().to_string();
        assert!(e.contains("/dev/omav-no-tty"), "{e}");
        let e = check("mavlink:serial:/etc/hostname:115200").unwrap_err().to_string();
        assert!(e.contains("not a character device"), "{e}");
        assert!(check("mavlink:serial:fc.tty:115200").is_ok(), "a run-directory tty is the rig's, made at run time");
        assert!(check("rokubi-ethercat:lo").is_ok(), "the loopback is up");
        let e = check("rokubi-ethercat:omavnone0").unwrap_err().to_string();
        assert!(e.contains("no such interface"), "{e}");
    }
}
