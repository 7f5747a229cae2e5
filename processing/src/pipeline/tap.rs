//! The pipeline's world tap: what the live view sees of each frame.
//!
//! The transform stage, which already moves every kept point into the
//! world, copies at most [`TAP_POINTS`] of them (evenly spaced along the
//! line) with the frame's header into a buffer it takes from a fixed pool,
//! and passes it on. A frame the validate stage rejects is tapped with its
//! header only (no points: its pose is not trusted), so the live view still
//! sees the scanner move and the line go dark. The live view therefore
//! shows exactly the points the pipeline fuses, in the world the pipeline
//! computed, and never decides on its own which frames count.
//!
//! Never waits, never allocates: the buffers ([`TAP_QUEUE`] of them, each a
//! fixed-capacity [`heapless::Vec`]) are made by [`world_tap`]; when the
//! reader is behind the pool is empty and the frame is only counted as
//! skipped ([`WorldTap::skipped`]). The pipeline's own work is untouched.
//!
//! ```
//! use mobiscan_processing::pipeline::tap::world_tap;
//! use mobiscan_shared::frame::FrameHeader;
//! use std::time::Duration;
//! let (tap, reader) = world_tap();
//! let header = FrameHeader { frame_id: 7, ..FrameHeader::default() };
//! assert!(tap.offer(&header, &[[1.0, 2.0, 3.0]]));
//! let frame = reader.recv_timeout(Duration::from_secs(1)).unwrap();
//! assert_eq!(frame.header.frame_id, 7);
//! assert_eq!(frame.points_in_world.as_slice(), &[[1.0, 2.0, 3.0]]);
//! reader.recycle(frame);
//! assert_eq!(tap.skipped(), 0);
//! ```

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use crossbeam::channel::{Receiver, RecvTimeoutError, Sender};
use mobiscan_shared::frame::FrameHeader;

/// Most points of one frame handed to the live view.
pub const TAP_POINTS: usize = 512;
/// Frames that may wait for the reader (the pool's size).
pub const TAP_QUEUE: usize = 64;

/// Up to [`TAP_POINTS`] world points, m.
pub type TapPoints = heapless::Vec<[f32; 3], TAP_POINTS>;

/// One frame as the live view gets it.
#[derive(Debug, Clone, Default)]
pub struct TappedFrame {
    /// The frame's header.
    pub header: FrameHeader,
    /// Whether the validate stage passed the frame (its points are then
    /// fused unless the accumulate stage's checks reject it later).
    pub validated: bool,
    /// Evenly spaced kept points of the frame, in the world (empty for a
    /// rejected frame).
    pub points_in_world: TapPoints,
}

/// The writing end, one clone per stage thread that taps.
#[derive(Debug, Clone)]
pub struct WorldTap {
    pool: Receiver<Box<TappedFrame>>,
    frames: Sender<Box<TappedFrame>>,
    skipped: Arc<AtomicU64>,
}

/// The reading end (the live thread).
#[derive(Debug)]
pub struct TapReader {
    frames: Receiver<Box<TappedFrame>>,
    pool: Sender<Box<TappedFrame>>,
}

/// A tap and its reader, with all [`TAP_QUEUE`] buffers made.
pub fn world_tap() -> (WorldTap, TapReader) {
    let (frames_tx, frames_rx) = crossbeam::channel::bounded(TAP_QUEUE);
    let (pool_tx, pool_rx) = crossbeam::channel::bounded(TAP_QUEUE);
    for _ in 0..TAP_QUEUE {
        // The pool has room for exactly TAP_QUEUE buffers.
        let _ = pool_tx.try_send(Box::<TappedFrame>::default());
    }
    (
        WorldTap {
            pool: pool_rx,
            frames: frames_tx,
            skipped: Arc::new(AtomicU64::new(0)),
        },
        TapReader {
            frames: frames_rx,
            pool: pool_tx,
        },
    )
}

/// Every how many kept points one goes to the tap, for `kept` points.
pub(super) fn stride(kept: usize) -> usize {
    kept.div_ceil(TAP_POINTS).max(1)
}

impl WorldTap {
    /// A buffer for one frame, `None` (and the frame counted as skipped)
    /// when the reader is behind.
    pub(super) fn take(&self) -> Option<Box<TappedFrame>> {
        match self.pool.try_recv() {
            Ok(mut frame) => {
                frame.points_in_world.clear();
                Some(frame)
            }
            Err(_) => {
                self.skipped.fetch_add(1, Ordering::Relaxed);
                None
            }
        }
    }

    /// Passes a filled buffer on; `false` when the reader is gone.
    pub(super) fn send(&self, frame: Box<TappedFrame>) -> bool {
        // A full queue cannot happen (as many buffers as slots); only a
        // reader that is gone refuses.
        if self.frames.try_send(frame).is_ok() {
            true
        } else {
            self.skipped.fetch_add(1, Ordering::Relaxed);
            false
        }
    }

    /// The header of a frame the validate stage rejected.
    pub(super) fn rejected(&self, header: &FrameHeader) {
        if let Some(mut frame) = self.take() {
            frame.header = *header;
            frame.validated = false;
            self.send(frame);
        }
    }

    /// Hands a validated frame with these world points (evenly thinned to
    /// [`TAP_POINTS`]) to the reader, as the transform stage does: for a
    /// source of world points other than the pipeline (a test, a tool).
    /// `false` when it was skipped.
    pub fn offer(&self, header: &FrameHeader, points_in_world: &[[f32; 3]]) -> bool {
        let Some(mut frame) = self.take() else {
            return false;
        };
        frame.header = *header;
        frame.validated = true;
        for p in points_in_world
            .iter()
            .step_by(stride(points_in_world.len()))
        {
            // At most TAP_POINTS by the stride.
            let _ = frame.points_in_world.push(*p);
        }
        self.send(frame)
    }

    /// Frames not handed over because the reader was behind (or gone).
    pub fn skipped(&self) -> u64 {
        self.skipped.load(Ordering::Relaxed)
    }
}

impl TapReader {
    /// The next frame, waiting at most `timeout`.
    ///
    /// # Errors
    /// Timed out, or every [`WorldTap`] is gone.
    pub fn recv_timeout(&self, timeout: Duration) -> Result<Box<TappedFrame>, RecvTimeoutError> {
        self.frames.recv_timeout(timeout)
    }

    /// The next frame if one is waiting.
    pub fn try_recv(&self) -> Option<Box<TappedFrame>> {
        self.frames.try_recv().ok()
    }

    /// Gives a read frame's buffer back to the pool.
    pub fn recycle(&self, frame: Box<TappedFrame>) {
        // Room for every buffer there is.
        let _ = self.pool.try_send(frame);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_behind_reader_costs_skips_not_waits() {
        let (tap, reader) = world_tap();
        let h = FrameHeader::default();
        for _ in 0..TAP_QUEUE {
            assert!(tap.offer(&h, &[[0.0; 3]]));
        }
        assert!(!tap.offer(&h, &[[0.0; 3]]));
        assert_eq!(tap.skipped(), 1);
        let frame = reader.try_recv().unwrap();
        reader.recycle(frame);
        assert!(tap.offer(&h, &[[0.0; 3]]));
        drop(reader);
        // The reader is gone: still no wait, counted.
        assert!(!tap.offer(&h, &[[0.0; 3]]));
    }

    #[test]
    fn thinning_keeps_the_ends_spread_and_the_bound() {
        let (tap, reader) = world_tap();
        let points: Vec<[f32; 3]> = (0..2000).map(|i| [i as f32, 0.0, 0.0]).collect();
        assert!(tap.offer(&FrameHeader::default(), &points));
        let frame = reader.try_recv().unwrap();
        assert!(frame.validated);
        let xs: Vec<f32> = frame.points_in_world.iter().map(|p| p[0]).collect();
        assert!(xs.len() <= TAP_POINTS && xs.len() >= TAP_POINTS / 2);
        assert_eq!(xs[0], 0.0);
        assert!(*xs.last().unwrap() > 1990.0);
        assert!(xs.windows(2).all(|w| w[1] - w[0] == 4.0));
    }
}
