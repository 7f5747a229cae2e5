//! The live source: scanner frames and mission events from iceoryx2 shared
//! memory, with the service names and QoS from
//! [`mobiscan_shared::frame::service`].
//!
//! Frames are read in place: a [`FrameSample`] *is* the shared-memory
//! slice plus its [`FrameHeader`] user header, handed through the pipeline
//! without a copy and released (returned to rt-control's pool) as soon as
//! the transform stage has turned it into world voxels. The thread-safe
//! iceoryx2 service flavour is used so samples can move between the stage
//! threads; it shares the wire layout with the plain `ipc` flavour a
//! publisher may use.
//!
//! On start the receiver removes the stale resources of dead nodes (a
//! `processing serve` killed with `kill -9` leaves its node and
//! subscriber registered), so a restarted serve reconnects cleanly.
//!
//! ```no_run
//! use mobiscan_processing::pipeline::ipc::{FrameReceiver, ServiceNames};
//! let rx = FrameReceiver::try_open(&ServiceNames::default()).unwrap();
//! while let Some(frame) = rx.receive_frame().unwrap() {
//!     println!("frame {} with {} points", frame.user_header().frame_id, frame.len());
//! }
//! ```

use iceoryx2::node::CleanupState;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use mobiscan_shared::frame::{FrameHeader, MissionEvent, ScanPoint, service};
use mobiscan_shared::ipc::scoped;

use super::FrameData;

/// The iceoryx2 service flavour used here (samples are `Send`).
pub type IpcService = ipc_threadsafe::Service;

/// One live frame in shared memory.
pub type FrameSample = Sample<IpcService, [ScanPoint], FrameHeader>;

impl FrameData for FrameSample {
    fn header(&self) -> &FrameHeader {
        self.user_header()
    }
    fn points(&self) -> &[ScanPoint] {
        self
    }
}

/// Service names (overridable so tests and benchmarks can run side by side).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    /// Frames.
    pub frames: String,
    /// Mission events.
    pub events: String,
}

impl Default for ServiceNames {
    /// The contract's names under the `MOBISCAN_IPC_PREFIX` environment
    /// prefix ([`mobiscan_shared::ipc::scoped`]), as rt-control opens them.
    fn default() -> Self {
        Self {
            frames: scoped(service::FRAMES),
            events: scoped(service::MISSION_EVENTS),
        }
    }
}

impl ServiceNames {
    /// The contract's names with `prefix/` in front (empty prefix: the
    /// [`Default`], which honours `MOBISCAN_IPC_PREFIX`).
    pub fn with_prefix(prefix: &str) -> Self {
        if prefix.is_empty() {
            return Self::default();
        }
        Self {
            frames: format!("{prefix}/{}", service::FRAMES),
            events: format!("{prefix}/{}", service::MISSION_EVENTS),
        }
    }
}

/// Opening or reading the shared-memory services failed.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    /// A service name iceoryx2 does not accept.
    #[error("iceoryx2 service name `{0}` is not valid")]
    Name(String),
    /// The node could not be created.
    #[error("cannot create iceoryx2 node: {0}")]
    Node(String),
    /// A service could not be opened or created (often: the other side
    /// created it with different QoS or types).
    #[error("cannot open iceoryx2 service `{service}`: {cause}")]
    Service {
        /// Name.
        service: String,
        /// iceoryx2's reason.
        cause: String,
    },
    /// A port could not be created.
    #[error("cannot create iceoryx2 {port} on `{service}`: {cause}")]
    Port {
        /// Subscriber/publisher.
        port: &'static str,
        /// Name.
        service: String,
        /// iceoryx2's reason.
        cause: String,
    },
    /// Receiving failed.
    #[error("iceoryx2 receive on `{service}` failed: {cause}")]
    Receive {
        /// Name.
        service: String,
        /// iceoryx2's reason.
        cause: String,
    },
}

/// Creates the frames service with the contract's QoS (or opens it).
///
/// # Errors
/// [`IpcError`] naming the service.
pub fn open_frames_service<S: Service>(
    node: &Node<S>,
    name: &str,
) -> Result<PubSubFactory<S, [ScanPoint], FrameHeader>, IpcError> {
    let sn: ServiceName = name.try_into().map_err(|_| IpcError::Name(name.into()))?;
    node.service_builder(&sn)
        .publish_subscribe::<[ScanPoint]>()
        .user_header::<FrameHeader>()
        .subscriber_max_buffer_size(service::FRAMES_SUBSCRIBER_BUFFER)
        .subscriber_max_borrowed_samples(service::FRAMES_MAX_BORROWED)
        .history_size(service::FRAMES_HISTORY)
        .max_subscribers(service::MAX_SUBSCRIBERS)
        .max_publishers(service::MAX_PUBLISHERS)
        .max_nodes(service::MAX_NODES)
        .enable_safe_overflow(service::SAFE_OVERFLOW)
        .open_or_create()
        .map_err(|e| IpcError::Service {
            service: name.into(),
            cause: e.to_string(),
        })
}

/// Creates the mission-events service with the contract's QoS (or opens it).
///
/// # Errors
/// [`IpcError`] naming the service.
pub fn open_events_service<S: Service>(
    node: &Node<S>,
    name: &str,
) -> Result<PubSubFactory<S, MissionEvent, ()>, IpcError> {
    let sn: ServiceName = name.try_into().map_err(|_| IpcError::Name(name.into()))?;
    node.service_builder(&sn)
        .publish_subscribe::<MissionEvent>()
        .subscriber_max_buffer_size(service::SMALL_SUBSCRIBER_BUFFER)
        .history_size(0)
        .max_subscribers(service::MAX_SUBSCRIBERS)
        .max_publishers(service::MAX_PUBLISHERS)
        .max_nodes(service::MAX_NODES)
        .enable_safe_overflow(service::SAFE_OVERFLOW)
        .open_or_create()
        .map_err(|e| IpcError::Service {
            service: name.into(),
            cause: e.to_string(),
        })
}

/// The subscriber side used by `processing serve`.
#[derive(Debug)]
pub struct FrameReceiver {
    names: ServiceNames,
    frames: Subscriber<IpcService, [ScanPoint], FrameHeader>,
    events: Subscriber<IpcService, MissionEvent, ()>,
    cleanup: CleanupState,
    // Last: ports must drop before their node.
    _node: Node<IpcService>,
}

impl FrameReceiver {
    /// Creates the node (after removing dead nodes' resources), opens or
    /// creates both services and subscribes.
    ///
    /// # Errors
    /// [`IpcError`].
    pub fn try_open(names: &ServiceNames) -> Result<Self, IpcError> {
        let node = NodeBuilder::new()
            // serve handles SIGINT/SIGTERM itself (write the fused cloud, then exit).
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<IpcService>()
            .map_err(|e| IpcError::Node(e.to_string()))?;
        let cleanup = node.try_cleanup_dead_nodes();
        let frames_service = open_frames_service(&node, &names.frames)?;
        let frames = frames_service
            .subscriber_builder()
            .buffer_size(service::FRAMES_SUBSCRIBER_BUFFER)
            .create()
            .map_err(|e| IpcError::Port {
                port: "subscriber",
                service: names.frames.clone(),
                cause: e.to_string(),
            })?;
        let events_service = open_events_service(&node, &names.events)?;
        let events = events_service
            .subscriber_builder()
            .create()
            .map_err(|e| IpcError::Port {
                port: "subscriber",
                service: names.events.clone(),
                cause: e.to_string(),
            })?;
        Ok(Self {
            names: names.clone(),
            frames,
            events,
            cleanup,
            _node: node,
        })
    }

    /// Dead nodes cleaned up on start (and cleanups that failed).
    pub fn cleanup(&self) -> (u64, u64) {
        (self.cleanup.cleanups, self.cleanup.failed_cleanups)
    }

    /// The next frame, if one is waiting (never blocks).
    ///
    /// # Errors
    /// [`IpcError::Receive`] (e.g. more samples borrowed than the QoS allows).
    pub fn receive_frame(&self) -> Result<Option<FrameSample>, IpcError> {
        self.frames.receive().map_err(|e| IpcError::Receive {
            service: self.names.frames.clone(),
            cause: format!("{e:?}"),
        })
    }

    /// The next mission event, if one is waiting (never blocks).
    ///
    /// # Errors
    /// [`IpcError::Receive`].
    pub fn receive_event(&self) -> Result<Option<MissionEvent>, IpcError> {
        match self.events.receive() {
            Ok(Some(sample)) => Ok(Some(*sample.payload())),
            Ok(None) => Ok(None),
            Err(e) => Err(IpcError::Receive {
                service: self.names.events.clone(),
                cause: format!("{e:?}"),
            }),
        }
    }
}
