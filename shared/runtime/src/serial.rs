//! A serial line a WaitSet can wait on: a tty (the flight controller's USB CDC-ACM port or a
//! UART) in raw mode, 8N1, at the manifest's baud rate, never blocking a flight loop; and the
//! other end of one, a pseudo-terminal's master, where an emulated device (the
//! hardware-in-the-loop rig's flight controller) sits. Through `rustix`'s termios and pty
//! calls; no `unsafe` here.
//!
//! A hang-up (the device unplugged, the rig's end closed) reads as [`LineRead::HungUp`]:
//! the caller closes the link and opens it again later (a hung-up tty stays readable for
//! ever, so keeping it in a WaitSet would spin).

use iceoryx2_bb_posix::file_descriptor::FileDescriptor;
use rustix::termios::{self, ControlModes, OptionalActions, QueueSelector, SpecialCodeIndex};
use std::os::fd::{AsRawFd, OwnedFd};
use std::path::{Path, PathBuf};

/// Which directions of the line this process uses: one process reads a line and one writes
/// it, so neither steals the other's bytes nor interleaves its frames with the other's.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LineAccess {
    Read,
    Write,
    ReadWrite,
}

/// What a read from the line gave.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LineRead {
    /// This many bytes.
    Bytes(usize),
    /// Nothing waiting.
    Empty,
    /// The other end is gone: the device unplugged or closed, the pseudo-terminal's other
    /// side closed.
    HungUp,
}

/// A non-blocking serial line (see the module's text).
#[derive(Debug)]
pub struct SerialLink {
    // A non-owning view of the descriptor, for a WaitSet (declared first: dropped before the
    // descriptor it names is closed).
    view: FileDescriptor,
    fd: OwnedFd,
    /// A pseudo-terminal master keeps its slave open (raw, so nothing is echoed back before
    /// the far end opens it), so the far end's closing and reopening never hangs it up.
    _slave: Option<OwnedFd>,
    pub path: PathBuf,
    pub baud: u32,
    pub access: LineAccess,
}

/// Why a line cannot be opened: each names the path.
#[derive(Debug, thiserror::Error)]
pub enum SerialOpenError {
    #[error("{path}: {source}")]
    Open { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a terminal (a serial device or a pseudo-terminal is expected)")]
    NotATerminal { path: PathBuf },
    #[error("{path}: cannot set raw 8N1 at {baud} baud: {source}")]
    Termios { path: PathBuf, baud: u32, source: std::io::Error },
    #[error("cannot open a pseudo-terminal: {0}")]
    Pty(std::io::Error),
}

impl SerialLink {
    /// Opens a tty as the stack's end of a line: raw, 8 data bits, no parity, one stop bit,
    /// no flow control, the modem lines ignored (CLOCAL), at `baud`; what waited in its
    /// input queue from before is dropped.
    pub fn open(path: &Path, baud: u32, access: LineAccess) -> Result<Self, SerialOpenError> {
        use rustix::fs::{Mode, OFlags};
        let mode = match access {
            LineAccess::Read => OFlags::RDONLY,
            LineAccess::Write => OFlags::WRONLY,
            LineAccess::ReadWrite => OFlags::RDWR,
        };
        // NOCTTY: the line never becomes this process's controlling terminal (a hang-up
        // would send it SIGHUP).
        let fd = rustix::fs::open(path, mode | OFlags::NOCTTY | OFlags::NONBLOCK | OFlags::CLOEXEC, Mode::empty()).map_err(|e| SerialOpenError::Open { path: path.to_path_buf(), source: e.into() })?;
        if !termios::isatty(&fd) {
            return Err(SerialOpenError::NotATerminal { path: path.to_path_buf() });
        }
        set_raw(&fd, Some(baud)).map_err(|source| SerialOpenError::Termios { path: path.to_path_buf(), baud, source })?;
        if access != LineAccess::Write {
            let _ = termios::tcflush(&fd, QueueSelector::IFlush);
        }
        let view = FileDescriptor::non_owning_new(fd.as_raw_fd()).ok_or_else(|| SerialOpenError::Open { path: path.to_path_buf(), source: std::io::Error::other("the descriptor is not valid") })?;
        Ok(Self { view, fd, _slave: None, path: path.to_path_buf(), baud, access })
    }

    /// A new pseudo-terminal pair: the master, as the emulated device's end of the line, and
    /// the path of the slave (`/dev/pts/N`), the tty the stack opens. The slave is set raw
    /// here and kept open by the master.
    pub fn pty() -> Result<(Self, PathBuf), SerialOpenError> {
        use rustix::pty::OpenptFlags;
        let pty = |e: rustix::io::Errno| SerialOpenError::Pty(e.into());
        let master = rustix::pty::openpt(OpenptFlags::RDWR | OpenptFlags::NOCTTY | OpenptFlags::CLOEXEC).map_err(pty)?;
        rustix::pty::grantpt(&master).map_err(pty)?;
        rustix::pty::unlockpt(&master).map_err(pty)?;
        let name = rustix::pty::ptsname(&master, Vec::with_capacity(32)).map_err(pty)?;
        let slave_path = PathBuf::from(std::ffi::OsStr::new(std::str::from_utf8(name.as_bytes()).map_err(|_| SerialOpenError::Pty(std::io::Error::other("a pty name that is not UTF-8")))?));
        let slave = rustix::fs::open(&slave_path, rustix::fs::OFlags::RDWR | rustix::fs::OFlags::NOCTTY | rustix::fs::OFlags::CLOEXEC, rustix::fs::Mode::empty()).map_err(pty)?;
        set_raw(&slave, None).map_err(SerialOpenError::Pty)?;
        rustix::fs::fcntl_setfl(&master, rustix::fs::OFlags::NONBLOCK).map_err(pty)?;
        let view = FileDescriptor::non_owning_new(master.as_raw_fd()).ok_or_else(|| SerialOpenError::Pty(std::io::Error::other("the descriptor is not valid")))?;
        Ok((Self { view, fd: master, _slave: Some(slave), path: PathBuf::from("/dev/ptmx"), baud: 0, access: LineAccess::ReadWrite }, slave_path))
    }

    /// What waits on the line, up to `buf`'s length.
    pub fn read(&self, buf: &mut [u8]) -> std::io::Result<LineRead> {
        use rustix::io::Errno;
        let want = buf.len();
        match rustix::io::read(&self.fd, buf) {
            Ok(0) if want > 0 => Ok(LineRead::HungUp),
            Ok(n) => Ok(LineRead::Bytes(n)),
            Err(Errno::AGAIN | Errno::INTR) => Ok(LineRead::Empty),
            // A tty whose device is gone, a pty whose other side closed.
            Err(Errno::IO | Errno::NXIO | Errno::NODEV) => Ok(LineRead::HungUp),
            Err(e) => Err(e.into()),
        }
    }

    /// Writes `bytes` without blocking; how many went (fewer when the line's output queue is
    /// full: the rest is the caller's to count as lost). Err(HungUp) as for a read.
    pub fn write(&self, bytes: &[u8]) -> Result<usize, LineWriteError> {
        use rustix::io::Errno;
        match rustix::io::write(&self.fd, bytes) {
            Ok(n) => Ok(n),
            Err(Errno::AGAIN | Errno::INTR) => Ok(0),
            Err(Errno::IO | Errno::NXIO | Errno::NODEV | Errno::PIPE) => Err(LineWriteError::HungUp),
            Err(e) => Err(LineWriteError::Io(e.into())),
        }
    }
}

/// Why a write did not reach the line.
#[derive(Debug, thiserror::Error)]
pub enum LineWriteError {
    /// The other end is gone (see [`LineRead::HungUp`]).
    #[error("the line hung up")]
    HungUp,
    #[error(transparent)]
    Io(std::io::Error),
}

/// Raw 8N1, no flow control, modem lines ignored, at `baud` if given. VMIN 1, VTIME 0: with
/// the descriptor non-blocking a read returns what is there or EAGAIN, and 0 only at a
/// hang-up (VMIN 0 would return 0 for "nothing yet" too, and a hang-up could not be told).
fn set_raw(fd: &OwnedFd, baud: Option<u32>) -> std::io::Result<()> {
    let mut t = termios::tcgetattr(fd)?;
    t.make_raw();
    t.control_modes &= !(ControlModes::CSIZE | ControlModes::PARENB | ControlModes::CSTOPB | ControlModes::CRTSCTS);
    t.control_modes |= ControlModes::CS8 | ControlModes::CREAD | ControlModes::CLOCAL;
    t.special_codes[SpecialCodeIndex::VMIN] = 1;
    t.special_codes[SpecialCodeIndex::VTIME] = 0;
    if let Some(b) = baud {
        t.set_speed(b)?;
    }
    termios::tcsetattr(fd, OptionalActions::Now, &t)?;
    // tcsetattr succeeds if any one change took: read back what the line has.
    let got = termios::tcgetattr(fd)?;
    if let Some(b) = baud {
        if got.output_speed() != b {
            return Err(std::io::Error::new(std::io::ErrorKind::InvalidInput, format!("the line runs at {} baud, not {b}", got.output_speed())));
        }
    }
    if !got.control_modes.contains(ControlModes::CS8) || got.control_modes.intersects(ControlModes::PARENB | ControlModes::CSTOPB) {
        return Err(std::io::Error::new(std::io::ErrorKind::InvalidInput, "the line refused 8N1"));
    }
    Ok(())
}

impl iceoryx2_bb_posix::file_descriptor::FileDescriptorBased for SerialLink {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.view
    }
}
impl iceoryx2_bb_posix::file_descriptor_set::SynchronousMultiplexing for SerialLink {}

#[cfg(test)]
mod tests {
    use super::*;

    fn read_until(l: &SerialLink, want: usize) -> Vec<u8> {
        let mut got = Vec::new();
        let mut buf = [0u8; 256];
        let t0 = std::time::Instant::now();
        while got.len() < want && t0.elapsed() < std::time::Duration::from_secs(5) {
            match l.read(&mut buf).unwrap() {
                LineRead::Bytes(n) => got.extend_from_slice(&buf[..n]),
                LineRead::Empty => std::thread::yield_now(),
                LineRead::HungUp => panic!("hung up"),
            }
        }
        got
    }

    #[test]
    fn bytes_cross_a_pty_pair_unchanged_both_ways_and_a_closed_master_is_a_hang_up() {
        let (master, slave_path) = SerialLink::pty().unwrap();
        let reader = SerialLink::open(&slave_path, 921_600, LineAccess::Read).unwrap();
        let writer = SerialLink::open(&slave_path, 921_600, LineAccess::Write).unwrap();
        // Every byte value, the ones a cooked tty would eat or translate among them (CR, LF,
        // ^C, ^D, ^S, DEL).
        let all: Vec<u8> = (0..=255u8).collect();
        assert_eq!(master.write(&all).unwrap(), 256);
        assert_eq!(read_until(&reader, 256), all);
        assert_eq!(writer.write(&all).unwrap(), 256);
        assert_eq!(read_until(&master, 256), all, "nothing echoed, nothing translated");
        let mut buf = [0u8; 16];
        assert_eq!(reader.read(&mut buf).unwrap(), LineRead::Empty);
        drop(master);
        assert_eq!(reader.read(&mut buf).unwrap(), LineRead::HungUp);
        assert!(matches!(writer.write(&all), Err(LineWriteError::HungUp)));
    }

    #[test]
    fn what_is_not_a_terminal_is_refused_with_its_path() {
        let e = SerialLink::open(Path::new("/dev/null"), 115_200, LineAccess::Read).unwrap_err();
        assert!(matches!(e, SerialOpenError::NotATerminal { .. }) && e.to_string().contains("/dev/null"), "{e}");
        let e = SerialLink::open(Path::new("/dev/omav-no-such-tty"), 115_200, LineAccess::Read).unwrap_err();
        assert!(matches!(e, SerialOpenError::Open { .. }) && e.to_string().contains("omav-no-such-tty"), "{e}");
    }
}
