//! Opening the cell's iceoryx2 node and typed ports for catalogue entries.

use crate::catalogue::{EventSpec, Overflow, ServiceSpec};
use crate::fingerprint::{SCHEMA_FINGERPRINT, fingerprint_hex};
use crate::messages::CameraFrameHeader;
use core::fmt::Debug;
use iceoryx2::identifiers::UniqueNodeId;
use iceoryx2::node::NodeView;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::{Publisher, PublisherCreateError};
use iceoryx2::port::subscriber::{Subscriber, SubscriberCreateError};
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::service::attribute::{AttributeKey, AttributeValue, AttributeVerifier};
use iceoryx2::service::builder::event::{EventOpenError, EventOpenOrCreateError};
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};

/// The attribute key every markcell service carries.
pub const FINGERPRINT_KEY: &str = "markcell.schema";

/// Characters allowed in an instance name (they become part of service names).
fn valid_instance(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 48
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
}

/// What can go wrong talking to the bus. Each variant names the service or node involved.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("instance name {0:?} is invalid: use 1-48 characters from [A-Za-z0-9_-]")]
    InvalidInstance(String),
    #[error("cannot create iceoryx2 node {node:?}: {detail}")]
    Node { node: String, detail: String },
    #[error(
        "service {service:?} was created by a process built from other sources: its schema \
         fingerprint is {theirs}, ours is {ours}. Rebuild every markcell process from the same \
         sources (or stop the old ones)."
    )]
    SchemaMismatch {
        service: String,
        ours: String,
        theirs: String,
    },
    #[error(
        "service {service:?} exists with another message type or layout (iceoryx2: \
         IncompatibleTypes): a process built from other sources created it"
    )]
    TypeMismatch { service: String },
    #[error("cannot open service {service:?}: {detail}")]
    Service { service: String, detail: String },
    #[error("cannot create a {port} port on {service:?}: {detail}")]
    Port {
        service: String,
        port: &'static str,
        detail: String,
    },
    #[error(transparent)]
    Root(#[from] crate::root::RootError),
    #[error(
        "cannot create a {port} on {service:?}: the service allows {max} and {holders} \
         holds it. Is another one already running on this cell instance? Stop it first."
    )]
    Held {
        service: String,
        port: &'static str,
        max: usize,
        /// Who holds the ports: process id, executable and node name of each.
        holders: String,
    },
}

/// iceoryx2's configuration for this cell: its files under the user's private root
/// ([`crate::root`]).
pub fn cell_config() -> Result<Config, BusError> {
    use iceoryx2_bb_container::semantic_string::SemanticString;
    let root = crate::root::private_root()?;
    let bytes = crate::root::iceoryx2_root_bytes(&root);
    let path = Path::new(&bytes).map_err(|e| crate::root::RootError::Unsafe {
        path: root.clone(),
        why: format!("iceoryx2 does not take it as a path ({e:?})"),
    })?;
    let mut config = Config::default();
    config.global.set_root_path(&path);
    Ok(config)
}

/// One process's connection to the cell's shared memory.
pub struct CellBus {
    node: Node<ipc::Service>,
    instance: String,
    stale_nodes_removed: usize,
}

impl Debug for CellBus {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("CellBus")
            .field("instance", &self.instance)
            .finish()
    }
}

/// The error of a port that could not be created on `service`, for `map_err`.
fn port_error<E: Debug>(service: String, port: &'static str) -> impl FnOnce(E) -> BusError {
    move |e| BusError::Port {
        service,
        port,
        detail: format!("{e:?}"),
    }
}

impl CellBus {
    /// Opens a node named `node_name` in cell `instance`, after removing the shared memory of
    /// processes that died without cleaning up. Signal handling is left to the caller.
    pub fn open(instance: &str, node_name: &str) -> Result<Self, BusError> {
        if !valid_instance(instance) {
            return Err(BusError::InvalidInstance(instance.to_owned()));
        }
        // iceoryx2 logs every recoverable event to stderr; the cell reports errors itself.
        set_log_level(LogLevel::Error);
        let config = cell_config()?;
        let stale_nodes_removed = remove_stale_nodes(&config);
        let node_err = |detail: String| BusError::Node {
            node: node_name.to_owned(),
            detail,
        };
        let name = NodeName::new(node_name).map_err(|e| node_err(format!("{e:?}")))?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| node_err(format!("{e:?}")))?;
        Ok(Self {
            node,
            instance: instance.to_owned(),
            stale_nodes_removed,
        })
    }

    pub fn instance(&self) -> &str {
        &self.instance
    }

    /// How many dead nodes' resources were removed when this bus was opened.
    pub fn stale_nodes_removed(&self) -> usize {
        self.stale_nodes_removed
    }

    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    /// Full service name of a catalogue entry: `markcell/<instance>/<name>[/<suffix>]`.
    pub fn service_name(&self, relative: &str, suffix: Option<&str>) -> String {
        match suffix {
            Some(s) => format!("markcell/{}/{}/{}", self.instance, relative, s),
            None => format!("markcell/{}/{}", self.instance, relative),
        }
    }

    fn pubsub<T: Debug + ZeroCopySend + 'static>(
        &self,
        spec: &ServiceSpec,
        suffix: Option<&str>,
    ) -> Result<
        (
            String,
            iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>,
        ),
        BusError,
    > {
        let full = self.service_name(spec.name, suffix);
        let service_err = |detail: String| BusError::Service {
            service: full.clone(),
            detail,
        };
        let name = ServiceName::new(&full).map_err(|e| service_err(format!("{e:?}")))?;
        let verifier = fingerprint_verifier().map_err(|e| service_err(e.to_string()))?;
        let result = self
            .node
            .service_builder(&name)
            .publish_subscribe::<T>()
            .history_size(spec.history)
            .subscriber_max_buffer_size(spec.subscriber_buffer.max(spec.history))
            .max_publishers(spec.max_publishers)
            .max_subscribers(spec.max_subscribers)
            .enable_safe_overflow(spec.overflow == Overflow::DropOldest)
            .open_or_create_with_attributes(&verifier);
        match result {
            Ok(factory) => Ok((full, factory)),
            Err(e) => Err(open_error(e, full, || self.their_fingerprint::<T>(&name))),
        }
    }

    /// The camera-frame service: `[u8]` pixels with a [`CameraFrameHeader`] user header.
    fn frame_service(&self) -> Result<(String, FrameFactory), BusError> {
        let spec = &crate::catalogue::CAMERA_FRAMES;
        let full = self.service_name(spec.name, None);
        let service_err = |detail: String| BusError::Service {
            service: full.clone(),
            detail,
        };
        let name = ServiceName::new(&full).map_err(|e| service_err(format!("{e:?}")))?;
        let verifier = fingerprint_verifier().map_err(|e| service_err(e.to_string()))?;
        let result = self
            .node
            .service_builder(&name)
            .publish_subscribe::<[u8]>()
            .user_header::<CameraFrameHeader>()
            .history_size(spec.history)
            .subscriber_max_buffer_size(spec.subscriber_buffer.max(spec.history))
            .max_publishers(spec.max_publishers)
            .max_subscribers(spec.max_subscribers)
            .enable_safe_overflow(spec.overflow == Overflow::DropOldest)
            .open_or_create_with_attributes(&verifier);
        match result {
            Ok(factory) => Ok((full, factory)),
            Err(e) => Err(open_error(e, full, || "unknown".to_owned())),
        }
    }

    /// A publisher of camera frames of at most `max_bytes` pixels.
    pub fn frame_publisher(
        &self,
        max_bytes: usize,
    ) -> Result<Publisher<ipc::Service, [u8], CameraFrameHeader>, BusError> {
        let (full, factory) = self.frame_service()?;
        factory
            .publisher_builder()
            .initial_max_slice_len(max_bytes)
            .create()
            .map_err(port_error(full, "publisher"))
    }

    /// A subscriber of camera frames.
    pub fn frame_subscriber(
        &self,
    ) -> Result<Subscriber<ipc::Service, [u8], CameraFrameHeader>, BusError> {
        let (full, factory) = self.frame_service()?;
        factory
            .subscriber_builder()
            .create()
            .map_err(port_error(full, "subscriber"))
    }

    /// Reads the fingerprint attribute of an existing service, for the error message.
    fn their_fingerprint<T: Debug + ZeroCopySend + 'static>(&self, name: &ServiceName) -> String {
        let Ok(factory) = self
            .node
            .service_builder(name)
            .publish_subscribe::<T>()
            .open()
        else {
            return "unknown".to_owned();
        };
        let Ok(key) = AttributeKey::new(FINGERPRINT_KEY.as_bytes()) else {
            return "unknown".to_owned();
        };
        factory
            .attributes()
            .key_value(&key, 0)
            .map(|v| v.to_string())
            .unwrap_or_else(|| "none".to_owned())
    }

    /// A publisher on a catalogue service.
    pub fn publisher<T: Debug + ZeroCopySend + 'static>(
        &self,
        spec: &ServiceSpec,
    ) -> Result<Publisher<ipc::Service, T, ()>, BusError> {
        self.publisher_at(spec, None)
    }

    /// A publisher on a catalogue service with a run-time suffix (e.g. a CAN bus name).
    ///
    /// On an [`Overflow::FailSender`] service a send to a full subscriber retries for up to
    /// its `wait_ns`, then returns `SendError::UnableToDeliver` (the sample is not
    /// delivered); `Ok(n)` counts the subscribers that got it. When the service's publishers
    /// are all taken, the error names the processes holding them.
    pub fn publisher_at<T: Debug + ZeroCopySend + 'static>(
        &self,
        spec: &ServiceSpec,
        suffix: Option<&str>,
    ) -> Result<Publisher<ipc::Service, T, ()>, BusError> {
        let (full, factory) = self.pubsub::<T>(spec, suffix)?;
        let create = || {
            let builder = factory.publisher_builder();
            match spec.overflow {
                Overflow::DropOldest => builder.create(),
                Overflow::FailSender { wait_ns } => builder
                    .set_backpressure_handler(move |info: &BackpressureInfo| {
                        if info.elapsed_time.as_nanos() < u128::from(wait_ns) {
                            BackpressureAction::Retry
                        } else {
                            BackpressureAction::DiscardDataAndFail
                        }
                    })
                    .create(),
            }
        };
        match create() {
            Err(PublisherCreateError::ExceedsMaxSupportedPublishers) => {
                // A dead process's port counts until its resources are removed.
                if remove_stale_nodes(self.node.config()) > 0
                    && let Ok(p) = create()
                {
                    return Ok(p);
                }
                let mut nodes = Vec::new();
                factory.dynamic_config().list_publishers(|d| {
                    nodes.push(d.node_id);
                    CallbackProgression::Continue
                });
                Err(BusError::Held {
                    service: full,
                    port: "publisher",
                    max: spec.max_publishers,
                    holders: describe_nodes(self.node.config(), &nodes),
                })
            }
            other => other.map_err(port_error(full, "publisher")),
        }
    }

    /// A subscriber on a catalogue service.
    pub fn subscriber<T: Debug + ZeroCopySend + 'static>(
        &self,
        spec: &ServiceSpec,
    ) -> Result<Subscriber<ipc::Service, T, ()>, BusError> {
        self.subscriber_at(spec, None)
    }

    /// A subscriber on a catalogue service with a run-time suffix. When the service's
    /// subscribers are all taken, the error names the processes holding them.
    pub fn subscriber_at<T: Debug + ZeroCopySend + 'static>(
        &self,
        spec: &ServiceSpec,
        suffix: Option<&str>,
    ) -> Result<Subscriber<ipc::Service, T, ()>, BusError> {
        let (full, factory) = self.pubsub::<T>(spec, suffix)?;
        let create = || factory.subscriber_builder().create();
        match create() {
            Err(SubscriberCreateError::ExceedsMaxSupportedSubscribers) => {
                if remove_stale_nodes(self.node.config()) > 0
                    && let Ok(s) = create()
                {
                    return Ok(s);
                }
                let mut nodes = Vec::new();
                factory.dynamic_config().list_subscribers(|d| {
                    nodes.push(d.node_id);
                    CallbackProgression::Continue
                });
                Err(BusError::Held {
                    service: full,
                    port: "subscriber",
                    max: spec.max_subscribers,
                    holders: describe_nodes(self.node.config(), &nodes),
                })
            }
            other => other.map_err(port_error(full, "subscriber")),
        }
    }

    fn event(
        &self,
        spec: &EventSpec,
    ) -> Result<
        (
            String,
            iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
        ),
        BusError,
    > {
        let full = self.service_name(spec.name, None);
        let service_err = |detail: String| BusError::Service {
            service: full.clone(),
            detail,
        };
        let name = ServiceName::new(&full).map_err(|e| service_err(format!("{e:?}")))?;
        let verifier = fingerprint_verifier().map_err(|e| service_err(e.to_string()))?;
        let result = self
            .node
            .service_builder(&name)
            .event()
            .max_notifiers(spec.max_notifiers)
            .max_listeners(spec.max_listeners)
            .open_or_create_with_attributes(&verifier);
        match result {
            Ok(factory) => Ok((full, factory)),
            Err(EventOpenOrCreateError::EventOpenError(EventOpenError::IncompatibleAttributes)) => {
                Err(BusError::SchemaMismatch {
                    service: full,
                    ours: fingerprint_hex(SCHEMA_FINGERPRINT),
                    theirs: "another".to_owned(),
                })
            }
            Err(e) => Err(service_err(format!("{e:?}"))),
        }
    }

    /// A notifier on an event service.
    pub fn notifier(&self, spec: &EventSpec) -> Result<Notifier<ipc::Service>, BusError> {
        let (full, factory) = self.event(spec)?;
        factory
            .notifier_builder()
            .create()
            .map_err(port_error(full, "notifier"))
    }

    /// A listener on an event service.
    pub fn listener(&self, spec: &EventSpec) -> Result<Listener<ipc::Service>, BusError> {
        let (full, factory) = self.event(spec)?;
        factory
            .listener_builder()
            .create()
            .map_err(port_error(full, "listener"))
    }
}

fn fingerprint_verifier() -> Result<AttributeVerifier, BusError> {
    let bad = |what: &str| BusError::Service {
        service: "(attributes)".to_owned(),
        detail: format!("cannot build the schema attribute: {what}"),
    };
    let key = AttributeKey::new(FINGERPRINT_KEY.as_bytes()).map_err(|e| bad(&format!("{e:?}")))?;
    let value = AttributeValue::new(fingerprint_hex(SCHEMA_FINGERPRINT).as_bytes())
        .map_err(|e| bad(&format!("{e:?}")))?;
    AttributeVerifier::new()
        .require(&key, &value)
        .map_err(|e| bad(&e.to_string()))
}

/// Removes the resources of every node whose process died; returns how many were removed.
/// Failures are ignored on purpose: a node another process is cleaning is not ours to fix.
pub fn remove_stale_nodes(config: &Config) -> usize {
    let mut dead = Vec::new();
    let _ = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    });
    dead.into_iter()
        .filter(|view| view.clone().try_remove_stale_resources().is_ok())
        .count()
}

/// Who the nodes `ids` are, for an error message: `process 4242 (cell-controller, node
/// "cell-controller")` for each, found in iceoryx2's node listing (the process id alone when
/// the node is not listed as alive).
pub fn describe_nodes(config: &Config, ids: &[UniqueNodeId]) -> String {
    let mut out: Vec<String> = Vec::new();
    for id in ids {
        let mut found = None;
        let _ = Node::<ipc::Service>::list(config, |state| {
            if let NodeState::Alive(view) = &state
                && view.id() == id
            {
                found = view.details().as_ref().map(|d| {
                    format!(
                        "process {} ({}, node {:?})",
                        d.process_id().value(),
                        String::from_utf8_lossy(d.executable().as_bytes()),
                        d.name().as_str()
                    )
                });
                return CallbackProgression::Stop;
            }
            CallbackProgression::Continue
        });
        let text = found.unwrap_or_else(|| match id.pid::<ipc::Service>() {
            Ok(pid) => format!("process {}", pid.value()),
            Err(_) => format!("node {id}"),
        });
        if !out.contains(&text) {
            out.push(text);
        }
    }
    if out.is_empty() {
        "another process".to_owned()
    } else {
        out.join(" and ")
    }
}

/// The port factory of the camera-frame service.
type FrameFactory = iceoryx2::service::port_factory::publish_subscribe::PortFactory<
    ipc::Service,
    [u8],
    CameraFrameHeader,
>;

/// The error of opening or creating a service, with the schema and type mismatches named.
fn open_error(
    e: PublishSubscribeOpenOrCreateError,
    service: String,
    theirs: impl FnOnce() -> String,
) -> BusError {
    match e {
        PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
            PublishSubscribeOpenError::IncompatibleAttributes,
        ) => BusError::SchemaMismatch {
            theirs: theirs(),
            service,
            ours: fingerprint_hex(SCHEMA_FINGERPRINT),
        },
        PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
            PublishSubscribeOpenError::IncompatibleTypes,
        ) => BusError::TypeMismatch { service },
        e => BusError::Service {
            service,
            detail: format!("{e:?}"),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::catalogue::MOTION_REQUESTS;
    use crate::messages::MotionRequest;
    use iceoryx2::port::SendError;

    fn instance(tag: &str) -> String {
        format!("bustest{tag}{}", std::process::id())
    }

    #[test]
    fn a_full_request_queue_fails_at_the_sender_and_overwrites_nothing() {
        let instance = instance("full");
        let a = CellBus::open(&instance, "writer").unwrap();
        let b = CellBus::open(&instance, "reader").unwrap();
        let publisher = a.publisher::<MotionRequest>(&MOTION_REQUESTS).unwrap();
        let subscriber = b.subscriber::<MotionRequest>(&MOTION_REQUESTS).unwrap();
        let request = |id| MotionRequest {
            request_id: id,
            ..MotionRequest::default()
        };
        for id in 1..=MOTION_REQUESTS.subscriber_buffer as u64 {
            assert_eq!(publisher.send_copy(request(id)), Ok(1), "request {id}");
        }
        // The reader reads nothing: the next send retries for the catalogue's wait, then
        // fails at the sender instead of evicting request 1.
        assert_eq!(
            publisher.send_copy(request(99)),
            Err(SendError::UnableToDeliver)
        );
        let mut got = Vec::new();
        while let Some(r) = subscriber.receive().unwrap() {
            got.push(r.request_id);
        }
        let sent: Vec<u64> = (1..=MOTION_REQUESTS.subscriber_buffer as u64).collect();
        assert_eq!(
            got, sent,
            "every queued request arrives, in order, none evicted"
        );
        // Room again: sends go through.
        assert_eq!(publisher.send_copy(request(100)), Ok(1));
    }

    #[test]
    fn a_second_writer_or_reader_is_refused_naming_the_holder() {
        let instance = instance("held");
        let first = CellBus::open(&instance, "first-supervisor").unwrap();
        let _publisher = first.publisher::<MotionRequest>(&MOTION_REQUESTS).unwrap();
        let _subscriber = first.subscriber::<MotionRequest>(&MOTION_REQUESTS).unwrap();
        let second = CellBus::open(&instance, "second").unwrap();
        let pid = std::process::id().to_string();
        for (port, err) in [
            (
                "publisher",
                second
                    .publisher::<MotionRequest>(&MOTION_REQUESTS)
                    .map(|_| ())
                    .unwrap_err(),
            ),
            (
                "subscriber",
                second
                    .subscriber::<MotionRequest>(&MOTION_REQUESTS)
                    .map(|_| ())
                    .unwrap_err(),
            ),
        ] {
            assert!(matches!(err, BusError::Held { .. }), "{err:?}");
            let text = err.to_string();
            println!("{text}");
            for want in [
                port,
                "controller/requests",
                &format!("process {pid}"),
                "\"first-supervisor\"",
            ] {
                assert!(text.contains(want), "{port}: {text:?} lacks {want:?}");
            }
        }
    }
}
