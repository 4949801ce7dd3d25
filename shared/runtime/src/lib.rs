//! The process set's transport: typed publishers and subscribers over iceoryx2 shared memory
//! (ipc services), one service per topic of `omav_messages::topics`, every QoS number explicit.
//!
//! A publisher stamps `seq` and `publish_ns` (CLOCK_MONOTONIC) on each message; a subscriber
//! validates every message it receives and counts, never returns, what fails. Nothing here
//! allocates after the ports are built.

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use omav_messages::topics::Topic;
use omav_messages::Message;

/// Quality of service of one topic's service. Every number is given; none is left to
/// iceoryx2's defaults (which allow 2 publishers and 8 subscribers).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Samples a late-joining subscriber receives on connect.
    pub history_size: usize,
    /// Samples a subscriber can hold before the oldest is overwritten (safe overflow).
    pub subscriber_buffer: usize,
    pub max_publishers: usize,
    /// The consumer, the recorder, the latency tool and a spare.
    pub max_subscribers: usize,
    pub max_nodes: usize,
    /// Overwrite the oldest sample of a full subscriber rather than block the publisher: a
    /// flight loop never waits on a slow reader.
    pub safe_overflow: bool,
}

/// The QoS every topic uses unless the manifest says otherwise.
pub const DEFAULT_QOS: Qos = Qos { history_size: 1, subscriber_buffer: 16, max_publishers: 1, max_subscribers: 4, max_nodes: 8, safe_overflow: true };

/// Limits of a process's wake-up event: every process that feeds it holds a notifier.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WakeQos {
    pub max_notifiers: usize,
    pub max_listeners: usize,
    pub max_nodes: usize,
}

/// The wake-up events' limits: the stack has at most 16 processes, and a process holds one
/// notifier per topic it publishes to a consumer (the recorder has 17). Two listeners: a restarted
/// process may open its event before the dead one's port is cleaned.
pub const WAKE_QOS: WakeQos = WakeQos { max_notifiers: 32, max_listeners: 2, max_nodes: 16 };

/// Limits of the health events (a process's heartbeat, a topic's "published" event): the
/// publisher (and its restarted successor), and the supervisor (and one adopting it).
pub const HEALTH_QOS: WakeQos = WakeQos { max_notifiers: 2, max_listeners: 2, max_nodes: 4 };

/// A process's loop notifies its heartbeat at most this often: the supervisor finds a stall
/// when a heartbeat is missing past its stall deadline.
pub const HEARTBEAT_PERIOD_NS: u64 = 10_000_000;

/// Prefix of every service name, so the stack's services never collide with another
/// application's on the same machine.
pub const SERVICE_PREFIX: &str = "omav";

/// Why a port could not be built or used.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RuntimeError {
    /// The node could not be created (the string is iceoryx2's reason).
    Node(String),
    /// The topic's service could not be opened or created, e.g. its QoS or payload type
    /// differs from an existing one's.
    Service { topic: &'static str, reason: String },
    /// The port could not be created (e.g. more publishers than `max_publishers`).
    Port { topic: &'static str, reason: String },
    /// Sending or receiving failed.
    Io { topic: &'static str, reason: String },
}

impl std::fmt::Display for RuntimeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RuntimeError::Node(r) => write!(f, "iceoryx2 node: {r}"),
            RuntimeError::Service { topic, reason } => write!(f, "service {topic}: {reason}"),
            RuntimeError::Port { topic, reason } => write!(f, "port on {topic}: {reason}"),
            RuntimeError::Io { topic, reason } => write!(f, "{topic}: {reason}"),
        }
    }
}

impl std::error::Error for RuntimeError {}

/// iceoryx2 logs warnings only (its "no config file, defaults used" notice is expected: every
/// limit is set in code).
pub fn quiet_logs() {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
}

/// CLOCK_MONOTONIC in nanoseconds: the stack's wall clock for `publish_ns` and latency.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc_timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes one timespec to the pointer we own.
    unsafe { clock_gettime(CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

#[repr(C)]
struct libc_timespec {
    tv_sec: i64,
    tv_nsec: i64,
}
const CLOCK_MONOTONIC: i32 = 1;
extern "C" {
    fn clock_gettime(clk: i32, ts: *mut libc_timespec) -> i32;
}

extern "C" {
    fn sched_setaffinity(pid: i32, cpusetsize: usize, mask: *const u64) -> i32;
    fn sched_setscheduler(pid: i32, policy: i32, param: *const i32) -> i32;
    fn mlockall(flags: i32) -> i32;
    fn kill(pid: i32, sig: i32) -> i32;
    fn setpriority(which: i32, who: u32, prio: i32) -> i32;
    fn __errno_location() -> *mut i32;
}
const SCHED_FIFO: i32 = 1;
const MCL_CURRENT: i32 = 1;
const MCL_FUTURE: i32 = 2;
/// SIGTERM, for the supervisor's stop.
pub const SIGTERM: i32 = 15;
/// SIGINT, what a terminal's Ctrl-C sends to its foreground process group.
pub const SIGINT: i32 = 2;
/// SIGKILL, for a child that ignores SIGTERM past its grace time.
pub const SIGKILL: i32 = 9;
/// SIGSTOP and SIGCONT, for stall faults.
pub const SIGSTOP: i32 = 19;
pub const SIGCONT: i32 = 18;

fn errno() -> i32 {
    // SAFETY: glibc's thread-local errno.
    unsafe { *__errno_location() }
}

/// Real-time knobs for this process: pin to a CPU, SCHED_FIFO at a priority, lock memory.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RtKnobs {
    pub cpu: Option<usize>,
    /// 1–99; None keeps the normal scheduler.
    pub fifo_priority: Option<u8>,
    pub mlockall: bool,
    /// Nice value (−20..19) for a process that must yield to the flight chain (the recorder).
    pub nice: Option<i8>,
}

/// Applies what is permitted and says, for each knob, what happened (an unprivileged
/// process on a shared machine gets EPERM for SCHED_FIFO and mlockall: reported, not fatal).
pub fn apply_rt(k: &RtKnobs) -> Vec<String> {
    let mut report = Vec::new();
    if let Some(cpu) = k.cpu {
        let mask: [u64; 16] = core::array::from_fn(|i| if i == cpu / 64 { 1u64 << (cpu % 64) } else { 0 });
        // SAFETY: the mask lives for the call; pid 0 is this thread.
        let r = unsafe { sched_setaffinity(0, core::mem::size_of_val(&mask), mask.as_ptr()) };
        report.push(if r == 0 { format!("cpu affinity {cpu}: applied") } else { format!("cpu affinity {cpu}: not applied (errno {})", errno()) });
    }
    if let Some(p) = k.fifo_priority {
        let param = p as i32;
        // SAFETY: sched_param is one int; pid 0 is this process.
        let r = unsafe { sched_setscheduler(0, SCHED_FIFO, &param) };
        report.push(if r == 0 { format!("SCHED_FIFO {p}: applied") } else { format!("SCHED_FIFO {p}: not permitted (errno {}), normal scheduler", errno()) });
    }
    if let Some(n) = k.nice {
        // SAFETY: no pointers; PRIO_PROCESS (0) and who 0 = this process.
        let r = unsafe { setpriority(0, 0, n as i32) };
        report.push(if r == 0 { format!("nice {n}: applied") } else { format!("nice {n}: not permitted (errno {})", errno()) });
    }
    if k.mlockall {
        // SAFETY: no pointers.
        let r = unsafe { mlockall(MCL_CURRENT | MCL_FUTURE) };
        report.push(if r == 0 { "mlockall: applied".to_string() } else { format!("mlockall: not permitted (errno {})", errno()) });
    }
    report
}

#[repr(C)]
struct PollFd {
    fd: i32,
    events: i16,
    revents: i16,
}
extern "C" {
    fn syscall(n: i64, ...) -> i64;
    fn poll(fds: *mut PollFd, n: u64, timeout_ms: i32) -> i32;
    fn close(fd: i32) -> i32;
}
/// pidfd_open(2) on x86_64 and aarch64.
const SYS_PIDFD_OPEN: i64 = 434;
const POLLIN: i16 = 1;

/// Blocks until process `pid` (not necessarily a child) has ended, through a pidfd: what a
/// supervisor that adopted a set uses in place of waitpid. Err if the pid cannot be opened
/// (already gone, or no permission).
pub fn wait_exit(pid: u32) -> std::io::Result<()> {
    // SAFETY: pidfd_open takes a pid and flags, returns an fd or -1.
    let fd = unsafe { syscall(SYS_PIDFD_OPEN, pid as i64, 0i64) };
    if fd < 0 {
        return Err(std::io::Error::last_os_error());
    }
    let fd = fd as i32;
    let mut p = PollFd { fd, events: POLLIN, revents: 0 };
    loop {
        // SAFETY: one pollfd we own; -1 waits without a timeout.
        let r = unsafe { poll(&mut p, 1, -1) };
        if r > 0 || (r < 0 && errno() != 4) {
            break; // readable: it ended (EINTR: wait again)
        }
    }
    // SAFETY: closing the fd we opened.
    unsafe { close(fd) };
    Ok(())
}

/// Sends a signal to a process (the supervisor's stop); false if it is already gone.
pub fn signal(pid: u32, sig: i32) -> bool {
    // SAFETY: no pointers.
    unsafe { kill(pid as i32, sig) == 0 }
}

/// Sends a signal to a whole process group, as a terminal does. Refuses groups 0 and 1 (the
/// caller's own group and "every process"), which no caller here means.
pub fn signal_group(pgid: u32, sig: i32) -> bool {
    if pgid <= 1 {
        return false;
    }
    // SAFETY: no pointers; a negative pid addresses the process group.
    unsafe { kill(-(pgid as i32), sig) == 0 }
}

/// How long cleaning one dead node's resources may take.
pub const DEAD_NODE_CLEANUP_TIMEOUT: core::time::Duration = core::time::Duration::from_millis(500);

/// Removes what dead nodes (processes that died without dropping their ports: SIGKILL) left
/// in shared memory, as iceoryx2's health-monitoring example does. Returns how many nodes were
/// cleaned.
pub fn clean_dead_nodes() -> Result<usize, RuntimeError> {
    let mut dead = Vec::new();
    Node::<ipc::Service>::list(iceoryx2::config::Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    })
    .map_err(|e| RuntimeError::Node(format!("node list: {e:?}")))?;
    let mut n = 0;
    for view in dead {
        if view.blocking_remove_stale_resources(DEAD_NODE_CLEANUP_TIMEOUT).is_ok() {
            n += 1;
        }
    }
    Ok(n)
}

/// The names of the services that exist now under `omav/<namespace>/` (all of the stack's
/// when `namespace` is empty): what a clean shutdown must leave empty.
pub fn live_services(namespace: &str) -> Result<Vec<String>, RuntimeError> {
    let prefix = if namespace.is_empty() { format!("{SERVICE_PREFIX}/") } else { format!("{SERVICE_PREFIX}/{namespace}/") };
    let mut out = Vec::new();
    ipc::Service::list(iceoryx2::config::Config::global_config(), |s| {
        let n = s.static_details.name().to_string();
        if n.starts_with(&prefix) {
            out.push(n);
        }
        CallbackProgression::Continue
    })
    .map_err(|e| RuntimeError::Node(format!("{e:?}")))?;
    Ok(out)
}

/// One process's iceoryx2 node, the factory of its ports.
pub struct Ports {
    node: Node<ipc::Service>,
    /// Prepended to service names (after [`SERVICE_PREFIX`]): tests use a unique one so that
    /// runs in parallel never meet.
    namespace: String,
}

impl Ports {
    pub fn new(node_name: &str, namespace: &str) -> Result<Self, RuntimeError> {
        let name = NodeName::new(node_name).map_err(|e| RuntimeError::Node(format!("{e:?}")))?;
        let node = NodeBuilder::new().name(&name).create::<ipc::Service>().map_err(|e| RuntimeError::Node(format!("{e:?}")))?;
        Ok(Self { node, namespace: namespace.to_string() })
    }

    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    fn service<M: Message>(&self, topic: &Topic<M>, q: &Qos) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, M, ()>, RuntimeError> {
        let full = if self.namespace.is_empty() { format!("{SERVICE_PREFIX}/{}", topic.name) } else { format!("{SERVICE_PREFIX}/{}/{}", self.namespace, topic.name) };
        let name: ServiceName = full.as_str().try_into().map_err(|e| RuntimeError::Service { topic: topic.name, reason: format!("{e:?}") })?;
        self.node
            .service_builder(&name)
            .publish_subscribe::<M>()
            .history_size(q.history_size)
            .subscriber_max_buffer_size(q.subscriber_buffer)
            .max_publishers(q.max_publishers)
            .max_subscribers(q.max_subscribers)
            .max_nodes(q.max_nodes)
            .enable_safe_overflow(q.safe_overflow)
            .open_or_create()
            .map_err(|e| RuntimeError::Service { topic: topic.name, reason: format!("{e:?}") })
    }

    fn event_service(&self, kind: &'static str, what: &str, q: &WakeQos) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, RuntimeError> {
        let full = if self.namespace.is_empty() { format!("{SERVICE_PREFIX}/{kind}/{what}") } else { format!("{SERVICE_PREFIX}/{}/{kind}/{what}", self.namespace) };
        let name: ServiceName = full.as_str().try_into().map_err(|e| RuntimeError::Service { topic: kind, reason: format!("{e:?}") })?;
        self.node
            .service_builder(&name)
            .event()
            .max_notifiers(q.max_notifiers)
            .max_listeners(q.max_listeners)
            .max_nodes(q.max_nodes)
            .open_or_create()
            .map_err(|e| RuntimeError::Service { topic: kind, reason: format!("{e:?}") })
    }

    fn wake_service(&self, process: &str) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, RuntimeError> {
        self.event_service("wake", process, &WAKE_QOS)
    }

    /// This process's wake-up event (whoever publishes what it consumes notifies it), with its
    /// heartbeat (the loop notifies it; the supervisor watches it for stalls).
    pub fn wake_listener(&self, process: &str) -> Result<Wake, RuntimeError> {
        let listener = self.wake_service(process)?.listener_builder().create().map_err(|e| RuntimeError::Port { topic: "wake", reason: format!("{e:?}") })?;
        let heartbeat = self.health_notifier("alive", process)?;
        Ok(Wake { listener, heartbeat, last_beat_ns: core::cell::Cell::new(0) })
    }

    fn health_notifier(&self, kind: &'static str, what: &str) -> Result<Notifier<ipc::Service>, RuntimeError> {
        self.event_service(kind, what, &HEALTH_QOS)?.notifier_builder().create().map_err(|e| RuntimeError::Port { topic: kind, reason: format!("{e:?}") })
    }

    /// A listener on a process's heartbeat (the supervisor's stall watch).
    pub fn heartbeat_listener(&self, process: &str) -> Result<Listener<ipc::Service>, RuntimeError> {
        self.event_service("alive", process, &HEALTH_QOS)?.listener_builder().create().map_err(|e| RuntimeError::Port { topic: "alive", reason: format!("{e:?}") })
    }

    /// The notifier a topic's publisher signals on every sample (for deadline watching).
    pub fn published_notifier(&self, topic: &str) -> Result<Waker, RuntimeError> {
        Ok(Waker { inner: self.health_notifier("published", topic)? })
    }

    /// A listener on a topic's "published" event: attached to a WaitSet with the topic's
    /// deadline, it tells a missed deadline (the supervisor's topic watch).
    pub fn published_listener(&self, topic: &str) -> Result<Listener<ipc::Service>, RuntimeError> {
        self.event_service("published", topic, &HEALTH_QOS)?.listener_builder().create().map_err(|e| RuntimeError::Port { topic: "published", reason: format!("{e:?}") })
    }

    /// A notifier on another process's wake-up event.
    pub fn waker(&self, process: &str) -> Result<Waker, RuntimeError> {
        let n = self.wake_service(process)?.notifier_builder().create().map_err(|e| RuntimeError::Port { topic: "wake", reason: format!("{e:?}") })?;
        Ok(Waker { inner: n })
    }

    pub fn publisher<M: Message>(&self, topic: &Topic<M>, q: &Qos) -> Result<TypedPublisher<M>, RuntimeError> {
        let s = self.service(topic, q)?;
        let p = s.publisher_builder().create().map_err(|e| RuntimeError::Port { topic: topic.name, reason: format!("{e:?}") })?;
        Ok(TypedPublisher { inner: p, topic: topic.name, seq: 0 })
    }

    pub fn subscriber<M: Message>(&self, topic: &Topic<M>, q: &Qos) -> Result<TypedSubscriber<M>, RuntimeError> {
        let s = self.service(topic, q)?;
        let p = s
            .subscriber_builder()
            .buffer_size(q.subscriber_buffer)
            .create()
            .map_err(|e| RuntimeError::Port { topic: topic.name, reason: format!("{e:?}") })?;
        Ok(TypedSubscriber { inner: p, topic: topic.name, rejected: 0, received: 0 })
    }
}

/// Wakes one consumer process after something it reads was published.
pub struct Waker {
    inner: Notifier<ipc::Service>,
}

impl Waker {
    pub fn wake(&self) -> Result<(), RuntimeError> {
        self.inner.notify().map(|_| ()).map_err(|e| RuntimeError::Io { topic: "wake", reason: format!("{e:?}") })
    }
}

/// A process's wake-up event and its heartbeat.
pub struct Wake {
    pub listener: Listener<ipc::Service>,
    heartbeat: Notifier<ipc::Service>,
    last_beat_ns: core::cell::Cell<u64>,
}

impl Wake {
    /// Notifies the heartbeat if [`HEARTBEAT_PERIOD_NS`] has passed since the last.
    pub fn beat(&self) -> Result<(), RuntimeError> {
        let now = monotonic_ns();
        if now.saturating_sub(self.last_beat_ns.get()) >= HEARTBEAT_PERIOD_NS {
            self.last_beat_ns.set(now);
            self.heartbeat.notify().map_err(|e| RuntimeError::Io { topic: "alive", reason: format!("{e:?}") })?;
        }
        Ok(())
    }
}

/// Why a service loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LoopEnd {
    /// SIGINT (Ctrl-C).
    Interrupt,
    /// SIGTERM (the supervisor's stop).
    Terminate,
    /// The step asked to stop (its work is done).
    Done,
}

/// Whether a WaitSet's result ends the loop. `Interrupt` is any EINTR of its wait, and a
/// stopped process that is continued (SIGSTOP, SIGCONT: a stall, or a debugger) gets one
/// without any signal to end it: only a SIGINT or SIGTERM received ends the loop.
fn loop_end(r: WaitSetRunResult) -> Option<LoopEnd> {
    use iceoryx2_bb_posix::signal::{NonFatalFetchableSignal, SignalHandler};
    match r {
        WaitSetRunResult::TerminationRequest => Some(LoopEnd::Terminate),
        WaitSetRunResult::Interrupt => match SignalHandler::last_signal() {
            Some(NonFatalFetchableSignal::Interrupt) => Some(LoopEnd::Interrupt),
            Some(NonFatalFetchableSignal::Terminate) => Some(LoopEnd::Terminate),
            _ => None,
        },
        _ => None,
    }
}

/// The service loop: a WaitSet with the process's wake-up event and an interval attached;
/// `step` runs on every wake-up (an event or the interval) and returns false when the
/// service's work is done. SIGINT and SIGTERM end the loop cleanly: the caller's ports drop
/// after it returns, and iceoryx2 removes what they held.
pub fn run_loop<F: FnMut() -> Result<bool, RuntimeError>>(wake: &Wake, interval: core::time::Duration, step: F) -> Result<LoopEnd, RuntimeError> {
    run_loop_io(wake, &[], interval, step)
}

/// [`run_loop`] that also wakes when a datagram arrives on any of `links` (a wire protocol's
/// socket), so a frame from the network is handled at once rather than at the next interval.
pub fn run_loop_io<F: FnMut() -> Result<bool, RuntimeError>>(wake: &Wake, links: &[&UdpLink], interval: core::time::Duration, step: F) -> Result<LoopEnd, RuntimeError> {
    run_loop_io_raw(wake, links, None, interval, step)
}

/// [`run_loop_io`] that also wakes on a raw Ethernet socket's frames.
pub fn run_loop_io_raw<F: FnMut() -> Result<bool, RuntimeError>>(wake: &Wake, links: &[&UdpLink], raw: Option<&RawLink>, interval: core::time::Duration, mut step: F) -> Result<LoopEnd, RuntimeError> {
    let ws = WaitSetBuilder::new().create::<ipc::Service>().map_err(|e| RuntimeError::Node(format!("waitset: {e:?}")))?;
    let _event = ws.attach_notification(&wake.listener).map_err(|e| RuntimeError::Node(format!("waitset attach: {e:?}")))?;
    let mut _links = Vec::with_capacity(links.len());
    for l in links {
        _links.push(ws.attach_notification(*l).map_err(|e| RuntimeError::Node(format!("waitset attach udp: {e:?}")))?);
    }
    let _raw = match raw {
        Some(r) => Some(ws.attach_notification(r).map_err(|e| RuntimeError::Node(format!("waitset attach raw: {e:?}")))?),
        None => None,
    };
    let _tick = ws.attach_interval(interval).map_err(|e| RuntimeError::Node(format!("waitset interval: {e:?}")))?;
    let mut failure = None;
    let mut done = false;
    loop {
        let r = ws
            .wait_and_process_once(|_id| {
                // Empty the event's counter; the step drains every subscriber anyway.
                let _ = wake.listener.try_wait(|_| {});
                if let Err(e) = wake.beat() {
                    failure = Some(e);
                    return CallbackProgression::Stop;
                }
                match step() {
                    Ok(true) => CallbackProgression::Continue,
                    Ok(false) => {
                        done = true;
                        CallbackProgression::Stop
                    }
                    Err(e) => {
                        failure = Some(e);
                        CallbackProgression::Stop
                    }
                }
            })
            .map_err(|e| RuntimeError::Node(format!("waitset: {e:?}")))?;
        if let Some(e) = failure {
            return Err(e);
        }
        if done {
            return Ok(LoopEnd::Done);
        }
        if let Some(end) = loop_end(r) {
            return Ok(end);
        }
    }
}

/// A non-blocking UDP socket a WaitSet can wait on: the link of a wire protocol (MAVLink,
/// NatNet). Receiving never blocks a flight loop: `try_recv` returns None when nothing waits.
#[derive(Debug)]
pub struct UdpLink {
    sock: std::net::UdpSocket,
    // A non-owning view of the socket's descriptor, for the WaitSet (the socket closes it).
    fd: iceoryx2_bb_posix::file_descriptor::FileDescriptor,
}

impl UdpLink {
    pub fn bind(addr: std::net::SocketAddr) -> std::io::Result<Self> {
        use std::os::fd::AsRawFd;
        let sock = std::net::UdpSocket::bind(addr)?;
        sock.set_nonblocking(true)?;
        let fd = iceoryx2_bb_posix::file_descriptor::FileDescriptor::non_owning_new(sock.as_raw_fd()).ok_or_else(|| std::io::Error::other("the socket's descriptor is not valid"))?;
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
    fn file_descriptor(&self) -> &iceoryx2_bb_posix::file_descriptor::FileDescriptor {
        &self.fd
    }
}
impl iceoryx2_bb_posix::file_descriptor_set::SynchronousMultiplexing for UdpLink {}

/// A raw Ethernet socket (AF_PACKET) bound to one interface and one EtherType: what an
/// EtherCAT SubDevice (or MainDevice) puts on a NIC or a veth. Needs CAP_NET_RAW. Its own
/// outgoing frames are not looped back to it (PACKET_IGNORE_OUTGOING).
#[derive(Debug)]
pub struct RawLink {
    fd: i32,
    pub ifindex: u32,
    // A non-owning view of the descriptor, for a WaitSet.
    view: iceoryx2_bb_posix::file_descriptor::FileDescriptor,
}

#[repr(C)]
struct SockaddrLl {
    family: u16,
    protocol: u16,
    ifindex: i32,
    hatype: u16,
    pkttype: u8,
    halen: u8,
    addr: [u8; 8],
}

extern "C" {
    fn socket(domain: i32, ty: i32, protocol: i32) -> i32;
    fn bind(fd: i32, addr: *const SockaddrLl, len: u32) -> i32;
    fn if_nametoindex(name: *const u8) -> u32;
    fn setsockopt(fd: i32, level: i32, name: i32, val: *const i32, len: u32) -> i32;
    fn recv(fd: i32, buf: *mut u8, len: usize, flags: i32) -> isize;
    fn send(fd: i32, buf: *const u8, len: usize, flags: i32) -> isize;
}

impl RawLink {
    pub fn open(interface: &str, ethertype: u16) -> std::io::Result<Self> {
        const AF_PACKET: i32 = 17;
        const SOCK_RAW: i32 = 3;
        const SOL_PACKET: i32 = 263;
        const PACKET_IGNORE_OUTGOING: i32 = 23;
        let mut name = interface.as_bytes().to_vec();
        name.push(0);
        // SAFETY: a NUL-terminated name we own.
        let ifindex = unsafe { if_nametoindex(name.as_ptr()) };
        if ifindex == 0 {
            return Err(std::io::Error::new(std::io::ErrorKind::NotFound, format!("no network interface `{interface}`")));
        }
        let proto = ethertype.to_be();
        // SAFETY: plain syscalls; the fd is closed on drop.
        let fd = unsafe { socket(AF_PACKET, SOCK_RAW, proto as i32) };
        if fd < 0 {
            return Err(std::io::Error::last_os_error());
        }
        let view = iceoryx2_bb_posix::file_descriptor::FileDescriptor::non_owning_new(fd).ok_or_else(|| std::io::Error::other("the socket's descriptor is not valid"))?;
        let link = Self { fd, ifindex, view };
        let sa = SockaddrLl { family: AF_PACKET as u16, protocol: proto, ifindex: ifindex as i32, hatype: 0, pkttype: 0, halen: 0, addr: [0; 8] };
        // SAFETY: the address struct lives for the call.
        if unsafe { bind(fd, &sa, core::mem::size_of::<SockaddrLl>() as u32) } < 0 {
            return Err(std::io::Error::last_os_error());
        }
        let one = 1i32;
        // SAFETY: an int option.
        unsafe { setsockopt(fd, SOL_PACKET, PACKET_IGNORE_OUTGOING, &one, 4) };
        // A receive timeout of 100 ms, so a caller's loop can look at its clock.
        let tv: [i64; 2] = [0, 100_000];
        // SAFETY: a struct timeval (two longs) for the call.
        unsafe { setsockopt(fd, 1, 20, tv.as_ptr() as *const i32, 16) };
        Ok(link)
    }

    /// Blocks until a frame arrives; Ok(0) after the 100 ms timeout or a signal.
    pub fn recv(&self, buf: &mut [u8]) -> std::io::Result<usize> {
        // SAFETY: the buffer is ours for the call.
        let n = unsafe { recv(self.fd, buf.as_mut_ptr(), buf.len(), 0) };
        if n < 0 {
            let e = std::io::Error::last_os_error();
            return if matches!(e.kind(), std::io::ErrorKind::Interrupted | std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) { Ok(0) } else { Err(e) };
        }
        Ok(n as usize)
    }

    /// The next frame if one is waiting (never blocks: for a WaitSet's loop).
    pub fn try_recv(&self, buf: &mut [u8]) -> std::io::Result<Option<usize>> {
        const MSG_DONTWAIT: i32 = 0x40;
        // SAFETY: the buffer is ours for the call.
        let n = unsafe { recv(self.fd, buf.as_mut_ptr(), buf.len(), MSG_DONTWAIT) };
        if n < 0 {
            let e = std::io::Error::last_os_error();
            return if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::Interrupted) { Ok(None) } else { Err(e) };
        }
        Ok(Some(n as usize))
    }

    pub fn send(&self, frame: &[u8]) -> std::io::Result<usize> {
        // SAFETY: the buffer is ours for the call.
        let n = unsafe { send(self.fd, frame.as_ptr(), frame.len(), 0) };
        if n < 0 {
            return Err(std::io::Error::last_os_error());
        }
        Ok(n as usize)
    }
}

impl iceoryx2_bb_posix::file_descriptor::FileDescriptorBased for RawLink {
    fn file_descriptor(&self) -> &iceoryx2_bb_posix::file_descriptor::FileDescriptor {
        &self.view
    }
}
impl iceoryx2_bb_posix::file_descriptor_set::SynchronousMultiplexing for RawLink {}

impl Drop for RawLink {
    fn drop(&mut self) {
        // SAFETY: our fd, closed once.
        unsafe { close(self.fd) };
    }
}

/// An event listener (a heartbeat or a topic's "published" event) for [`watch_loop`].
pub type EventListener = Listener<ipc::Service>;

/// What [`watch_loop`] saw in one wake-up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Watch {
    /// Listener i was notified (its events were drained).
    Seen(usize),
    /// Listener i missed its deadline: no notification for that long.
    Missed(usize),
}

/// The supervisor's loop: a WaitSet with each listener attached with its deadline
/// (`attach_deadline`: iceoryx2 reports a listener silent past it) and an interval. `step`
/// gets what happened in each wake-up (empty on the interval alone) and returns false to end.
/// SIGINT and SIGTERM end it as in [`run_loop`].
pub fn watch_loop<F: FnMut(&[Watch]) -> Result<bool, RuntimeError>>(listeners: &[(EventListener, core::time::Duration)], interval: core::time::Duration, mut step: F) -> Result<LoopEnd, RuntimeError> {
    let ws = WaitSetBuilder::new().create::<ipc::Service>().map_err(|e| RuntimeError::Node(format!("waitset: {e:?}")))?;
    let mut guards = Vec::with_capacity(listeners.len());
    for (l, d) in listeners {
        guards.push(ws.attach_deadline(l, *d).map_err(|e| RuntimeError::Node(format!("waitset deadline: {e:?}")))?);
    }
    let _tick = ws.attach_interval(interval).map_err(|e| RuntimeError::Node(format!("waitset interval: {e:?}")))?;
    // Allocated once: at most a seen and a missed per listener per wake-up.
    let mut seen: Vec<Watch> = Vec::with_capacity(2 * listeners.len() + 1);
    loop {
        seen.clear();
        let r = ws
            .wait_and_process_once(|id| {
                for (i, g) in guards.iter().enumerate() {
                    if id.has_event_from(g) {
                        let _ = listeners[i].0.try_wait(|_| {});
                        seen.push(Watch::Seen(i));
                    } else if id.has_missed_deadline(g) {
                        seen.push(Watch::Missed(i));
                    }
                }
                CallbackProgression::Continue
            })
            .map_err(|e| RuntimeError::Node(format!("waitset: {e:?}")))?;
        if !step(&seen)? {
            return Ok(LoopEnd::Done);
        }
        if let Some(end) = loop_end(r) {
            return Ok(end);
        }
    }
}

/// Publishes one topic; stamps `seq` (+1 per message) and `publish_ns`.
pub struct TypedPublisher<M: Message> {
    inner: Publisher<ipc::Service, M, ()>,
    topic: &'static str,
    seq: u64,
}

impl<M: Message> TypedPublisher<M> {
    /// Sends a copy of `msg` with its header's `seq` and `publish_ns` set here.
    pub fn publish(&mut self, mut msg: M) -> Result<(), RuntimeError> {
        self.seq += 1;
        let h = msg.header_mut();
        h.seq = self.seq;
        h.publish_ns = monotonic_ns();
        self.send_as_is(msg)
    }

    /// Sends `msg` with its header as the caller set it (the lockstep mode keeps the
    /// simulated stamps, so the payloads equal an in-process run's).
    pub fn send_as_is(&mut self, msg: M) -> Result<(), RuntimeError> {
        self.inner.send_copy(msg).map_err(|e| RuntimeError::Io { topic: self.topic, reason: format!("{e:?}") })?;
        Ok(())
    }
}

/// Receives one topic, validating every message.
pub struct TypedSubscriber<M: Message> {
    inner: Subscriber<ipc::Service, M, ()>,
    topic: &'static str,
    /// Messages that failed validation (never returned).
    pub rejected: u64,
    pub received: u64,
}

impl<M: Message> TypedSubscriber<M> {
    /// The next valid message, if any; invalid ones are counted and skipped.
    pub fn receive(&mut self) -> Result<Option<M>, RuntimeError> {
        loop {
            match self.inner.receive().map_err(|e| RuntimeError::Io { topic: self.topic, reason: format!("{e:?}") })? {
                None => return Ok(None),
                Some(s) => {
                    let m = *s.payload();
                    self.received += 1;
                    if m.validate().is_ok() {
                        return Ok(Some(m));
                    }
                    self.rejected += 1;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use omav_messages::topics;
    use omav_messages::SensorsFt;

    fn unique() -> String {
        format!("test{}x{}", std::process::id(), monotonic_ns() % 1_000_000_007)
    }

    #[test]
    fn publish_receive_round_trip_stamps_and_validates() {
        let ns = unique();
        let ports = Ports::new("omav-runtime-test", &ns).unwrap();
        let mut publ = ports.publisher(&topics::SENSORS_FT, &DEFAULT_QOS).unwrap();
        let mut sub = ports.subscriber(&topics::SENSORS_FT, &DEFAULT_QOS).unwrap();
        let before = monotonic_ns();
        let msg = SensorsFt { force_b_n: [1.0, 2.0, 3.0], ..Default::default() };
        publ.publish(msg).unwrap();
        let mut bad = msg;
        bad.torque_b_nm[1] = f64::NAN;
        publ.publish(bad).unwrap();
        publ.publish(msg).unwrap();
        let a = sub.receive().unwrap().expect("first message");
        assert_eq!(a.force_b_n, [1.0, 2.0, 3.0]);
        assert_eq!(a.header.seq, 1);
        assert!(a.header.publish_ns >= before);
        let b = sub.receive().unwrap().expect("the third message; the NaN one is skipped");
        assert_eq!(b.header.seq, 3);
        assert_eq!(sub.rejected, 1);
        assert!(sub.receive().unwrap().is_none());
    }

    #[test]
    fn a_waitset_wakes_on_a_datagram() {
        let ns = unique();
        let ports = Ports::new("omav-runtime-test4", &ns).unwrap();
        let wake = ports.wake_listener("udp-test").unwrap();
        let link = UdpLink::bind("127.0.0.1:0".parse().unwrap()).unwrap();
        let to = link.local_addr().unwrap();
        let sender = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        sender.send_to(b"frame", to).unwrap();
        let mut got = Vec::new();
        let mut buf = [0u8; 64];
        // A 10 s interval: only the datagram can wake the loop within the test.
        let t0 = std::time::Instant::now();
        run_loop_io(&wake, &[&link], core::time::Duration::from_secs(10), || {
            while let Some((n, _)) = link.try_recv(&mut buf).map_err(|e| RuntimeError::Io { topic: "udp", reason: e.to_string() })? {
                got.push(buf[..n].to_vec());
            }
            Ok(got.is_empty())
        })
        .unwrap();
        assert_eq!(got, vec![b"frame".to_vec()]);
        assert!(t0.elapsed() < std::time::Duration::from_secs(5));
    }

    #[test]
    fn dropping_the_ports_leaves_no_service_behind() {
        let ns = unique();
        {
            let ports = Ports::new("omav-runtime-test3", &ns).unwrap();
            let _p = ports.publisher(&topics::SENSORS_MOCAP, &DEFAULT_QOS).unwrap();
            let _s = ports.subscriber(&topics::SENSORS_MOCAP, &DEFAULT_QOS).unwrap();
            assert_eq!(live_services(&ns).unwrap(), vec![format!("omav/{ns}/sensors/mocap")]);
        }
        assert!(live_services(&ns).unwrap().is_empty());
    }

    #[test]
    fn a_second_publisher_beyond_max_publishers_is_refused() {
        let ns = unique();
        let ports = Ports::new("omav-runtime-test2", &ns).unwrap();
        let _a = ports.publisher(&topics::SENSORS_IMU, &DEFAULT_QOS).unwrap();
        let err = ports.publisher(&topics::SENSORS_IMU, &DEFAULT_QOS).err().expect("only one publisher per topic");
        assert!(matches!(err, RuntimeError::Port { topic: "sensors/imu", .. }), "{err}");
    }
}
