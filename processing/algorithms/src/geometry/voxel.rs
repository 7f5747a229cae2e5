//! Voxel-grid downsampling: one point per occupied voxel, at the centroid
//! of the points in it (as Open3D's `voxel_down_sample` and PCL's
//! `VoxelGrid` do).
//!
//! Voxels are counted from the cloud's lower bound, so the grid, and the
//! result, is the same whatever the origin of the local coordinates. Output
//! is ordered by voxel (x fastest, then y, then z within the bounding box),
//! deterministic for any number of threads.
//!
//! ```
//! use mobiscan_algorithms::geometry::voxel;
//! let points = vec![[0.0f32, 0.0, 0.0], [0.1, 0.0, 0.0], [1.0, 0.0, 0.0]];
//! let down = voxel::downsample(&points, 0.5)?;
//! assert_eq!(down.len(), 2);
//! assert!((down[0][0] - 0.05).abs() < 1e-7);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use rayon::prelude::*;

/// Downsampling is impossible.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum VoxelError {
    /// The voxel size is not a positive finite number.
    #[error("voxel size {0} is not a positive finite number")]
    BadSize(f64),
    /// The grid would need more than 2^21 voxels along an axis.
    #[error(
        "voxel size {size} is too small for the cloud's extent {extent} (at most 2^21 voxels an axis)"
    )]
    TooFine {
        /// The voxel size.
        size: f64,
        /// The largest extent of the cloud.
        extent: f64,
    },
    /// A coordinate is NaN or infinite.
    #[error("point {0} has a coordinate that is not finite")]
    NonFinite(usize),
}

/// Downsamples `points` to one centroid per voxel of side `size`.
///
/// # Errors
/// A size that is not positive and finite, a grid that would be too fine,
/// or non-finite coordinates.
pub fn downsample(points: &[[f32; 3]], size: f64) -> Result<Vec<[f32; 3]>, VoxelError> {
    Ok(downsample_groups(points, size)?
        .into_iter()
        .map(|g| g.centroid)
        .collect())
}

/// One occupied voxel.
#[derive(Debug, Clone, PartialEq)]
pub struct VoxelGroup {
    /// The centroid of the points in it.
    pub centroid: [f32; 3],
    /// How many points fell in it.
    pub count: u32,
    /// The input point nearest the centroid.
    pub representative: u32,
}

/// Downsamples and reports, per voxel, the count and a representative input
/// point (for carrying attributes such as normals across).
///
/// # Errors
/// As [`downsample`].
pub fn downsample_groups(points: &[[f32; 3]], size: f64) -> Result<Vec<VoxelGroup>, VoxelError> {
    if !(size > 0.0 && size.is_finite()) {
        return Err(VoxelError::BadSize(size));
    }
    if let Some(i) = points.iter().position(|p| !super::finite(p)) {
        return Err(VoxelError::NonFinite(i));
    }
    let Some(first) = points.first() else {
        return Ok(Vec::new());
    };
    let mut lo = super::to_f64(*first);
    let mut hi = lo;
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(f64::from(p[a]));
            hi[a] = hi[a].max(f64::from(p[a]));
        }
    }
    let extent = (0..3).map(|a| hi[a] - lo[a]).fold(0.0, f64::max);
    const AXIS_BITS: u32 = 21;
    if extent / size >= f64::from(1u32 << AXIS_BITS) - 1.0 {
        return Err(VoxelError::TooFine { size, extent });
    }
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let key = |p: &[f32; 3]| -> u64 {
        let c = |a: usize| ((f64::from(p[a]) - lo[a]) / size).floor().max(0.0) as u64;
        c(0) | (c(1) << AXIS_BITS) | (c(2) << (2 * AXIS_BITS))
    };
    let mut keyed: Vec<(u64, u32)> = points
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            #[allow(clippy::cast_possible_truncation)]
            let i = i as u32;
            (key(p), i)
        })
        .collect();
    keyed.par_sort_unstable();
    // Runs of equal keys are the voxels.
    let mut starts: Vec<usize> = Vec::new();
    for (i, w) in keyed.iter().enumerate() {
        if i == 0 || keyed[i - 1].0 != w.0 {
            starts.push(i);
        }
    }
    starts.push(keyed.len());
    let groups = starts
        .par_windows(2)
        .map(|w| {
            let run = &keyed[w[0]..w[1]];
            // Sums of offsets from the first point keep the centroid exact
            // to rounding however far the voxel is from the origin.
            let anchor32 = points[run[0].1 as usize];
            let anchor = super::to_f64(anchor32);
            let mut sum = [0.0f64; 3];
            for &(_, i) in run {
                let d = super::diff(points[i as usize], anchor32);
                for a in 0..3 {
                    sum[a] += d[a];
                }
            }
            #[allow(clippy::cast_precision_loss)]
            let n = run.len() as f64;
            let centroid = [0, 1, 2].map(|a| anchor[a] + sum[a] / n);
            let c32 = super::to_f32(centroid);
            let representative = run
                .iter()
                .map(|&(_, i)| i)
                .min_by(|&a, &b| {
                    let da = super::norm3(super::diff(points[a as usize], c32));
                    let db = super::norm3(super::diff(points[b as usize], c32));
                    da.total_cmp(&db).then(a.cmp(&b))
                })
                .unwrap_or(run[0].1);
            #[allow(clippy::cast_possible_truncation)]
            let count = run.len() as u32;
            VoxelGroup {
                centroid: c32,
                count,
                representative,
            }
        })
        .collect();
    Ok(groups)
}

/// The voxel size that leaves about `target` points of a surface sampled
/// `points` times at spacing `resolution` (the area is about
/// `points * resolution^2`), never below `resolution`.
pub fn size_for_count(points: usize, resolution: f64, target: usize) -> f64 {
    #[allow(clippy::cast_precision_loss)]
    let area = points as f64 * resolution * resolution;
    #[allow(clippy::cast_precision_loss)]
    let size = (area / target.max(1) as f64).sqrt();
    size.max(resolution)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_is_independent_of_the_origin_and_thread_count() {
        let points: Vec<[f32; 3]> = (0..5000)
            .map(|i| {
                // On a 1/64 lattice, so that shifting by 128 is exact.
                let t = i as f32 * 0.001;
                [t.sin() * 3.0, t.cos() * 2.0, t].map(|c| (c * 64.0).round() / 64.0)
            })
            .collect();
        let a = downsample(&points, 0.1).unwrap();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let b = pool.install(|| downsample(&points, 0.1).unwrap());
        assert_eq!(a, b);
        let shifted: Vec<[f32; 3]> = points.iter().map(|p| [p[0] + 128.0, p[1], p[2]]).collect();
        assert_eq!(downsample(&shifted, 0.1).unwrap().len(), a.len());
    }

    #[test]
    fn bad_sizes_are_errors() {
        let p = vec![[0.0f32; 3], [1.0, 1.0, 1.0]];
        assert!(matches!(downsample(&p, 0.0), Err(VoxelError::BadSize(_))));
        assert!(matches!(
            downsample(&p, f64::NAN),
            Err(VoxelError::BadSize(_))
        ));
        assert!(matches!(
            downsample(&p, 1e-9),
            Err(VoxelError::TooFine { .. })
        ));
        assert!(downsample(&[], 1.0).unwrap().is_empty());
    }
}
