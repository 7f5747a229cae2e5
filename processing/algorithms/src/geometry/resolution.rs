//! The typical point spacing of a cloud: the median distance from a point
//! to its nearest other point.
//!
//! Every radius in registration (voxel size, normal and descriptor
//! neighbourhoods, ISS radii, rejection distances) is a multiple of it, so
//! that the same configuration works for a 15 cm bunny and a 20 m blade.
//! The median (not the mean, as PCL's `computeCloudResolution` takes) keeps
//! a few isolated outliers or duplicated points from moving it. At most
//! [`SAMPLE`] points, evenly strided, are measured: the median converges long
//! before that.
//!
//! ```
//! use mobiscan_algorithms::geometry::resolution;
//! let line: Vec<[f32; 3]> = (0..100).map(|i| [i as f32 * 0.5, 0.0, 0.0]).collect();
//! assert!((resolution::estimate(&line)? - 0.5).abs() < 1e-9);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use rayon::prelude::*;

use super::search::{IndexError, PointIndex};

/// At most this many points are measured.
pub const SAMPLE: usize = 5_000;

/// The spacing cannot be estimated.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum ResolutionError {
    /// Fewer than two distinct points.
    #[error("a point spacing needs at least two distinct points, the cloud has {0}")]
    TooFewPoints(usize),
    /// The points could not be indexed.
    #[error(transparent)]
    Index(#[from] IndexError),
}

/// The median nearest-neighbour distance.
///
/// # Errors
/// Fewer than two distinct points, or non-finite coordinates.
pub fn estimate(points: &[[f32; 3]]) -> Result<f64, ResolutionError> {
    if points.len() < 2 {
        return Err(ResolutionError::TooFewPoints(points.len()));
    }
    let index = PointIndex::build(points)?;
    estimate_with(&index)
}

/// As [`estimate`], reusing an index.
///
/// # Errors
/// Fewer than two distinct points.
pub fn estimate_with(index: &PointIndex<'_>) -> Result<f64, ResolutionError> {
    let points = index.points();
    let stride = points.len().div_ceil(SAMPLE).max(1);
    let mut spacings: Vec<f64> = (0..points.len())
        .into_par_iter()
        .step_by(stride)
        .filter_map(|i| {
            let mut near = Vec::with_capacity(8);
            // A few neighbours, so that exact duplicates do not hide the
            // nearest distinct point.
            index.k_nearest(&points[i], 4, &mut near);
            near.iter()
                .map(|&j| super::norm3(super::diff(points[j as usize], points[i])))
                .filter(|&d| d > 0.0)
                .reduce(f64::min)
        })
        .collect();
    if spacings.is_empty() {
        return Err(ResolutionError::TooFewPoints(1));
    }
    let mid = spacings.len() / 2;
    let (_, median, _) = spacings.select_nth_unstable_by(mid, f64::total_cmp);
    Ok(*median)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn duplicates_and_degenerate_clouds() {
        assert_eq!(
            estimate(&[[0.0; 3]]).unwrap_err(),
            ResolutionError::TooFewPoints(1)
        );
        assert_eq!(
            estimate(&[[1.0; 3]; 5]).unwrap_err(),
            ResolutionError::TooFewPoints(1)
        );
        let mut doubled: Vec<[f32; 3]> = (0..50).map(|i| [i as f32, 0.0, 0.0]).collect();
        doubled.extend_from_within(..);
        assert!((estimate(&doubled).unwrap() - 1.0).abs() < 1e-12);
    }
}
