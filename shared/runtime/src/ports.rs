//! The iceoryx2 layer: one process's node and the typed ports it builds from it (publishers
//! and subscribers of `omav_messages` topics, the wake-up event and the health events), plus
//! the housekeeping of iceoryx2's shared-memory registry (dead nodes, live services).
//!
//! A publisher stamps `seq` and `publish_ns` (CLOCK_MONOTONIC) on each message; a subscriber
//! validates every message it receives and counts, never returns, what fails.

use crate::error::{NodeError, RuntimeError, ServiceOpenError};
use crate::os::monotonic_ns;
use crate::qos::{Qos, RpcQos, WakeQos, HEALTH_QOS, HEARTBEAT_PERIOD_NS, SERVICE_PREFIX, WAKE_QOS};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use omav_messages::topics::Topic;
use omav_messages::Message;

/// iceoryx2 logs warnings only (its "no config file, defaults used" notice is expected: every
/// limit is set in code).
pub fn quiet_logs() {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
}

/// How long cleaning one dead node's resources may take.
pub const DEAD_NODE_CLEANUP_TIMEOUT: core::time::Duration = core::time::Duration::from_millis(500);

/// Removes what dead nodes (processes that died without dropping their ports: SIGKILL) left
/// in shared memory, as iceoryx2's health-monitoring example does. Returns how many nodes were
/// cleaned; if some could not be, [`RuntimeError::Cleanup`] says how many of each (the others
/// are cleaned all the same).
pub fn clean_dead_nodes() -> Result<usize, RuntimeError> {
    let mut dead = Vec::new();
    Node::<ipc::Service>::list(iceoryx2::config::Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    })
    .map_err(NodeError::from)?;
    let mut cleaned = 0;
    let mut failed = 0;
    let mut first = None;
    for view in dead {
        match view.blocking_remove_stale_resources(DEAD_NODE_CLEANUP_TIMEOUT) {
            Ok(()) => cleaned += 1,
            Err(e) => {
                failed += 1;
                first.get_or_insert(e);
            }
        }
    }
    match first {
        None => Ok(cleaned),
        Some(source) => Err(RuntimeError::Cleanup { cleaned, failed, source }),
    }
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
    .map_err(NodeError::from)?;
    Ok(out)
}

/// One process's iceoryx2 node, the factory of its ports.
/// iceoryx2's configuration for the stack's nodes: its defaults, except that a new node does
/// not clean every dead node it finds. Left on, a restarted service cleaned its dead
/// predecessor's ports itself, in its start-up, at its own priority, racing the supervisor's
/// cleaner (seconds under load, while what it should have recorded went by). The supervisor
/// cleans at its start and at each death, and the orphans' last one at the end.
fn node_config() -> &'static iceoryx2::config::Config {
    static CONFIG: std::sync::OnceLock<iceoryx2::config::Config> = std::sync::OnceLock::new();
    CONFIG.get_or_init(|| {
        let mut c = iceoryx2::config::Config::global_config().clone();
        c.global.node.cleanup_dead_nodes_on_creation = false;
        c
    })
}

/// A request-response client of ours (a service's `rpc_client`), for code that keeps one.
pub type RpcClient<Req, Resp> = iceoryx2::port::client::Client<ipc::Service, Req, (), Resp, ()>;

pub struct Ports {
    node: Node<ipc::Service>,
    /// Prepended to service names (after [`SERVICE_PREFIX`]): tests use a unique one so that
    /// runs in parallel never meet.
    namespace: String,
}

impl Ports {
    pub fn new(node_name: &str, namespace: &str) -> Result<Self, RuntimeError> {
        let name = NodeName::new(node_name).map_err(NodeError::Name)?;
        let node = NodeBuilder::new().name(&name).config(node_config()).create::<ipc::Service>().map_err(NodeError::from)?;
        Ok(Self { node, namespace: namespace.to_string() })
    }

    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    fn service<M: Message>(&self, topic: &Topic<M>, q: &Qos) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, M, ()>, RuntimeError> {
        self.service_named::<M>(topic.name, q)
    }

    fn service_named<P: core::fmt::Debug + ZeroCopySend + 'static>(
        &self,
        topic: &'static str,
        q: &Qos,
    ) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, P, ()>, RuntimeError> {
        let full = if self.namespace.is_empty() { format!("{SERVICE_PREFIX}/{topic}") } else { format!("{SERVICE_PREFIX}/{}/{topic}", self.namespace) };
        let name: ServiceName = full.as_str().try_into().map_err(|e| RuntimeError::Service { topic, source: ServiceOpenError::Name(e) })?;
        self.node
            .service_builder(&name)
            .publish_subscribe::<P>()
            .history_size(q.history_size)
            .subscriber_max_buffer_size(q.subscriber_buffer)
            .max_publishers(q.max_publishers)
            .max_subscribers(q.max_subscribers)
            .max_nodes(q.max_nodes)
            .enable_safe_overflow(q.safe_overflow)
            .open_or_create()
            .map_err(RuntimeError::service(topic))
    }

    fn event_service(&self, kind: &'static str, what: &str, q: &WakeQos) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, RuntimeError> {
        let full = if self.namespace.is_empty() { format!("{SERVICE_PREFIX}/{kind}/{what}") } else { format!("{SERVICE_PREFIX}/{}/{kind}/{what}", self.namespace) };
        let name: ServiceName = full.as_str().try_into().map_err(|e| RuntimeError::Service { topic: kind, source: ServiceOpenError::Name(e) })?;
        self.node.service_builder(&name).event().max_notifiers(q.max_notifiers).max_listeners(q.max_listeners).max_nodes(q.max_nodes).open_or_create().map_err(RuntimeError::service(kind))
    }

    fn wake_service(&self, process: &str) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, RuntimeError> {
        self.event_service("wake", process, &WAKE_QOS)
    }

    /// This process's wake-up event (whoever publishes what it consumes notifies it), with its
    /// heartbeat (the loop notifies it; the supervisor watches it for stalls).
    pub fn wake_listener(&self, process: &str) -> Result<Wake, RuntimeError> {
        let listener = self.wake_service(process)?.listener_builder().create().map_err(RuntimeError::port("wake"))?;
        let heartbeat = self.health_notifier("alive", process)?;
        Ok(Wake {
            listener,
            heartbeat,
            last_beat_ns: core::cell::Cell::new(0),
            end_check: core::cell::RefCell::new(None),
            nice_once_running: core::cell::Cell::new(None),
            wait: core::cell::Cell::new(crate::event_loop::WaitStrategy::Event),
        })
    }

    fn health_notifier(&self, kind: &'static str, what: &str) -> Result<Notifier<ipc::Service>, RuntimeError> {
        self.event_service(kind, what, &HEALTH_QOS)?.notifier_builder().create().map_err(RuntimeError::port(kind))
    }

    /// A listener on a process's heartbeat (the supervisor's stall watch).
    pub fn heartbeat_listener(&self, process: &str) -> Result<Listener<ipc::Service>, RuntimeError> {
        self.event_service("alive", process, &HEALTH_QOS)?.listener_builder().create().map_err(RuntimeError::port("alive"))
    }

    /// A notifier on another process's wake-up event.
    pub fn waker(&self, process: &str) -> Result<Waker, RuntimeError> {
        let n = self.wake_service(process)?.notifier_builder().create().map_err(RuntimeError::port("wake"))?;
        Ok(Waker { inner: n })
    }

    pub fn publisher<M: Message>(&self, topic: &Topic<M>, q: &Qos) -> Result<TypedPublisher<M>, RuntimeError> {
        let s = self.service(topic, q)?;
        let p = s.publisher_builder().create().map_err(RuntimeError::port(topic.name))?;
        Ok(TypedPublisher { inner: p, topic: topic.name, seq: 0 })
    }

    /// A bare publisher on `topic`: a plain payload (no header, no validation, no stamping),
    /// with the same node, namespace and limits as a typed one. For `omav bench chain`, whose
    /// bare chain is the floor the typed ports are measured against.
    pub fn bare_publisher<P: core::fmt::Debug + Copy + ZeroCopySend + 'static>(&self, topic: &'static str, q: &Qos) -> Result<Publisher<ipc::Service, P, ()>, RuntimeError> {
        self.service_named::<P>(topic, q)?.publisher_builder().create().map_err(RuntimeError::port(topic))
    }

    /// A bare subscriber on `topic` (see [`Ports::bare_publisher`]).
    pub fn bare_subscriber<P: core::fmt::Debug + Copy + ZeroCopySend + 'static>(&self, topic: &'static str, q: &Qos) -> Result<Subscriber<ipc::Service, P, ()>, RuntimeError> {
        self.service_named::<P>(topic, q)?.subscriber_builder().buffer_size(q.subscriber_buffer).create().map_err(RuntimeError::port(topic))
    }

    fn rpc_service<Req: core::fmt::Debug + Copy + ZeroCopySend + 'static, Resp: core::fmt::Debug + Copy + ZeroCopySend + 'static>(
        &self,
        name: &'static str,
        q: &RpcQos,
    ) -> Result<iceoryx2::service::port_factory::request_response::PortFactory<ipc::Service, Req, (), Resp, ()>, RuntimeError> {
        let full = if self.namespace.is_empty() { format!("{SERVICE_PREFIX}/{name}") } else { format!("{SERVICE_PREFIX}/{}/{name}", self.namespace) };
        let sn: ServiceName = full.as_str().try_into().map_err(|e| RuntimeError::Service { topic: name, source: ServiceOpenError::Name(e) })?;
        self.node
            .service_builder(&sn)
            .request_response::<Req, Resp>()
            .max_clients(q.max_clients)
            .max_servers(q.max_servers)
            .max_active_requests_per_client(q.max_active_requests_per_client)
            .max_response_buffer_size(q.max_response_buffer_size)
            .max_nodes(q.max_nodes)
            .open_or_create()
            .map_err(|e| RuntimeError::Service { topic: name, source: e.into() })
    }

    /// The server of the request-response service `name` (one request, one response).
    pub fn rpc_server<Req: core::fmt::Debug + Copy + ZeroCopySend + 'static, Resp: core::fmt::Debug + Copy + ZeroCopySend + 'static>(
        &self,
        name: &'static str,
        q: &RpcQos,
    ) -> Result<iceoryx2::port::server::Server<ipc::Service, Req, (), Resp, ()>, RuntimeError> {
        self.rpc_service::<Req, Resp>(name, q)?.server_builder().create().map_err(|e| RuntimeError::Port { topic: name, source: e.into() })
    }

    /// A client of the request-response service `name`.
    pub fn rpc_client<Req: core::fmt::Debug + Copy + ZeroCopySend + 'static, Resp: core::fmt::Debug + Copy + ZeroCopySend + 'static>(
        &self,
        name: &'static str,
        q: &RpcQos,
    ) -> Result<RpcClient<Req, Resp>, RuntimeError> {
        self.rpc_service::<Req, Resp>(name, q)?.client_builder().create().map_err(|e| RuntimeError::Port { topic: name, source: e.into() })
    }

    pub fn subscriber<M: Message>(&self, topic: &Topic<M>, q: &Qos) -> Result<TypedSubscriber<M>, RuntimeError> {
        let s = self.service(topic, q)?;
        let p = s.subscriber_builder().buffer_size(q.subscriber_buffer).create().map_err(RuntimeError::port(topic.name))?;
        Ok(TypedSubscriber { inner: p, topic: topic.name, rejected: 0, received: 0 })
    }
}

/// Wakes one consumer process after something it reads was published.
pub struct Waker {
    inner: Notifier<ipc::Service>,
}

impl Waker {
    pub fn wake(&self) -> Result<(), RuntimeError> {
        self.inner.notify().map(|_| ()).map_err(RuntimeError::transfer("wake"))
    }
}

/// A condition a service loop polls to end on its own (see [`Wake::end_when`]).
struct EndCheck {
    f: Box<dyn FnMut() -> bool>,
    every_ns: u64,
    next_ns: u64,
}

/// A process's wake-up event, its heartbeat, and the condition on which its loop ends by
/// itself.
pub struct Wake {
    pub listener: Listener<ipc::Service>,
    heartbeat: Notifier<ipc::Service>,
    last_beat_ns: core::cell::Cell<u64>,
    end_check: core::cell::RefCell<Option<EndCheck>>,
    nice_once_running: core::cell::Cell<Option<i8>>,
    wait: core::cell::Cell<crate::event_loop::WaitStrategy>,
}

impl Wake {
    /// The loop ends ([`crate::LoopEnd::Orphaned`]) once `f` says so; `f` runs at most every
    /// `every` (it may read /proc: never on every wake-up of a 1 kHz loop).
    pub fn end_when(&self, every: core::time::Duration, f: impl FnMut() -> bool + 'static) {
        *self.end_check.borrow_mut() = Some(EndCheck { f: Box::new(f), every_ns: every.as_nanos() as u64, next_ns: 0 });
    }

    /// The loop takes nice value `n` as it starts, not before: a process that yields to the
    /// flight chain (the recorder) starts up at the set's priority, so that a restart is not
    /// starved by the very loops it yields to (under load a restarted recorder at nice 10
    /// took 2.7 s to open its ports; what it missed meanwhile is lost from the log). On Linux
    /// a nice value is a thread's: threads started before the loop keep the start-up one.
    pub fn nice_once_running(&self, n: i8) {
        self.nice_once_running.set(Some(n));
    }

    /// How the loop waits between steps (default [`crate::WaitStrategy::Event`]).
    pub fn set_wait(&self, w: crate::event_loop::WaitStrategy) {
        self.wait.set(w);
    }

    pub fn wait_strategy(&self) -> crate::event_loop::WaitStrategy {
        self.wait.get()
    }

    /// Applies the nice value of [`Wake::nice_once_running`], once.
    pub(crate) fn take_nice(&self) -> Result<(), RuntimeError> {
        match self.nice_once_running.take() {
            // Already at least as nice (a set started under `nice`): nothing to yield, and
            // lowering it would need a privilege the process may not have.
            Some(n) if rustix::process::getpriority_process(None).is_ok_and(|now| now >= n as i32) => Ok(()),
            Some(n) => rustix::process::setpriority_process(None, n as i32).map_err(|e| RuntimeError::Io { topic: "nice", reason: format!("nice {n}: {e}") }),
            None => Ok(()),
        }
    }

    /// Whether the end condition holds now (polled by the loop after each wake-up).
    pub(crate) fn should_end(&self) -> bool {
        let mut c = self.end_check.borrow_mut();
        let Some(c) = c.as_mut() else { return false };
        let now = monotonic_ns();
        if now < c.next_ns {
            return false;
        }
        c.next_ns = now + c.every_ns;
        (c.f)()
    }

    /// Notifies the heartbeat if [`HEARTBEAT_PERIOD_NS`] has passed since the last.
    pub fn beat(&self) -> Result<(), RuntimeError> {
        let now = monotonic_ns();
        if now.saturating_sub(self.last_beat_ns.get()) >= HEARTBEAT_PERIOD_NS {
            self.last_beat_ns.set(now);
            self.heartbeat.notify().map_err(RuntimeError::transfer("alive"))?;
        }
        Ok(())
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
        self.inner.send_copy(msg).map_err(RuntimeError::transfer(self.topic))?;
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
            match self.inner.receive().map_err(RuntimeError::transfer(self.topic))? {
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
    use crate::qos::DEFAULT_QOS;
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
