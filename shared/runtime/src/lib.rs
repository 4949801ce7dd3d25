//! The process set's runtime, in layers. `os` wraps the operating system (clock, real-time
//! knobs, signals, pidfds) through `rustix`; `qos` states every iceoryx2 limit; `ports` builds
//! typed publishers, subscribers and wake-up events on an iceoryx2 node (shared memory, one
//! service per topic of `omav_messages::topics`); `links` are the network sockets a WaitSet
//! can wait on, `serial` the serial lines; `event_loop` runs a service's step on every wake-up; `histogram` records
//! latencies; `error` types what can fail; `alloc_count` is the counting allocator of the
//! no-allocation tests. Every name is re-exported here, so callers write `omav_runtime::X`.
//! Nothing of ours allocates after the ports are built; iceoryx2 0.10 does, a little, on each
//! publish and wake (services/kit/tests/no_alloc.rs says what and holds it to that).

pub mod alloc_count;
pub mod error;
pub mod event_loop;
pub mod histogram;
pub mod links;
pub mod os;
pub mod ports;
pub mod qos;
pub mod serial;
pub mod timer;

pub use error::{NodeError, PortError, RuntimeError, ServiceOpenError, TransferError, WaitSetError};
pub use event_loop::{poll_loop, run_loop, run_loop_io, run_loop_io_raw, run_loop_on, EventListener, IoSources, LoopEnd, WaitStrategy, MAX_SPIN_US};
pub use histogram::Histogram;
pub use links::{RawLink, UdpLink};
pub use os::{
    apply_rt, effective_uid, monotonic_ns, parent_pid, signal, signal_group, try_signal, try_signal_group, wait_exit, RtKnobs, SIGCONT, SIGINT, SIGKILL, SIGSTOP, SIGTERM, SLICE_NS_MAX, SLICE_NS_MIN,
};
pub use ports::{clean_dead_nodes, live_services, quiet_logs, Ports, RpcClient, TypedPublisher, TypedSubscriber, Wake, Waker, DEAD_NODE_CLEANUP_TIMEOUT};
pub use qos::{Qos, RpcQos, WakeQos, DEFAULT_QOS, HEALTH_QOS, HEARTBEAT_PERIOD_NS, SERVICE_PREFIX, WAKE_QOS};
pub use serial::{LineAccess, LineRead, LineWriteError, SerialLink, SerialOpenError};
pub use timer::{Doorbell, TickTimer};
