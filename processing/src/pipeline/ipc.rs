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
//! Waiting: rt-control's scanner thread notifies the frames event service
//! (same name as the frames service) after each delivered frame;
//! [`FrameReceiver::wait_for_frames`] sleeps on it in the kernel with a
//! bounded timeout instead of polling, so the receiver neither burns a core
//! nor sleeps through a frame.
//!
//! On start the receiver removes the stale resources of dead nodes (a
//! `processing serve` killed with `kill -9` leaves its node and
//! subscriber registered), so a restarted serve reconnects cleanly.
//!
//! ```no_run
//! use mobiscan_processing::pipeline::ipc::{FrameReceiver, ServiceNames};
//! let rx = FrameReceiver::try_open(&ServiceNames::default()).unwrap();
//! loop {
//!     // Sleeps until rt-control signals a frame (at most 10 ms).
//!     rx.wait_for_frames(std::time::Duration::from_millis(10)).unwrap();
//!     while let Some(frame) = rx.receive_frame().unwrap() {
//!         println!("frame {} with {} points", frame.user_header().frame_id, frame.len());
//!     }
//! }
//! ```

use iceoryx2::node::CleanupState;
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use mobiscan_shared::frame::{FrameHeader, MissionEvent, ScanPoint, service};
use mobiscan_shared::ipc::{self as shared_ipc, IpcOpenError, scoped};

use super::FrameData;
use std::time::Duration;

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
            frames: mobiscan_shared::ipc::under_prefix(prefix, service::FRAMES),
            events: mobiscan_shared::ipc::under_prefix(prefix, service::MISSION_EVENTS),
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
    /// Woken by rt-control's notifier after each delivered frame.
    frames_listener: Listener<IpcService>,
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
        // Events and the wake-up listener first, the frames subscriber
        // last: whoever sees this subscriber on the frames service (a
        // publisher waiting for it) can rely on the rest being there.
        let events_service = open_events_service(&node, &names.events)?;
        let events = events_service
            .subscriber_builder()
            .create()
            .map_err(|e| IpcError::Port {
                port: "subscriber",
                service: names.events.clone(),
                cause: e.to_string(),
            })?;
        let frames_listener = shared_ipc::frames_event_service(&node, &names.frames)?
            .listener_builder()
            .create()
            .map_err(|e| IpcError::Port {
                port: "listener",
                service: names.frames.clone(),
                cause: e.to_string(),
            })?;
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
        Ok(Self {
            names: names.clone(),
            frames,
            frames_listener,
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

    /// Sleeps in the kernel until rt-control signals a new frame or
    /// `timeout` passes, returning at once when frames are already
    /// waiting: `true` when there is something to receive. A bounded
    /// timeout keeps the caller's other duties (mission events, which are
    /// not signalled, and its stop flag) on a short leash; a signal
    /// (SIGTERM) ends the wait early.
    ///
    /// No frame can be missed between the check and the wait: the
    /// notification for a frame is sent after the frame, and stays pending
    /// in the listener until collected.
    ///
    /// # Errors
    /// [`IpcError::Receive`] when the subscriber lost its connection or
    /// the wait itself failed.
    pub fn wait_for_frames(&self, timeout: Duration) -> Result<bool, IpcError> {
        let err = |cause: String| IpcError::Receive {
            service: self.names.frames.clone(),
            cause,
        };
        if self
            .frames
            .has_samples()
            .map_err(|e| err(format!("{e:?}")))?
        {
            return Ok(true);
        }
        match self.frames_listener.timed_wait(|_| {}, timeout) {
            Ok(_) => {}
            Err(ListenerWaitError::InterruptSignal) => return Ok(false),
            Err(e) => return Err(err(format!("{e:?}"))),
        }
        self.frames.has_samples().map_err(|e| err(format!("{e:?}")))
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
