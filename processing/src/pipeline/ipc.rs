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
use mobiscan_shared::ipc::{self as shared_ipc, IpcOpenError, scoped};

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
    /// The node or a service could not be opened or created (often: the
    /// other side created it with different QoS or types).
    #[error(transparent)]
    Open(#[from] IpcOpenError),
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

/// Opens or creates the frames service with the contract's QoS
/// ([`mobiscan_shared::ipc::frames_service`], the one definition both
/// processes use).
///
/// # Errors
/// [`IpcError::Open`] naming the service.
pub fn open_frames_service<S: Service>(
    node: &Node<S>,
    name: &str,
) -> Result<PubSubFactory<S, [ScanPoint], FrameHeader>, IpcError> {
    Ok(shared_ipc::frames_service(node, name)?)
}

/// Opens or creates the mission-events service with the contract's QoS
/// ([`mobiscan_shared::ipc::events_service_named`]).
///
/// # Errors
/// [`IpcError::Open`] naming the service.
pub fn open_events_service<S: Service>(
    node: &Node<S>,
    name: &str,
) -> Result<PubSubFactory<S, MissionEvent, ()>, IpcError> {
    Ok(shared_ipc::events_service_named(node, name)?)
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
        // Signal handling off: serve handles SIGINT/SIGTERM itself (write
        // the fused cloud, then exit).
        let (node, cleanup) = shared_ipc::open_node::<IpcService>(&format!(
            "processing-serve-{}",
            std::process::id()
        ))?;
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
