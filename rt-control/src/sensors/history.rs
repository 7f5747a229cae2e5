//! Lock-free, fixed-capacity histories of timed samples: one writer, any
//! number of readers, no locks, no allocation after [`History::new`].
//! [`PoseHistory`] holds the tracker's samples (written by the tracker
//! thread), [`ArmHistory`] the arm's forward kinematics of every control
//! cycle (written by the cycle); the scanner thread reads both.
//!
//! Each slot is a seqlock built from atomics only (no `unsafe`): the writer
//! makes the slot's sequence odd, stores the words, makes it even again;
//! a reader retries when it saw an odd or changed sequence. A slot also
//! stores the absolute index it holds, so a reader that was overtaken by a
//! full turn of the ring notices it and gives up instead of reading a
//! newer sample as an older one.
//!
//! ```
//! use mobiscan_rt_control::sensors::history::{PoseHistory, TrackerSample};
//! use mobiscan_shared::pose::Pose3;
//! let h = PoseHistory::new(16);
//! for i in 0..20u64 {
//!     h.push(&TrackerSample { host_ns: i * 1000, ..TrackerSample::default() });
//! }
//! let b = h.bracket(12_500);
//! assert_eq!(b.before.unwrap().host_ns, 12_000);
//! assert_eq!(b.after.unwrap().host_ns, 13_000);
//! assert_eq!(b.before2.unwrap().host_ns, 11_000);
//! // Older than the ring keeps: nothing before.
//! assert!(h.bracket(3_000).before.is_none());
//! ```

use mobiscan_shared::pose::Pose3;
use std::sync::atomic::{AtomicU64, Ordering, fence};

/// Payload words of one sample (the slot adds its absolute index).
pub const SAMPLE_WORDS: usize = 10;

/// A sample a [`History`] can hold: a host time and at most
/// [`SAMPLE_WORDS`] words.
pub trait HistorySample: Copy {
    /// Host time of the sample, ns (non-decreasing in push order).
    fn host_ns(&self) -> u64;
    /// The sample as words.
    fn to_words(&self) -> [u64; SAMPLE_WORDS];
    /// The sample from its words.
    fn from_words(w: &[u64; SAMPLE_WORDS]) -> Self;
}

fn pose_words(p: &Pose3) -> [u64; 7] {
    [
        p.translation[0].to_bits(),
        p.translation[1].to_bits(),
        p.translation[2].to_bits(),
        p.rotation[0].to_bits(),
        p.rotation[1].to_bits(),
        p.rotation[2].to_bits(),
        p.rotation[3].to_bits(),
    ]
}

fn pose_from_words(w: &[u64]) -> Pose3 {
    let f = |k: usize| w.get(k).map_or(f64::NAN, |v| f64::from_bits(*v));
    Pose3 {
        translation: [f(0), f(1), f(2)],
        rotation: [f(3), f(4), f(5), f(6)],
    }
}

/// One tracker sample on the host clock.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackerSample {
    /// Measurement time mapped to the host clock, ns.
    pub host_ns: u64,
    /// Measured `tracker_from_marker`.
    pub tracker_from_marker: Pose3,
    /// Tracker quality 0..=1.
    pub quality: f32,
    /// The marker was visible.
    pub visible: bool,
    /// The tracker clock map was settled when the sample was mapped.
    pub settled: bool,
    /// Clock epoch: incremented at every tracker clock jump. Samples of
    /// different epochs are never interpolated between.
    pub epoch: u32,
}

impl Default for TrackerSample {
    fn default() -> Self {
        Self {
            host_ns: 0,
            tracker_from_marker: Pose3::IDENTITY,
            quality: 1.0,
            visible: true,
            settled: true,
            epoch: 0,
        }
    }
}

impl HistorySample for TrackerSample {
    fn host_ns(&self) -> u64 {
        self.host_ns
    }
    fn to_words(&self) -> [u64; SAMPLE_WORDS] {
        let p = pose_words(&self.tracker_from_marker);
        let flags = u64::from(self.visible) | (u64::from(self.settled) << 1);
        [
            self.host_ns,
            p[0],
            p[1],
            p[2],
            p[3],
            p[4],
            p[5],
            p[6],
            u64::from(self.quality.to_bits()) | (flags << 32),
            u64::from(self.epoch),
        ]
    }
    fn from_words(w: &[u64; SAMPLE_WORDS]) -> Self {
        let flags = w[8] >> 32;
        Self {
            host_ns: w[0],
            tracker_from_marker: pose_from_words(&w[1..8]),
            quality: f32::from_bits(w[8] as u32),
            visible: flags & 1 != 0,
            settled: flags & 2 != 0,
            epoch: w[9] as u32,
        }
    }
}

/// The arm's measured pose of one control cycle: `base_from_arm ·
/// base_from_flange(q) · flange_from_scanner` of the joints it read.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmSample {
    /// When the joints were measured, host clock, ns (the cycle that read
    /// the arm's state).
    pub host_ns: u64,
    /// `base_from_scanner` by forward kinematics.
    pub base_from_scanner: Pose3,
}

impl Default for ArmSample {
    fn default() -> Self {
        Self {
            host_ns: 0,
            base_from_scanner: Pose3::IDENTITY,
        }
    }
}

impl HistorySample for ArmSample {
    fn host_ns(&self) -> u64 {
        self.host_ns
    }
    fn to_words(&self) -> [u64; SAMPLE_WORDS] {
        let p = pose_words(&self.base_from_scanner);
        [self.host_ns, p[0], p[1], p[2], p[3], p[4], p[5], p[6], 0, 0]
    }
    fn from_words(w: &[u64; SAMPLE_WORDS]) -> Self {
        Self {
            host_ns: w[0],
            base_from_scanner: pose_from_words(&w[1..8]),
        }
    }
}

#[derive(Debug, Default)]
struct Slot {
    seq: AtomicU64,
    index: AtomicU64,
    words: [AtomicU64; SAMPLE_WORDS],
}

/// The samples around a time `t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bracket<T> {
    /// The newest sample at or before `t`.
    pub before: Option<T>,
    /// The one before `before` (for bounded extrapolation).
    pub before2: Option<T>,
    /// The oldest sample after `t`.
    pub after: Option<T>,
}

impl<T> Default for Bracket<T> {
    fn default() -> Self {
        Self {
            before: None,
            before2: None,
            after: None,
        }
    }
}

/// The ring.
#[derive(Debug)]
pub struct History<T> {
    slots: Box<[Slot]>,
    /// Samples ever pushed.
    head: AtomicU64,
    _sample: std::marker::PhantomData<fn() -> T>,
}

/// The tracker's samples.
pub type PoseHistory = History<TrackerSample>;
/// The arm's per-cycle forward kinematics.
pub type ArmHistory = History<ArmSample>;

impl<T: HistorySample> History<T> {
    /// A ring of `capacity` samples (at least 4).
    pub fn new(capacity: usize) -> Self {
        let cap = capacity.max(4);
        Self {
            slots: (0..cap).map(|_| Slot::default()).collect(),
            head: AtomicU64::new(0),
            _sample: std::marker::PhantomData,
        }
    }

    /// Samples pushed so far.
    pub fn len_pushed(&self) -> u64 {
        self.head.load(Ordering::Acquire)
    }

    /// Appends a sample (single writer).
    pub fn push(&self, s: &T) {
        let i = self.head.load(Ordering::Relaxed);
        let slot = &self.slots[(i % self.slots.len() as u64) as usize];
        let seq = slot.seq.load(Ordering::Relaxed);
        slot.seq.store(seq.wrapping_add(1), Ordering::Relaxed);
        fence(Ordering::Release);
        slot.index.store(i, Ordering::Relaxed);
        for (a, v) in slot.words.iter().zip(s.to_words()) {
            a.store(v, Ordering::Relaxed);
        }
        slot.seq.store(seq.wrapping_add(2), Ordering::Release);
        self.head.store(i + 1, Ordering::Release);
    }

    /// The sample with absolute index `i`, if it is still in the ring.
    pub fn get(&self, i: u64) -> Option<T> {
        let cap = self.slots.len() as u64;
        let slot = &self.slots[(i % cap) as usize];
        for _ in 0..8 {
            let s1 = slot.seq.load(Ordering::Acquire);
            if s1 % 2 == 1 {
                std::hint::spin_loop();
                continue;
            }
            let index = slot.index.load(Ordering::Relaxed);
            let mut w = [0u64; SAMPLE_WORDS];
            for (v, a) in w.iter_mut().zip(&slot.words) {
                *v = a.load(Ordering::Relaxed);
            }
            fence(Ordering::Acquire);
            if slot.seq.load(Ordering::Relaxed) != s1 {
                continue;
            }
            if index != i {
                return None;
            }
            return Some(T::from_words(&w));
        }
        None
    }

    /// The newest sample.
    pub fn latest(&self) -> Option<T> {
        let n = self.len_pushed();
        n.checked_sub(1).and_then(|i| self.get(i))
    }

    /// The samples around `t`, searching back from the newest sample (the
    /// writer pushes in arrival order; host times are non-decreasing
    /// within a clock epoch).
    pub fn bracket(&self, t: u64) -> Bracket<T> {
        let n = self.len_pushed();
        let cap = self.slots.len() as u64;
        // Keep one slot of margin to the writer.
        let oldest = n.saturating_sub(cap - 1);
        let mut b = Bracket::default();
        let mut i = n;
        while i > oldest {
            i -= 1;
            let Some(s) = self.get(i) else { break };
            if s.host_ns() > t {
                b.after = Some(s);
                continue;
            }
            b.before = Some(s);
            b.before2 = i
                .checked_sub(1)
                .filter(|&j| j >= oldest)
                .and_then(|j| self.get(j));
            break;
        }
        b
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn concurrent_readers_never_see_torn_samples() {
        let h = Arc::new(PoseHistory::new(16));
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let writer = {
            let (h, stop) = (h.clone(), stop.clone());
            std::thread::spawn(move || {
                let mut i = 0u64;
                while !stop.load(Ordering::Relaxed) {
                    let v = i as f64;
                    h.push(&TrackerSample {
                        host_ns: i,
                        tracker_from_marker: Pose3 {
                            translation: [v, v, v],
                            rotation: [0.0, 0.0, 0.0, 1.0],
                        },
                        quality: 0.5,
                        visible: true,
                        settled: i.is_multiple_of(2),
                        epoch: i as u32,
                    });
                    i += 1;
                }
            })
        };
        let mut checked = 0u64;
        while checked < 200_000 {
            let n = h.len_pushed();
            if let Some(s) = n.checked_sub(3).and_then(|i| h.get(i)) {
                let v = s.host_ns as f64;
                assert_eq!(s.tracker_from_marker.translation, [v, v, v]);
                assert_eq!(s.epoch, s.host_ns as u32);
                assert_eq!(s.settled, s.host_ns.is_multiple_of(2));
                checked += 1;
            }
        }
        stop.store(true, Ordering::Relaxed);
        writer.join().unwrap();
    }

    #[test]
    fn bracket_edges() {
        let h = PoseHistory::new(8);
        assert_eq!(h.bracket(5), Bracket::default());
        h.push(&TrackerSample {
            host_ns: 10,
            ..TrackerSample::default()
        });
        let b = h.bracket(5);
        assert!(b.before.is_none());
        assert_eq!(b.after.map(|s| s.host_ns), Some(10));
        let b = h.bracket(10);
        assert_eq!(b.before.map(|s| s.host_ns), Some(10));
        assert!(b.after.is_none() && b.before2.is_none());
    }
}
