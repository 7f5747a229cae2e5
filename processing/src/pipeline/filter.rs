//! Per-frame filtering of one laser-line profile, in the scanner frame,
//! before anything is transformed: a range gate, weak returns, and a 1-D
//! outlier test along the line.
//!
//! The line test uses the order of the points along the laser line: a
//! surface return lies close to its neighbours on the profile, while dust
//! (a return in front of the surface) and mixed pixels at edges jump away
//! from both. A point farther than `isolated_jump_m` from both its previous
//! and its next surviving neighbour is dropped; a point with only one
//! surviving neighbour is judged on that one. Dropped points do not serve
//! as neighbours, so a cluster of two dust points next to each other is
//! kept here and left to the global SOR.
//!
//! The result is a bit mask over the profile ([`KeepMask`], fixed size, no
//! allocation).
//!
//! ```
//! use mobiscan_processing::pipeline::filter::{FilterParams, KeepMask, filter_profile};
//! use mobiscan_shared::frame::ScanPoint;
//! let mut points: Vec<ScanPoint> = (0..20)
//!     .map(|i| ScanPoint { point_in_scanner: [i as f32 * 0.001, 0.0, 0.3], ..ScanPoint::default() })
//!     .collect();
//! points[7].point_in_scanner[2] = 0.25; // dust, 5 cm in front of the surface
//! let params = FilterParams { min_range_m: 0.05, max_range_m: 1.0, isolated_jump_m: 0.004 };
//! let mut keep = KeepMask::new();
//! let counts = filter_profile(&points, &params, &mut keep);
//! assert_eq!(counts.isolated, 1);
//! assert!(!keep.get(7) && keep.get(6) && keep.get(8));
//! assert_eq!(keep.count(), 19);
//! ```

use std::sync::atomic::Ordering;
use std::time::Instant;

use crossbeam::channel::{Receiver, Sender};
use mobiscan_shared::frame::{MAX_POINTS, ScanPoint, point_flags};

use super::stats::PipelineStats;
use super::{Filtered, FrameData, Validated, elapsed_ns};

/// Filter thresholds (from `pipeline.*` in the robot configuration).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterParams {
    /// Points nearer than this to the scanner are dropped, m.
    pub min_range_m: f64,
    /// Points farther than this are dropped, m.
    pub max_range_m: f64,
    /// A point farther than this from both profile neighbours is dropped, m.
    pub isolated_jump_m: f64,
}

/// Which points of a profile survive (one bit per point, [`MAX_POINTS`] bits).
#[derive(Clone, PartialEq, Eq)]
pub struct KeepMask {
    words: [u64; MAX_POINTS / 64],
}

impl std::fmt::Debug for KeepMask {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "KeepMask({} kept)", self.count())
    }
}

impl Default for KeepMask {
    fn default() -> Self {
        Self::new()
    }
}

impl KeepMask {
    /// All clear.
    pub fn new() -> Self {
        Self {
            words: [0; MAX_POINTS / 64],
        }
    }

    /// Clears every bit.
    pub fn clear(&mut self) {
        self.words.fill(0);
    }

    /// Whether point `i` is kept (`false` beyond [`MAX_POINTS`]).
    pub fn get(&self, i: usize) -> bool {
        self.words
            .get(i / 64)
            .is_some_and(|w| w & (1u64 << (i % 64)) != 0)
    }

    /// Sets point `i` to `keep` (ignored beyond [`MAX_POINTS`]).
    pub fn set(&mut self, i: usize, keep: bool) {
        if let Some(w) = self.words.get_mut(i / 64) {
            let bit = 1u64 << (i % 64);
            if keep {
                *w |= bit;
            } else {
                *w &= !bit;
            }
        }
    }

    /// Number of kept points.
    pub fn count(&self) -> usize {
        self.words.iter().map(|w| w.count_ones() as usize).sum()
    }

    /// Indices of kept points, ascending.
    pub fn iter(&self) -> impl Iterator<Item = usize> + '_ {
        self.words.iter().enumerate().flat_map(|(wi, &w)| {
            let mut rest = w;
            std::iter::from_fn(move || {
                if rest == 0 {
                    return None;
                }
                let bit = rest.trailing_zeros() as usize;
                rest &= rest - 1;
                Some(wi * 64 + bit)
            })
        })
    }
}

/// What filtering did to one profile.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FilterCounts {
    /// Points in the profile.
    pub input: u32,
    /// No return (all-zero) or non-finite coordinates.
    pub invalid: u32,
    /// Outside `[min_range_m, max_range_m]`.
    pub range: u32,
    /// Flagged weak by the scanner.
    pub weak: u32,
    /// Isolated along the line.
    pub isolated: u32,
    /// Kept.
    pub kept: u32,
}

/// Filters one profile into `keep` (cleared first). Points beyond
/// [`MAX_POINTS`] are ignored (the validator rejects such frames).
pub fn filter_profile(
    points: &[ScanPoint],
    params: &FilterParams,
    keep: &mut KeepMask,
) -> FilterCounts {
    keep.clear();
    let points = &points[..points.len().min(MAX_POINTS)];
    let mut counts = FilterCounts {
        input: points.len() as u32,
        ..FilterCounts::default()
    };
    let min2 = params.min_range_m * params.min_range_m;
    let max2 = params.max_range_m * params.max_range_m;
    for (i, p) in points.iter().enumerate() {
        let [x, y, z] = p.point_in_scanner.map(f64::from);
        if !(x.is_finite() && y.is_finite() && z.is_finite()) || (x == 0.0 && y == 0.0 && z == 0.0)
        {
            counts.invalid += 1;
            continue;
        }
        let r2 = x * x + y * y + z * z;
        if r2 < min2 || r2 > max2 {
            counts.range += 1;
            continue;
        }
        if p.flags & point_flags::WEAK != 0 {
            counts.weak += 1;
            continue;
        }
        keep.set(i, true);
    }
    // The line test over the survivors of the gates above: neighbours are
    // the previous and next survivors, judged before any removal here so
    // the result does not depend on the scan direction.
    let jump2 = params.isolated_jump_m * params.isolated_jump_m;
    let dist2 = |a: usize, b: usize| -> f64 {
        let pa = points[a].point_in_scanner;
        let pb = points[b].point_in_scanner;
        (0..3)
            .map(|k| {
                let d = f64::from(pa[k]) - f64::from(pb[k]);
                d * d
            })
            .sum()
    };
    let survivors = keep.clone();
    let mut prev: Option<usize> = None;
    let mut iter = survivors.iter().peekable();
    while let Some(i) = iter.next() {
        let next = iter.peek().copied();
        let far_prev = prev.map(|j| dist2(i, j) > jump2);
        let far_next = next.map(|k| dist2(i, k) > jump2);
        let isolated = match (far_prev, far_next) {
            (Some(a), Some(b)) => a && b,
            (Some(a), None) | (None, Some(a)) => a,
            // A lone survivor has nothing to vouch for it.
            (None, None) => true,
        };
        if isolated {
            keep.set(i, false);
            counts.isolated += 1;
        }
        prev = Some(i);
    }
    counts.kept = keep.count() as u32;
    counts
}

/// The filter stage (one of several workers): marks which points of each
/// frame to keep ([`filter_profile`]) in a mask from the `masks` pool and
/// counts what it drops. Runs until `input` or `output` closes.
pub(super) fn run<F: FrameData>(
    input: &Receiver<Validated<F>>,
    masks: &Receiver<Box<KeepMask>>,
    output: &Sender<Filtered<F>>,
    params: &FilterParams,
    stats: &PipelineStats,
) {
    for Validated {
        frame,
        seq,
        station,
    } in input
    {
        let Ok(mut keep) = masks.recv() else { break };
        let t = Instant::now();
        let c = filter_profile(frame.points(), params, &mut keep);
        stats
            .points_in
            .fetch_add(u64::from(c.input), Ordering::Relaxed);
        stats
            .points_invalid
            .fetch_add(u64::from(c.invalid), Ordering::Relaxed);
        stats
            .points_range
            .fetch_add(u64::from(c.range), Ordering::Relaxed);
        stats
            .points_weak
            .fetch_add(u64::from(c.weak), Ordering::Relaxed);
        stats
            .points_isolated
            .fetch_add(u64::from(c.isolated), Ordering::Relaxed);
        stats.filter.done(elapsed_ns(t));
        if output
            .send(Filtered {
                frame,
                seq,
                station,
                keep,
            })
            .is_err()
        {
            break;
        }
        stats.transform.note_depth(output.len());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(n: usize) -> Vec<ScanPoint> {
        (0..n)
            .map(|i| ScanPoint {
                point_in_scanner: [i as f32 * 0.0005 - 0.05, 0.0, 0.3],
                intensity: 1000,
                flags: 0,
            })
            .collect()
    }

    const PARAMS: FilterParams = FilterParams {
        min_range_m: 0.05,
        max_range_m: 1.0,
        isolated_jump_m: 0.004,
    };

    #[test]
    fn gates_and_line_test() {
        let mut pts = line(200);
        pts[0].point_in_scanner = [0.0; 3]; // no return
        pts[1].point_in_scanner[2] = f32::NAN;
        pts[2].point_in_scanner = [0.0, 0.0, 0.01]; // too near
        pts[3].point_in_scanner[2] = 2.0; // too far
        pts[4].flags = point_flags::WEAK;
        pts[100].point_in_scanner[2] = 0.29; // dust 1 cm in front
        pts[150].point_in_scanner[2] = 0.302; // 2 mm: within the jump, kept
        let mut keep = KeepMask::new();
        let c = filter_profile(&pts, &PARAMS, &mut keep);
        assert_eq!(c.input, 200);
        assert_eq!(c.invalid, 2);
        assert_eq!(c.range, 2);
        assert_eq!(c.weak, 1);
        assert_eq!(c.isolated, 1);
        assert_eq!(c.kept, 194);
        assert!(!keep.get(100) && keep.get(99) && keep.get(101) && keep.get(150));
        assert_eq!(keep.iter().count(), 194);
        assert_eq!(keep.iter().next(), Some(5));
    }

    #[test]
    fn edge_and_lone_points() {
        let mut pts = line(10);
        pts[9].point_in_scanner[2] = 0.5; // last point jumps away from its only neighbour
        let mut keep = KeepMask::new();
        let c = filter_profile(&pts, &PARAMS, &mut keep);
        assert_eq!(c.isolated, 1);
        assert!(!keep.get(9));
        let c = filter_profile(&pts[..1], &PARAMS, &mut keep);
        assert_eq!((c.isolated, c.kept), (1, 0));
        let c = filter_profile(&[], &PARAMS, &mut keep);
        assert_eq!(c, FilterCounts::default());
    }

    #[test]
    fn mask_bits() {
        let mut m = KeepMask::new();
        m.set(0, true);
        m.set(63, true);
        m.set(64, true);
        m.set(MAX_POINTS - 1, true);
        m.set(MAX_POINTS, true); // ignored
        assert_eq!(m.count(), 4);
        assert_eq!(
            m.iter().collect::<Vec<_>>(),
            vec![0, 63, 64, MAX_POINTS - 1]
        );
        assert!(!m.get(MAX_POINTS));
        m.set(63, false);
        assert_eq!(m.count(), 3);
    }
}
