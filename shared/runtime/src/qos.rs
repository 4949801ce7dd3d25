//! Quality of service: every limit of every iceoryx2 service the stack opens, as plain data.
//! Nothing is left to iceoryx2's defaults, so two processes that open the same service agree on
//! it by construction (iceoryx2 refuses to open a service whose limits differ).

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

/// The limits of a request-response service (`Ports::rpc_server`, `Ports::rpc_client`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RpcQos {
    /// Clients at once.
    pub max_clients: usize,
    /// Servers at once.
    pub max_servers: usize,
    /// Requests a client may have unanswered.
    pub max_active_requests_per_client: usize,
    /// Responses held per request.
    pub max_response_buffer_size: usize,
    /// Nodes that may open the service.
    pub max_nodes: usize,
}
