//! Opening the iceoryx2 services of the frame contract with the one set of
//! QoS both processes must agree on (feature `ipc`). rt-control publishes,
//! processing subscribes; both call these functions so a mismatch in
//! buffer sizes or overflow policy cannot happen.
//!
//! - [`node`] (and [`open_node`], generic over the service flavour, which
//!   also reports what it cleaned): a node with iceoryx2's own signal
//!   handling off (the processes handle SIGINT/SIGTERM themselves) after
//!   removing the stale resources of dead nodes (a `kill -9`ed peer), so a
//!   restarted process reconnects.
//! - [`frames_service`] (`[ScanPoint]` slice + [`FrameHeader`] user header),
//!   [`lidar_service`], [`state_service`], [`events_service`] (all generic
//!   over the flavour: rt-control uses plain `ipc`, processing the
//!   thread-safe `ipc_threadsafe`, which shares the wire layout).
//!
//! ```
//! use mobiscan_shared::ipc;
//! use mobiscan_shared::frame::{FrameHeader, ScanPoint, MAX_POINTS};
//! let node = ipc::node("mobiscan-ipc-doc").unwrap();
//! let svc = ipc::frames_service(&node, "mobiscan/doc/frames").unwrap();
//! let publisher = svc.publisher_builder().initial_max_slice_len(MAX_POINTS).create().unwrap();
//! let subscriber = svc.subscriber_builder().create().unwrap();
//! let mut sample = publisher.loan_slice_uninit(2).unwrap();
//! sample.user_header_mut().frame_id = 9;
//! let sample = sample.write_from_fn(|i| ScanPoint { intensity: i as u16, ..ScanPoint::default() });
//! sample.send().unwrap();
//! let got = subscriber.receive().unwrap().unwrap();
//! assert_eq!(got.user_header().frame_id, 9);
//! assert_eq!(got.payload()[1].intensity, 1);
//! ```

use crate::frame::{
    FrameHeader, LidarScanMsg, MAX_POINTS, MissionEvent, RobotState, ScanPoint, service,
};
use iceoryx2::node::CleanupState;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::{EventOpenError, EventOpenOrCreateError};
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use std::time::{Duration, Instant};

/// How long opening a service waits while its last user is tearing it
/// down (a process that just exited: its service is "marked for
/// destruction" for a moment, and opening it then fails).
pub const SERVICE_SETTLE_TIMEOUT: Duration = Duration::from_secs(5);

/// Opening failures that pass by themselves.
trait Transient {
    fn is_transient(&self) -> bool;
}

impl Transient for PublishSubscribeOpenOrCreateError {
    fn is_transient(&self) -> bool {
        matches!(
            self,
            Self::SystemInFlux
                | Self::PublishSubscribeOpenError(
                    PublishSubscribeOpenError::IsMarkedForDestruction
                )
        )
    }
}

impl Transient for EventOpenOrCreateError {
    fn is_transient(&self) -> bool {
        matches!(
            self,
            Self::SystemInFlux | Self::EventOpenError(EventOpenError::IsMarkedForDestruction)
        )
    }
}

/// Runs `open` until it succeeds, fails for good, or the service stayed
/// in transition for [`SERVICE_SETTLE_TIMEOUT`].
fn open_settled<T, E: Transient + std::fmt::Display>(
    name: &str,
    mut open: impl FnMut() -> Result<T, E>,
) -> Result<T, IpcOpenError> {
    let start = Instant::now();
    loop {
        match open() {
            Ok(v) => return Ok(v),
            Err(e) if e.is_transient() && start.elapsed() < SERVICE_SETTLE_TIMEOUT => {
                std::thread::sleep(Duration::from_millis(10));
            }
            Err(e) => {
                return Err(IpcOpenError::Service {
                    name: name.to_string(),
                    msg: e.to_string(),
                });
            }
        }
    }
}

/// The iceoryx2 service flavour used (inter-process, one thread per port).
pub type Ipc = ipc::Service;

/// The frames service.
pub type FramesService<S = Ipc> =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<S, [ScanPoint], FrameHeader>;
/// The event service beside a publish-subscribe service (same name,
/// other messaging pattern): the publisher notifies after each send so a
/// subscriber can sleep in the kernel until a sample is there.
pub type EventService<S = Ipc> = iceoryx2::service::port_factory::event::PortFactory<S>;
/// A small single-value service.
pub type ValueService<T, S = Ipc> =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<S, T, ()>;

/// Why a node or service could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum IpcOpenError {
    /// The node could not be created.
    #[error("iceoryx2 node {name}: {msg}")]
    Node {
        /// Node name.
        name: String,
        /// The cause.
        msg: String,
    },
    /// The service could not be opened or created (e.g. a peer created it
    /// with other settings).
    #[error("iceoryx2 service {name}: {msg}")]
    Service {
        /// Service name.
        name: String,
        /// The cause.
        msg: String,
    },
}

/// Creates a node named `name` after cleaning up dead nodes' resources.
///
/// # Errors
/// [`IpcOpenError::Node`].
pub fn node(name: &str) -> Result<Node<Ipc>, IpcOpenError> {
    open_node::<Ipc>(name).map(|(node, _)| node)
}

/// [`node`] for any service flavour `S`, with what the cleanup of dead
/// nodes did.
///
/// # Errors
/// [`IpcOpenError::Node`].
pub fn open_node<S: Service>(name: &str) -> Result<(Node<S>, CleanupState), IpcOpenError> {
    let err = |msg: String| IpcOpenError::Node {
        name: name.to_string(),
        msg,
    };
    let node_name = NodeName::new(name).map_err(|e| err(format!("{e:?}")))?;
    // iceoryx2's default configuration cleans dead nodes inside
    // `NodeBuilder::create` and discards the count, so an explicit cleanup
    // afterwards always reported 0 after a `kill -9`. Switch that off and
    // do the cleanup here, where its result is kept.
    let mut config = Config::global_config().clone();
    config.global.node.cleanup_dead_nodes_on_creation = false;
    if let Some(root) = root_override() {
        let path = Path::new(root.as_bytes())
            .map_err(|e| err(format!("{ROOT_ENV}={root:?} is not a usable path: {e:?}")))?;
        config.global.set_root_path(&path);
    }
    let node = NodeBuilder::new()
        .name(&node_name)
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<S>()
        .map_err(|e| err(e.to_string()))?;
    // A peer killed with -9 leaves its ports in the services; remove them
    // so the connection counts and queues are those of live processes.
    let cleanup = node.try_cleanup_dead_nodes();
    Ok((node, cleanup))
}

/// Environment variable that moves iceoryx2's registry (nodes, service
/// descriptions) from `/tmp/iceoryx2/` to another directory. iceoryx2 lets
/// only the registry's owner use it, so a second user on one machine (a CI
/// run as an unprivileged user after root's tests) needs its own.
pub const ROOT_ENV: &str = "MOBISCAN_IPC_ROOT";

/// iceoryx2's default registry directory.
pub const DEFAULT_ROOT: &str = "/tmp/iceoryx2/";

/// The directory from [`ROOT_ENV`], with the trailing `/` iceoryx2 expects.
fn root_override() -> Option<String> {
    match std::env::var(ROOT_ENV) {
        Ok(r) if !r.is_empty() => Some(if r.ends_with('/') { r } else { format!("{r}/") }),
        _ => None,
    }
}

/// The registry directory the processes use: [`ROOT_ENV`] or
/// [`DEFAULT_ROOT`].
pub fn root_dir() -> std::path::PathBuf {
    std::path::PathBuf::from(root_override().unwrap_or_else(|| DEFAULT_ROOT.to_string()))
}

/// Environment variable that prefixes every service name (`PREFIX/name`):
/// lets several independent rt-control/processing pairs (tests, benches)
/// share one machine. Both processes read it through [`scoped`].
pub const PREFIX_ENV: &str = "MOBISCAN_IPC_PREFIX";

/// `name` under the prefix from [`PREFIX_ENV`], or `name` unchanged.
pub fn scoped(name: &str) -> String {
    under_prefix(&std::env::var(PREFIX_ENV).unwrap_or_default(), name)
}

/// `name` under `prefix` (`prefix/name`), or `name` unchanged when `prefix`
/// is empty: the one rule for service names, whether the prefix comes from
/// [`PREFIX_ENV`] or from a command line.
pub fn under_prefix(prefix: &str, name: &str) -> String {
    if prefix.is_empty() {
        name.to_string()
    } else {
        format!("{prefix}/{name}")
    }
}

fn service_name(name: &str) -> Result<ServiceName, IpcOpenError> {
    ServiceName::new(name).map_err(|e| IpcOpenError::Service {
        name: name.to_string(),
        msg: format!("{e:?}"),
    })
}

/// Samples in the frames publisher's shared-memory pool: iceoryx2 0.10
/// sizes it (`required_amount_of_samples_per_data_segment`) so that every
/// subscriber can have a full queue and its whole borrow limit at once,
/// plus the publisher's own loans, so a loan never fails for lack of
/// samples: `subscribers × (buffer + borrowed) + history + loaned`.
pub const fn frames_pool_samples() -> usize {
    service::FRAMES_MAX_SUBSCRIBERS
        * (service::FRAMES_SUBSCRIBER_BUFFER + service::FRAMES_MAX_BORROWED)
        + service::FRAMES_HISTORY
        + service::FRAMES_MAX_LOANED
        + 1
}

/// Bytes of that pool (one full frame per sample: the user header and
/// [`MAX_POINTS`] points, 65 720 bytes, ignoring iceoryx2's own small
/// chunk header and alignment): 1649 samples, about 108 MB of shared
/// memory, locked in RAM with rt-control's `mlockall`.
///
/// ```
/// use mobiscan_shared::ipc::{frames_pool_bytes, frames_pool_samples};
/// assert_eq!(frames_pool_samples(), 1649);
/// assert!(frames_pool_bytes() < 120_000_000);
/// ```
pub const fn frames_pool_bytes() -> usize {
    frames_pool_samples() * (size_of::<FrameHeader>() + MAX_POINTS * size_of::<ScanPoint>())
}

/// Opens or creates the frames service `name` (normally
/// `&scoped(service::FRAMES)`).
///
/// # Errors
/// [`IpcOpenError::Service`].
pub fn frames_service<S: Service>(
    node: &Node<S>,
    name: &str,
) -> Result<FramesService<S>, IpcOpenError> {
    let service_name = service_name(name)?;
    open_settled(name, || {
        node.service_builder(&service_name)
            .publish_subscribe::<[ScanPoint]>()
            .user_header::<FrameHeader>()
            .enable_safe_overflow(service::SAFE_OVERFLOW)
            .subscriber_max_buffer_size(service::FRAMES_SUBSCRIBER_BUFFER)
            .subscriber_max_borrowed_samples(service::FRAMES_MAX_BORROWED)
            .history_size(service::FRAMES_HISTORY)
            .max_subscribers(service::FRAMES_MAX_SUBSCRIBERS)
            .max_publishers(service::MAX_PUBLISHERS)
            .max_nodes(service::MAX_NODES)
            .open_or_create()
    })
}

/// Opens or creates the event service that signals new frames on the
/// frames service `name` (the same name; iceoryx2 keeps messaging
/// patterns apart). rt-control's scanner thread notifies after every
/// delivered frame; `processing serve` waits on it with a bounded timeout.
///
/// # Errors
/// [`IpcOpenError::Service`].
pub fn frames_event_service<S: Service>(
    node: &Node<S>,
    name: &str,
) -> Result<EventService<S>, IpcOpenError> {
    let service_name = service_name(name)?;
    open_settled(name, || {
        node.service_builder(&service_name)
            .event()
            .max_notifiers(service::MAX_PUBLISHERS)
            .max_listeners(service::MAX_SUBSCRIBERS)
            .max_nodes(service::MAX_NODES)
            .open_or_create()
    })
}

fn value_service<T: std::fmt::Debug + ZeroCopySend + 'static, S: Service>(
    node: &Node<S>,
    name: &str,
) -> Result<ValueService<T, S>, IpcOpenError> {
    let service_name = service_name(name)?;
    open_settled(name, || {
        node.service_builder(&service_name)
            .publish_subscribe::<T>()
            .enable_safe_overflow(service::SAFE_OVERFLOW)
            .subscriber_max_buffer_size(service::SMALL_SUBSCRIBER_BUFFER)
            .history_size(0)
            .max_subscribers(service::MAX_SUBSCRIBERS)
            .max_publishers(service::MAX_PUBLISHERS)
            .max_nodes(service::MAX_NODES)
            .open_or_create()
    })
}

/// Opens or creates the LiDAR service ([`service::LIDAR`], [`scoped`]).
///
/// # Errors
/// [`IpcOpenError::Service`].
pub fn lidar_service<S: Service>(
    node: &Node<S>,
) -> Result<ValueService<LidarScanMsg, S>, IpcOpenError> {
    value_service(node, &scoped(service::LIDAR))
}

/// Opens or creates the robot-state service ([`service::ROBOT_STATE`], [`scoped`]).
///
/// # Errors
/// [`IpcOpenError::Service`].
pub fn state_service<S: Service>(
    node: &Node<S>,
) -> Result<ValueService<RobotState, S>, IpcOpenError> {
    value_service(node, &scoped(service::ROBOT_STATE))
}

/// Opens or creates the mission-event service ([`service::MISSION_EVENTS`], [`scoped`]).
///
/// # Errors
/// [`IpcOpenError::Service`].
pub fn events_service<S: Service>(
    node: &Node<S>,
) -> Result<ValueService<MissionEvent, S>, IpcOpenError> {
    events_service_named(node, &scoped(service::MISSION_EVENTS))
}

/// The mission-event service under an explicit `name`.
///
/// # Errors
/// [`IpcOpenError::Service`].
pub fn events_service_named<S: Service>(
    node: &Node<S>,
    name: &str,
) -> Result<ValueService<MissionEvent, S>, IpcOpenError> {
    value_service(node, name)
}
