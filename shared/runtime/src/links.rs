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
    fn the_loopback_has_an_index() {
        assert!(interface_index("lo").unwrap() > 0);
    }
}
