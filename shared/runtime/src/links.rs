//! Network links a WaitSet can wait on: a non-blocking UDP socket (MAVLink, NatNet) and a raw
//! Ethernet socket (EtherCAT). Each hands iceoryx2 a non-owning view of its descriptor, so a
//! service loop wakes on a frame as on a published sample. The raw socket goes through
//! `rustix`; what rustix does not wrap (the AF_PACKET address, PACKET_IGNORE_OUTGOING) is the
//! only `unsafe` here.

use iceoryx2_bb_posix::file_descriptor::FileDescriptor;
use std::os::fd::{AsRawFd, OwnedFd};

/// A non-blocking UDP socket a WaitSet can wait on: the link of a wire protocol (MAVLink,
/// NatNet). Receiving never blocks a flight loop: `try_recv` returns None when nothing waits.
#[derive(Debug)]
pub struct UdpLink {
    sock: std::net::UdpSocket,
    // A non-owning view of the socket's descriptor, for the WaitSet (the socket closes it).
    fd: FileDescriptor,
}

impl UdpLink {
    pub fn bind(addr: std::net::SocketAddr) -> std::io::Result<Self> {
        let sock = std::net::UdpSocket::bind(addr)?;
        sock.set_nonblocking(true)?;
        let fd = FileDescriptor::non_owning_new(sock.as_raw_fd()).ok_or_else(|| std::io::Error::other("the socket's descriptor is not valid"))?;
        Ok(Self { sock, fd })
    }

    /// A socket that receives a multicast group's datagrams to `port`, joined on one network
    /// interface (the mocap network's NIC: a group joined on the wrong one is silent).
    /// Bound to the group's own address with SO_REUSEADDR, as NatNet clients bind: several
    /// clients on one machine each get every frame, and nothing sent to this machine's
    /// unicast addresses at that port arrives here.
    pub fn multicast_receiver(group: std::net::Ipv4Addr, port: u16, interface: &str) -> std::io::Result<Self> {
        use rustix::net::{sockopt, AddressFamily, SocketType};
        if !group.is_multicast() {
            return Err(std::io::Error::new(std::io::ErrorKind::InvalidInput, format!("{group} is not a multicast group")));
        }
        let ifindex = interface_index(interface)?;
        let fd = rustix::net::socket(AddressFamily::INET, SocketType::DGRAM, None)?;
        sockopt::set_socket_reuseaddr(&fd, true)?;
        rustix::net::bind(&fd, &std::net::SocketAddrV4::new(group, port))?;
        sockopt::set_ip_add_membership_with_ifindex(&fd, &group, &std::net::Ipv4Addr::UNSPECIFIED, ifindex)
            .map_err(|e| std::io::Error::new(std::io::Error::from(e).kind(), format!("joining {group} on {interface}: {e}")))?;
        let sock = std::net::UdpSocket::from(fd);
        sock.set_nonblocking(true)?;
        let fd = FileDescriptor::non_owning_new(sock.as_raw_fd()).ok_or_else(|| std::io::Error::other("the socket's descriptor is not valid"))?;
        Ok(Self { sock, fd })
    }

    /// Sends this socket's multicast datagrams out of one interface, one hop (TTL 1: the
    /// mocap network), and to this machine's own members too (a server and its clients on
    /// one host, as in simulation).
    pub fn multicast_from(&self, interface: &str) -> std::io::Result<()> {
        use rustix::net::sockopt;
        let ifindex = interface_index(interface)?;
        sockopt::set_ip_multicast_if_with_ifindex(&self.sock, &std::net::Ipv4Addr::UNSPECIFIED, &std::net::Ipv4Addr::UNSPECIFIED, ifindex)?;
        sockopt::set_ip_multicast_ttl(&self.sock, 1)?;
        sockopt::set_ip_multicast_loop(&self.sock, true)?;
        Ok(())
    }

    pub fn local_addr(&self) -> std::io::Result<std::net::SocketAddr> {
        self.sock.local_addr()
    }

    pub fn send_to(&self, buf: &[u8], to: std::net::SocketAddr) -> std::io::Result<usize> {
        self.sock.send_to(buf, to)
    }

    /// The next datagram, if one is waiting.
    pub fn try_recv(&self, buf: &mut [u8]) -> std::io::Result<Option<(usize, std::net::SocketAddr)>> {
        match self.sock.recv_from(buf) {
            Ok(r) => Ok(Some(r)),
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => Ok(None),
            Err(e) => Err(e),
        }
    }
}

impl iceoryx2_bb_posix::file_descriptor::FileDescriptorBased for UdpLink {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.fd
    }
}
impl iceoryx2_bb_posix::file_descriptor_set::SynchronousMultiplexing for UdpLink {}

/// A raw Ethernet socket (AF_PACKET) bound to one interface and one EtherType: what an
/// EtherCAT SubDevice (or MainDevice) puts on a NIC or a veth. Needs CAP_NET_RAW. Its own
/// outgoing frames are not looped back to it (PACKET_IGNORE_OUTGOING).
#[derive(Debug)]
pub struct RawLink {
    // A non-owning view of the descriptor, for a WaitSet (declared first: dropped before the
    // descriptor it names is closed).
    view: FileDescriptor,
    fd: OwnedFd,
    pub ifindex: u32,
}

/// An AF_PACKET address (`sockaddr_ll`) for rustix's `bind`, which has no type of its own for
/// it.
struct PacketAddr(libc::sockaddr_ll);

// SAFETY: `with_sockaddr` hands `f` a pointer to a complete, initialised `sockaddr_ll` that
// `self` owns for the whole call, with that struct's exact size: the kernel reads no more.
unsafe impl rustix::net::addr::SocketAddrArg for PacketAddr {
    unsafe fn with_sockaddr<R>(&self, f: impl FnOnce(*const rustix::net::addr::SocketAddrOpaque, rustix::net::addr::SocketAddrLen) -> R) -> R {
        f((&self.0 as *const libc::sockaddr_ll).cast(), core::mem::size_of::<libc::sockaddr_ll>() as rustix::net::addr::SocketAddrLen)
    }
}

impl std::os::fd::AsFd for RawLink {
    fn as_fd(&self) -> std::os::fd::BorrowedFd<'_> {
        self.fd.as_fd()
    }
}

/// How long [`RawLink::recv`] blocks: a caller's loop looks at its clock this often.
const RAW_RECV_TIMEOUT: core::time::Duration = core::time::Duration::from_millis(100);

impl RawLink {
    pub fn open(interface: &str, ethertype: u16) -> std::io::Result<Self> {
        use rustix::net::{AddressFamily, Protocol, SocketType};
        let ifindex = interface_index(interface)?;
        // AF_PACKET takes the EtherType in network byte order as its protocol.
        let proto = ethertype.to_be();
        let protocol = core::num::NonZeroU32::new(u32::from(proto)).map(Protocol::from_raw).ok_or_else(|| std::io::Error::new(std::io::ErrorKind::InvalidInput, "EtherType 0 receives nothing"))?;
        let fd = rustix::net::socket(AddressFamily::PACKET, SocketType::RAW, Some(protocol))?;
        let view = FileDescriptor::non_owning_new(fd.as_raw_fd()).ok_or_else(|| std::io::Error::other("the socket's descriptor is not valid"))?;
        let sa = libc::sockaddr_ll { sll_family: libc::AF_PACKET as u16, sll_protocol: proto, sll_ifindex: ifindex as i32, sll_hatype: 0, sll_pkttype: 0, sll_halen: 0, sll_addr: [0; 8] };
        rustix::net::bind(&fd, &PacketAddr(sa))?;
        let one: libc::c_int = 1;
        // SAFETY: an int option read from `one`, which lives for the call, with its exact size;
        // `fd` is our open socket.
        let r =
            unsafe { libc::setsockopt(fd.as_raw_fd(), libc::SOL_PACKET, libc::PACKET_IGNORE_OUTGOING, (&one as *const libc::c_int).cast(), core::mem::size_of::<libc::c_int>() as libc::socklen_t) };
        if r != 0 {
            let e = std::io::Error::last_os_error();
            return Err(std::io::Error::new(e.kind(), format!("PACKET_IGNORE_OUTGOING (Linux 4.20+): {e}")));
        }
        rustix::net::sockopt::set_socket_timeout(&fd, rustix::net::sockopt::Timeout::Recv, Some(RAW_RECV_TIMEOUT))
            .map_err(|e| std::io::Error::new(std::io::Error::from(e).kind(), format!("SO_RCVTIMEO: {e}")))?;
        Ok(Self { view, fd, ifindex })
    }

    /// Blocks until a frame arrives; Ok(0) after the 100 ms timeout or a signal.
    pub fn recv(&self, buf: &mut [u8]) -> std::io::Result<usize> {
        match rustix::net::recv(&self.fd, buf, rustix::net::RecvFlags::empty()) {
            Ok((n, _)) => Ok(n),
            Err(e) => {
                let e = std::io::Error::from(e);
                if matches!(e.kind(), std::io::ErrorKind::Interrupted | std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) {
                    Ok(0)
                } else {
                    Err(e)
                }
            }
        }
    }

    /// The next frame if one is waiting (never blocks: for a WaitSet's loop).
    pub fn try_recv(&self, buf: &mut [u8]) -> std::io::Result<Option<usize>> {
        match rustix::net::recv(&self.fd, buf, rustix::net::RecvFlags::DONTWAIT) {
            Ok((n, _)) => Ok(Some(n)),
            Err(e) => {
                let e = std::io::Error::from(e);
                if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::Interrupted) {
                    Ok(None)
                } else {
                    Err(e)
                }
            }
        }
    }

    pub fn send(&self, frame: &[u8]) -> std::io::Result<usize> {
        Ok(rustix::net::send(&self.fd, frame, rustix::net::SendFlags::empty())?)
    }
}

/// The index of a network interface. Looked up through an unprivileged datagram socket (the
/// SIOCGIFINDEX ioctl needs one), so a wrong name is reported as such even without
/// CAP_NET_RAW.
fn interface_index(interface: &str) -> std::io::Result<u32> {
    let probe = rustix::net::socket(rustix::net::AddressFamily::INET, rustix::net::SocketType::DGRAM, None)?;
    match rustix::net::netdevice::name_to_index(&probe, interface) {
        Ok(i) => Ok(i),
        Err(rustix::io::Errno::NODEV) | Err(rustix::io::Errno::INVAL) => Err(std::io::Error::new(std::io::ErrorKind::NotFound, format!("no network interface `{interface}`"))),
        Err(e) => Err(std::io::Error::new(std::io::Error::from(e).kind(), format!("network interface `{interface}`: {e}"))),
    }
}

impl iceoryx2_bb_posix::file_descriptor::FileDescriptorBased for RawLink {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.view
    }
}
impl iceoryx2_bb_posix::file_descriptor_set::SynchronousMultiplexing for RawLink {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_interface_is_not_found() {
        let e = RawLink::open("omav-no-such0", 0x88a4).unwrap_err();
        assert_eq!(e.kind(), std::io::ErrorKind::NotFound, "{e}");
    }

    #[test]
    fn a_multicast_group_joined_on_the_loopback_gets_the_datagrams_sent_to_it() {
        let group: std::net::Ipv4Addr = "239.255.42.99".parse().unwrap();
        let tx = UdpLink::bind("127.0.0.1:0".parse().unwrap()).unwrap();
        tx.multicast_from("lo").unwrap();
        // The sender's own port, as the group's port: unique to this test run.
        let port = tx.local_addr().unwrap().port();
        let a = UdpLink::multicast_receiver(group, port, "lo").unwrap();
        let b = UdpLink::multicast_receiver(group, port, "lo").unwrap();
        tx.send_to(b"frame", std::net::SocketAddr::from((group, port))).unwrap();
        let mut buf = [0u8; 16];
        for r in [&a, &b] {
            let t0 = std::time::Instant::now();
            let got = loop {
                if let Some(x) = r.try_recv(&mut buf).unwrap() {
                    break x;
                }
                assert!(t0.elapsed() < std::time::Duration::from_secs(5), "no multicast datagram");
                std::thread::yield_now();
            };
            assert_eq!((&buf[..got.0], got.1), (&b"frame"[..], tx.local_addr().unwrap()), "both members get it, from the sender's address");
        }
        assert!(UdpLink::multicast_receiver("192.168.1.1".parse().unwrap(), port, "lo").is_err(), "not a group");
        assert_eq!(UdpLink::multicast_receiver(group, port, "omav-none0").unwrap_err().kind(), std::io::ErrorKind::NotFound);
    }

    #[test]
    fn the_loopback_has_an_index() {
        assert!(interface_index("lo").unwrap() > 0);
    }
}
