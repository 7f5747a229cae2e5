//! The least-squares rigid transform between paired points (Kabsch 1976 /
//! Umeyama 1991 without scale), by the SVD of the 3×3 cross-covariance.
//!
//! Sums are accumulated in `f64` in a [`PairSums`], which can be added
//! together, so that ICP's point-to-point step reduces per-thread partial
//! sums and solves once. A reflection is turned into the nearest rotation by
//! flipping the sign of the smallest singular direction. Pairs that do not
//! fix a rotation (fewer than three, or collinear source or target points)
//! are an error rather than an arbitrary answer.
//!
//! ```
//! use mobiscan_algorithms::register::kabsch::kabsch;
//! use mobiscan_algorithms::register::transform::{apply, from_rotation_vector};
//! let truth = from_rotation_vector([0.2, -0.4, 1.0], [1.0, 2.0, 3.0]);
//! let source = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
//! let target: Vec<[f64; 3]> = source.iter().map(|p| apply(&truth, *p)).collect();
//! let found = kabsch(&source, &target)?;
//! assert!((found.translation.vector - truth.translation.vector).norm() < 1e-12);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

use super::transform::Rigid;

/// Paired points fix no unique rotation.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum KabschError {
    /// Fewer than three pairs.
    #[error("a rigid transform needs at least 3 point pairs, got {0}")]
    TooFewPairs(usize),
    /// Source and target lengths differ.
    #[error("{source_len} source points but {target_len} target points")]
    LengthMismatch {
        /// Source points.
        source_len: usize,
        /// Target points.
        target_len: usize,
    },
    /// The points are (nearly) collinear or coincident.
    #[error(
        "the paired points are collinear or coincident; the rotation about their line is not determined"
    )]
    Degenerate,
    /// A coordinate or weight is not finite.
    #[error("a coordinate or weight is not finite")]
    NonFinite,
}

/// Weighted sums over point pairs `(p, q)`, relative to reference points
/// (which keeps the sums small whatever the coordinates' magnitude).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairSums {
    /// Reference subtracted from source points.
    pub p_ref: [f64; 3],
    /// Reference subtracted from target points.
    pub q_ref: [f64; 3],
    /// Sum of weights.
    pub w: f64,
    /// Number of pairs.
    pub count: usize,
    /// Weighted sum of `p − p_ref`.
    pub sp: [f64; 3],
    /// Weighted sum of `q − q_ref`.
    pub sq: [f64; 3],
    /// Weighted sum of `(p − p_ref)(q − q_ref)ᵀ`.
    pub spq: [[f64; 3]; 3],
    /// Weighted sum of `(p − p_ref)(p − p_ref)ᵀ` (for the degeneracy test).
    pub spp: [[f64; 3]; 3],
}

impl PairSums {
    /// Empty sums about the given reference points.
    pub fn new(p_ref: [f64; 3], q_ref: [f64; 3]) -> Self {
        Self {
            p_ref,
            q_ref,
            w: 0.0,
            count: 0,
            sp: [0.0; 3],
            sq: [0.0; 3],
            spq: [[0.0; 3]; 3],
            spp: [[0.0; 3]; 3],
        }
    }

    /// Adds a pair with weight `w`.
    #[inline]
    pub fn add(&mut self, p: [f64; 3], q: [f64; 3], w: f64) {
        let dp = [0, 1, 2].map(|a| p[a] - self.p_ref[a]);
        let dq = [0, 1, 2].map(|a| q[a] - self.q_ref[a]);
        self.w += w;
        self.count += 1;
        for a in 0..3 {
            self.sp[a] += w * dp[a];
            self.sq[a] += w * dq[a];
            for b in 0..3 {
                self.spq[a][b] += w * dp[a] * dq[b];
                self.spp[a][b] += w * dp[a] * dp[b];
            }
        }
    }

    /// The sums of two disjoint sets of pairs (same references).
    #[must_use]
    pub fn merge(mut self, other: &Self) -> Self {
        self.w += other.w;
        self.count += other.count;
        for a in 0..3 {
            self.sp[a] += other.sp[a];
            self.sq[a] += other.sq[a];
            for b in 0..3 {
                self.spq[a][b] += other.spq[a][b];
                self.spp[a][b] += other.spp[a][b];
            }
        }
        self
    }

    /// The transform `T` minimising `Σ w |T p − q|²`.
    ///
    /// # Errors
    /// Fewer than 3 pairs, zero weight, or collinear points.
    pub fn solve(&self) -> Result<Rigid, KabschError> {
        if self.count < 3 {
            return Err(KabschError::TooFewPairs(self.count));
        }
        if self.w.is_nan() || self.w <= 0.0 || !self.w.is_finite() {
            return Err(KabschError::NonFinite);
        }
        let mp = Vector3::from(self.sp.map(|v| v / self.w));
        let mq = Vector3::from(self.sq.map(|v| v / self.w));
        // Centred cross-covariance H = Σ w (p − p̄)(q − q̄)ᵀ.
        let h = Matrix3::from_fn(|a, b| self.spq[a][b] - self.w * mp[a] * mq[b]);
        let cpp = Matrix3::from_fn(|a, b| self.spp[a][b] - self.w * mp[a] * mp[b]);
        if !h.iter().all(|v| v.is_finite()) {
            return Err(KabschError::NonFinite);
        }
        // Collinear source points: the second principal spread vanishes.
        let spread = nalgebra::SymmetricEigen::new(cpp).eigenvalues;
        let mut s = [spread[0], spread[1], spread[2]];
        s.sort_by(|a, b| b.total_cmp(a));
        if s[0].is_nan() || s[0] <= 0.0 || s[1] <= 1e-12 * s[0] {
            return Err(KabschError::Degenerate);
        }
        let svd = h.svd(true, true);
        let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
            return Err(KabschError::Degenerate);
        };
        let sv = svd.singular_values;
        let mut order = [0usize, 1, 2];
        order.sort_by(|&a, &b| sv[b].total_cmp(&sv[a]));
        if sv[order[0]].is_nan() || sv[order[0]] <= 0.0 || sv[order[1]] <= 1e-12 * sv[order[0]] {
            return Err(KabschError::Degenerate);
        }
        let v = v_t.transpose();
        let mut d = Matrix3::identity();
        if (v * u.transpose()).determinant() < 0.0 {
            // Flip the direction of the smallest singular value.
            d[(order[2], order[2])] = -1.0;
        }
        let r = v * d * u.transpose();
        let rotation = Rotation3::from_matrix_unchecked(r);
        let q_ref = Vector3::from(self.q_ref);
        let p_ref = Vector3::from(self.p_ref);
        // q = R (p − p_ref) + q_ref + (q̄ − R p̄) in reference-relative terms.
        let t = q_ref + mq - r * (p_ref + mp);
        Ok(Isometry3::from_parts(
            Translation3::from(t),
            UnitQuaternion::from_rotation_matrix(&rotation),
        ))
    }
}

/// The transform minimising `Σ |T p_i − q_i|²`.
///
/// # Errors
/// As [`PairSums::solve`], or lengths that differ.
pub fn kabsch(source: &[[f64; 3]], target: &[[f64; 3]]) -> Result<Rigid, KabschError> {
    if source.len() != target.len() {
        return Err(KabschError::LengthMismatch {
            source_len: source.len(),
            target_len: target.len(),
        });
    }
    let (Some(p0), Some(q0)) = (source.first(), target.first()) else {
        return Err(KabschError::TooFewPairs(0));
    };
    if source
        .iter()
        .chain(target)
        .any(|p| !p.iter().all(|c| c.is_finite()))
    {
        return Err(KabschError::NonFinite);
    }
    let mut sums = PairSums::new(*p0, *q0);
    for (p, q) in source.iter().zip(target) {
        sums.add(*p, *q, 1.0);
    }
    sums.solve()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::register::transform::{apply, from_rotation_vector, rotation_error_deg};

    #[test]
    fn recovers_large_rotations_and_rejects_degenerate_sets() {
        let truth = from_rotation_vector([0.0, 3.1, 0.0], [1e4, -2e4, 3.0]);
        let source: Vec<[f64; 3]> = (0..20)
            .map(|i| {
                let t = f64::from(i);
                [t.sin(), (2.0 * t).cos(), 0.1 * t]
            })
            .collect();
        let target: Vec<[f64; 3]> = source.iter().map(|p| apply(&truth, *p)).collect();
        let found = kabsch(&source, &target).unwrap();
        assert!(rotation_error_deg(&found, &truth) < 1e-9);
        let line: Vec<[f64; 3]> = (0..5).map(|i| [f64::from(i), 0.0, 0.0]).collect();
        assert_eq!(kabsch(&line, &line).unwrap_err(), KabschError::Degenerate);
        assert_eq!(
            kabsch(&line[..2], &line[..2]).unwrap_err(),
            KabschError::TooFewPairs(2)
        );
        let mut bad = source;
        bad[3][1] = f64::NAN;
        assert_eq!(kabsch(&bad, &target).unwrap_err(), KabschError::NonFinite);
    }

    #[test]
    fn merged_sums_equal_one_pass() {
        let truth = from_rotation_vector([0.5, 0.1, -0.2], [0.3, 0.2, 0.1]);
        let source: Vec<[f64; 3]> = (0..30)
            .map(|i| {
                let t = f64::from(i) * 0.37;
                [t.cos(), t.sin(), t * 0.05]
            })
            .collect();
        let target: Vec<[f64; 3]> = source.iter().map(|p| apply(&truth, *p)).collect();
        let mut a = PairSums::new([0.0; 3], [0.0; 3]);
        let mut b = a;
        for (i, (p, q)) in source.iter().zip(&target).enumerate() {
            if i % 2 == 0 {
                a.add(*p, *q, 1.0);
            } else {
                b.add(*p, *q, 1.0);
            }
        }
        let merged = a.merge(&b).solve().unwrap();
        assert!(rotation_error_deg(&merged, &truth) < 1e-9);
    }
}
