//! Intrinsic Shape Signature key points (Zhong 2009), as Open3D's
//! `compute_iss_keypoints` defines them.
//!
//! For each point the covariance of its neighbours within the *salient*
//! radius gives eigenvalues `λ1 ≥ λ2 ≥ λ3`. A point is a candidate when its
//! neighbourhood is not rotationally symmetric, `λ2/λ1 < γ21` and
//! `λ3/λ2 < γ32` (so its principal axes are well defined), and it is a key
//! point when its `λ3` (how much the surface curves away from a plane
//! there) is the largest among the candidates within the *non-maximum*
//! radius. Both radii default to Open3D's multiples of the point spacing,
//! 6× and 4×, and `γ21 = γ32 = 0.975`, at least 5 neighbours.
//!
//! ```
//! use mobiscan_algorithms::geometry::iss::{keypoints, IssConfig};
//! // A bumpy sheet: key points sit on the bumps.
//! let points: Vec<[f32; 3]> = (0..10_000)
//!     .map(|i| {
//!         let (x, y) = ((i % 100) as f32 * 0.01, (i / 100) as f32 * 0.01);
//!         [x, y, 0.02 * (x * 15.0).sin() * (y * 15.0).sin()]
//!     })
//!     .collect();
//! let found = keypoints(&points, &IssConfig::for_resolution(0.01))?;
//! assert!(!found.is_empty() && found.len() < 2_000);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use rayon::prelude::*;

use super::grid::{Grid, GridError};
use super::search::IndexError;
use super::{Moments, diff, smallest_eigen_sym3};

/// ISS parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct IssConfig {
    /// Radius of the neighbourhood whose scatter is analysed.
    pub salient_radius: f64,
    /// Radius of the non-maximum suppression.
    pub non_max_radius: f64,
    /// Upper bound on `λ2/λ1`.
    pub gamma_21: f64,
    /// Upper bound on `λ3/λ2`.
    pub gamma_32: f64,
    /// Neighbours a point needs in both radii.
    pub min_neighbours: usize,
}

impl IssConfig {
    /// Open3D's defaults for a cloud with this point spacing.
    pub fn for_resolution(resolution: f64) -> Self {
        Self {
            salient_radius: 6.0 * resolution,
            non_max_radius: 4.0 * resolution,
            gamma_21: 0.975,
            gamma_32: 0.975,
            min_neighbours: 5,
        }
    }
}

/// Key points cannot be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum IssError {
    /// The points could not be indexed.
    #[error(transparent)]
    Index(#[from] IndexError),
    /// The points could not be bucketed.
    #[error(transparent)]
    Grid(#[from] GridError),
    /// A radius is not a positive finite number.
    #[error("ISS radius {0} is not a positive finite number")]
    BadRadius(f64),
}

/// Indices of the key points of `points`, ascending.
///
/// # Errors
/// Empty or non-finite input, or a bad radius.
pub fn keypoints(points: &[[f32; 3]], config: &IssConfig) -> Result<Vec<u32>, IssError> {
    for r in [config.salient_radius, config.non_max_radius] {
        if !(r > 0.0 && r.is_finite()) {
            return Err(IssError::BadRadius(r));
        }
    }
    if points.is_empty() {
        return Err(IssError::Index(IndexError::Empty));
    }
    let grid = Grid::build(points, config.salient_radius.max(config.non_max_radius))?;
    let index = &grid;
    let (salient, non_max) = (config.salient_radius, config.non_max_radius);
    let third: Vec<f64> = points
        .par_iter()
        .map_init(Vec::new, |near, p| {
            index.within(p, salient, near);
            if near.len() < config.min_neighbours {
                return 0.0;
            }
            let mut m = Moments::default();
            for &j in near.iter() {
                m.add(diff(points[j as usize], *p));
            }
            let (l, _) = smallest_eigen_sym3(m.covariance());
            if l[0] > 0.0
                && l[1] > 0.0
                && l[1] / l[0] < config.gamma_21
                && l[2] / l[1] < config.gamma_32
            {
                // Rounding leaves a flat patch a λ3 of order 1e-17 λ1: that
                // is no curvature.
                if l[2] > 1e-10 * l[0] { l[2] } else { 0.0 }
            } else {
                0.0
            }
        })
        .collect();
    let keep: Vec<u32> = (0..points.len())
        .into_par_iter()
        .filter_map(|i| {
            if third[i] <= 0.0 {
                return None;
            }
            let mut near = Vec::new();
            index.within(&points[i], non_max, &mut near);
            if near.len() < config.min_neighbours {
                return None;
            }
            let local_max = near.iter().all(|&j| third[j as usize] <= third[i]);
            #[allow(clippy::cast_possible_truncation)]
            local_max.then_some(i as u32)
        })
        .collect();
    Ok(keep)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plane_without_noise_has_no_keypoints_and_a_cube_has_them_on_edges() {
        let plane: Vec<[f32; 3]> = (0..2500)
            .map(|i| [(i % 50) as f32, (i / 50) as f32, 0.0])
            .collect();
        assert!(
            keypoints(&plane, &IssConfig::for_resolution(1.0))
                .unwrap()
                .is_empty()
        );
        // The surface of a cube sampled on a grid: key points lie on its edges.
        let n = 20;
        let mut cube = Vec::new();
        for a in 0..=n {
            for b in 0..=n {
                let (u, v) = (a as f32 / n as f32, b as f32 / n as f32);
                for p in [
                    [u, v, 0.0],
                    [u, v, 1.0],
                    [u, 0.0, v],
                    [u, 1.0, v],
                    [0.0, u, v],
                    [1.0, u, v],
                ] {
                    cube.push(p);
                }
            }
        }
        let found = keypoints(&cube, &IssConfig::for_resolution(1.0 / f64::from(n))).unwrap();
        assert!(!found.is_empty());
        for &i in &found {
            let p = cube[i as usize];
            let extreme = p.iter().filter(|&&c| !(0.15..=0.85).contains(&c)).count();
            assert!(extreme >= 2, "{p:?}");
        }
    }
}
