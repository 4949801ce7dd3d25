//! Typed errors of the runtime. iceoryx2 reports each failure as its own error enum; they are
//! kept as the `source` of ours (not flattened to strings), so a caller can match on what
//! iceoryx2 said and an error report can walk the chain.

use iceoryx2::node::{NodeCleanupFailure, NodeCreationFailure, NodeListFailure};
use iceoryx2::port::client::RequestSendError;
use iceoryx2::port::listener::{ListenerCreateError, ListenerWaitError};
use iceoryx2::port::notifier::{NotifierCreateError, NotifierNotifyError};
use iceoryx2::port::publisher::PublisherCreateError;
use iceoryx2::port::subscriber::SubscriberCreateError;
use iceoryx2::port::{LoanError, ReceiveError, SendError};
use iceoryx2::prelude::SemanticStringError;
use iceoryx2::service::builder::event::EventOpenOrCreateError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;
use iceoryx2::service::builder::request_response::RequestResponseOpenOrCreateError;
use iceoryx2::service::port_factory::client::ClientCreateError;
use iceoryx2::service::port_factory::server::ServerCreateError;
use iceoryx2::service::service_name::ServiceNameError;
use iceoryx2::service::ServiceListError;
use iceoryx2::waitset::{WaitSetAttachmentError, WaitSetCreateError, WaitSetRunError};

/// Why a port could not be built or used. The display includes the source's text, because
/// callers print `{e}` alone (not the chain).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RuntimeError {
    /// The node could not be created, or the lists of nodes and services could not be read.
    #[error("iceoryx2 node: {0}")]
    Node(#[from] NodeError),
    /// The topic's service could not be opened or created, e.g. its QoS or payload type
    /// differs from an existing one's.
    #[error("service {topic}: {source}")]
    Service {
        topic: &'static str,
        #[source]
        source: ServiceOpenError,
    },
    /// The port could not be created (e.g. more publishers than `max_publishers`).
    #[error("port on {topic}: {source}")]
    Port {
        topic: &'static str,
        #[source]
        source: PortError,
    },
    /// Sending, receiving, notifying or waiting on an iceoryx2 port failed.
    #[error("{topic}: {source}")]
    Transfer {
        topic: &'static str,
        #[source]
        source: TransferError,
    },
    /// A wire link's I/O failed. Built by the services from a `std::io::Error` (whose text
    /// is the reason: `std::io::Error` is neither `Clone` nor `Eq`, which this type is).
    #[error("{topic}: {reason}")]
    Io { topic: &'static str, reason: String },
    /// A WaitSet could not be built, attached to or run.
    #[error("waitset: {0}")]
    WaitSet(#[from] WaitSetError),
    /// Some dead nodes' resources could not be removed; the others were.
    #[error("dead nodes: {cleaned} cleaned, {failed} could not be ({source})")]
    Cleanup {
        cleaned: usize,
        failed: usize,
        /// The first failure.
        #[source]
        source: NodeCleanupFailure,
    },
}

/// What went wrong with the node or iceoryx2's registry of nodes and services.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum NodeError {
    #[error("invalid node name: {0}")]
    Name(#[source] SemanticStringError),
    #[error("create: {0}")]
    Create(#[from] NodeCreationFailure),
    #[error("node list: {0}")]
    List(#[from] NodeListFailure),
    #[error("service list: {0}")]
    ServiceList(#[from] ServiceListError),
}

/// Why a service could not be opened or created.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ServiceOpenError {
    #[error("invalid service name: {0}")]
    Name(#[source] ServiceNameError),
    #[error("{0}")]
    PublishSubscribe(#[from] PublishSubscribeOpenOrCreateError),
    #[error("{0}")]
    Event(#[from] EventOpenOrCreateError),
    #[error("{0}")]
    RequestResponse(#[from] RequestResponseOpenOrCreateError),
}

/// Why a port could not be created.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PortError {
    #[error("publisher: {0}")]
    Publisher(#[from] PublisherCreateError),
    #[error("subscriber: {0}")]
    Subscriber(#[from] SubscriberCreateError),
    #[error("notifier: {0}")]
    Notifier(#[from] NotifierCreateError),
    #[error("listener: {0}")]
    Listener(#[from] ListenerCreateError),
    #[error("server: {0}")]
    Server(#[from] ServerCreateError),
    #[error("client: {0}")]
    Client(#[from] ClientCreateError),
}

/// Why a message or an event did not get through.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum TransferError {
    #[error("send: {0}")]
    Send(#[from] SendError),
    #[error("receive: {0}")]
    Receive(#[from] ReceiveError),
    #[error("notify: {0}")]
    Notify(#[from] NotifierNotifyError),
    #[error("listener wait: {0}")]
    Wait(#[from] ListenerWaitError),
    #[error("request: {0}")]
    Request(#[from] RequestSendError),
    #[error("loan: {0}")]
    Loan(#[from] LoanError),
}

/// Why a WaitSet failed; `what` names the attachment (an event, a link, the interval).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum WaitSetError {
    #[error("create: {0}")]
    Create(#[from] WaitSetCreateError),
    #[error("attach {what}: {source}")]
    Attach {
        what: &'static str,
        #[source]
        source: WaitSetAttachmentError,
    },
    #[error("run: {0}")]
    Run(#[from] WaitSetRunError),
}

impl WaitSetError {
    pub(crate) fn attach(what: &'static str) -> impl FnOnce(WaitSetAttachmentError) -> RuntimeError {
        move |source| RuntimeError::WaitSet(WaitSetError::Attach { what, source })
    }
}

impl RuntimeError {
    pub(crate) fn port<E: Into<PortError>>(topic: &'static str) -> impl FnOnce(E) -> RuntimeError {
        move |e| RuntimeError::Port { topic, source: e.into() }
    }

    pub(crate) fn service<E: Into<ServiceOpenError>>(topic: &'static str) -> impl FnOnce(E) -> RuntimeError {
        move |e| RuntimeError::Service { topic, source: e.into() }
    }

    pub(crate) fn transfer<E: Into<TransferError>>(topic: &'static str) -> impl FnOnce(E) -> RuntimeError {
        move |e| RuntimeError::Transfer { topic, source: e.into() }
    }
}
