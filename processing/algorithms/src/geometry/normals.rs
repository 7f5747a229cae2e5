//! Surface normals by principal component analysis, and their orientation.
//!
//! The normal at a point is the eigenvector of the smallest eigenvalue of the
//! covariance of its neighbourhood (the `k` nearest points, optionally
//! limited to a radius: Open3D's "hybrid" search). The *surface variation*
//! `λ3 / (λ1 + λ2 + λ3)` comes with it (Pauly 2002): 0 on a plane, 1/3 for
//! an isotropic blob.
//!
//! PCA gives a direction, not a sign. Descriptors that use normals (FPFH,
//! the repaired RMFD) need the same side of the surface to get the same sign
//! in both clouds, so [`orient`] offers, best first:
//!
//! - [`Orientation::TowardsViewpoint`]: every return was seen from the
//!   scanner, so the normal points to the scanner. This is exact whenever the
//!   scanner pose is known, which on the robot it always is.
//! - [`Orientation::Like`]: follow normals the input already carries (a
//!   cloud written by the pipeline upstream, which knew the scanner pose).
//! - [`Orientation::Consistent`]: no outside information. Signs are made
//!   consistent over the surface by propagating along a minimum spanning tree
//!   of the k-nearest-neighbour graph weighted by `1 − |n_i · n_j|` (Hoppe
//!   1992, as Open3D's `orient_normals_consistent_tangent_plane`), and each
//!   connected piece is then turned to face away from the cloud's centroid by
//!   a vote of its points (right for a convex part seen from outside; for a
//!   nearly flat patch it is a coin toss, hence the two better options).
//!
//! ```
//! use mobiscan_algorithms::geometry::normals::{estimate, orient, NormalConfig, Orientation};
//! // A unit sphere's upper cap, sampled on a spiral.
//! let points: Vec<[f32; 3]> = (0..2000)
//!     .map(|i| {
//!         let z = 1.0 - i as f32 / 2000.0;
//!         let r = (1.0 - z * z).sqrt();
//!         let a = i as f32 * 2.399963;
//!         [r * a.cos(), r * a.sin(), z]
//!     })
//!     .collect();
//! let estimate = estimate(&points, &NormalConfig::default())?;
//! let normals = orient(&points, estimate.normals, &Orientation::Consistent { k: 10 })?;
//! // Outward: the normal of a sphere is its position.
//! let agree = points.iter().zip(&normals).filter(|(p, n)| {
//!     p[0] * n[0] + p[1] * n[1] + p[2] * n[2] > 0.9
//! }).count();
//! assert!(agree > 1900);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use rayon::prelude::*;

use super::grid::{Grid, GridError};
use super::search::{IndexError, PointIndex};
use super::{Moments, diff, dot3, smallest_eigen_sym3, to_f64};

/// Normal estimation parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct NormalConfig {
    /// Neighbours per point (the point itself included).
    pub k: usize,
    /// When set, neighbours farther than this are not used.
    pub radius: Option<f64>,
}

impl Default for NormalConfig {
    fn default() -> Self {
        Self {
            k: 20,
            radius: None,
        }
    }
}

/// Normals, one per point, with the surface variation.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct NormalEstimate {
    /// Unit normals; zero where the neighbourhood had fewer than three
    /// points or was collinear (no plane is defined).
    pub normals: Vec<[f32; 3]>,
    /// Surface variation `λ3 / (λ1 + λ2 + λ3)`, 0 where undefined.
    pub variation: Vec<f32>,
    /// How many points got no normal.
    pub undefined: usize,
}

/// Normals cannot be computed or oriented.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum NormalError {
    /// The points could not be indexed.
    #[error(transparent)]
    Index(#[from] IndexError),
    /// The points could not be bucketed.
    #[error(transparent)]
    Grid(#[from] GridError),
    /// `k` below 3.
    #[error("normals need at least 3 neighbours, k = {0}")]
    TooFewNeighbours(usize),
    /// The normals given are not one per point.
    #[error("{normals} normals for {points} points")]
    LengthMismatch {
        /// Normals given.
        normals: usize,
        /// Points.
        points: usize,
    },
    /// The viewpoint is not finite.
    #[error("the viewpoint is not finite")]
    BadViewpoint,
}

/// Estimates a normal at every point.
///
/// # Errors
/// Empty or non-finite input, or `k < 3`.
///
/// With a radius the neighbourhoods come from a [`Grid`] of that cell size
/// (faster), else from a k-d tree.
pub fn estimate(points: &[[f32; 3]], config: &NormalConfig) -> Result<NormalEstimate, NormalError> {
    if config.k < 3 {
        return Err(NormalError::TooFewNeighbours(config.k));
    }
    match config.radius {
        Some(r) if r > 0.0 && r.is_finite() => {
            if points.is_empty() {
                return Err(NormalError::Index(IndexError::Empty));
            }
            let grid = Grid::build(points, r)?;
            let per_point: Vec<([f32; 3], f32)> = points
                .par_iter()
                .map_init(
                    || (Vec::new(), Vec::new()),
                    |(near, scratch), p| {
                        grid.within_nearest(p, r, config.k, near, scratch);
                        normal_of(points, p, near)
                    },
                )
                .collect();
            Ok(collect(per_point))
        }
        _ => {
            let index = PointIndex::build(points)?;
            estimate_with(&index, config)
        }
    }
}

/// As [`estimate`] with a radius, also returning each point's `keep`
/// nearest neighbours (itself excluded, nearest first, padded with the
/// point itself), flattened `keep` per point: the neighbour graph ICP walks.
///
/// # Errors
/// As [`estimate`]; also when no radius is given.
pub fn estimate_with_neighbours(
    points: &[[f32; 3]],
    config: &NormalConfig,
    keep: usize,
) -> Result<(NormalEstimate, Vec<u32>), NormalError> {
    if config.k < 3 {
        return Err(NormalError::TooFewNeighbours(config.k));
    }
    let Some(r) = config.radius.filter(|r| *r > 0.0 && r.is_finite()) else {
        return Err(NormalError::TooFewNeighbours(0));
    };
    if points.is_empty() {
        return Err(NormalError::Index(IndexError::Empty));
    }
    let grid = Grid::build(points, r)?;
    let per_point: Vec<(NormalAt, Vec<u32>)> = points
        .par_iter()
        .enumerate()
        .map_init(
            || (Vec::new(), Vec::new()),
            |(near, scratch), (i, p)| {
                grid.within_nearest(p, r, config.k.max(keep + 1), near, scratch);
                #[allow(clippy::cast_possible_truncation)]
                let own = i as u32;
                let mut graph: Vec<u32> = near
                    .iter()
                    .copied()
                    .filter(|&j| j != own)
                    .take(keep)
                    .collect();
                graph.resize(keep, own);
                near.truncate(config.k);
                (normal_of(points, p, near), graph)
            },
        )
        .collect();
    let mut graph = Vec::with_capacity(points.len() * keep);
    let mut normals = Vec::with_capacity(points.len());
    for (n, g) in per_point {
        normals.push(n);
        graph.extend(g);
    }
    Ok((collect(normals), graph))
}

/// A normal and the surface variation at one point.
type NormalAt = ([f32; 3], f32);

fn collect(per_point: Vec<NormalAt>) -> NormalEstimate {
    let undefined = per_point.iter().filter(|(n, _)| *n == [0.0; 3]).count();
    let (normals, variation) = per_point.into_iter().unzip();
    NormalEstimate {
        normals,
        variation,
        undefined,
    }
}

/// As [`estimate`], reusing an index.
///
/// # Errors
/// `k < 3`.
pub fn estimate_with(
    index: &PointIndex<'_>,
    config: &NormalConfig,
) -> Result<NormalEstimate, NormalError> {
    if config.k < 3 {
        return Err(NormalError::TooFewNeighbours(config.k));
    }
    let points = index.points();
    #[allow(clippy::cast_possible_truncation)]
    let radius = config.radius.map(|r| r as f32);
    let per_point: Vec<([f32; 3], f32)> = points
        .par_iter()
        .map_init(Vec::new, |near, p| {
            match radius {
                Some(r) => index.within_nearest(p, r, config.k, near),
                None => index.k_nearest(p, config.k, near),
            }
            normal_of(points, p, near)
        })
        .collect();
    Ok(collect(per_point))
}

/// The PCA normal and surface variation of a neighbourhood.
fn normal_of(points: &[[f32; 3]], center: &[f32; 3], near: &[u32]) -> ([f32; 3], f32) {
    if near.len() < 3 {
        return ([0.0; 3], 0.0);
    }
    let mut m = Moments::default();
    for &j in near {
        m.add(diff(points[j as usize], *center));
    }
    let (values, normal) = smallest_eigen_sym3(m.covariance());
    let total = values[0] + values[1] + values[2];
    // Collinear (or coincident) neighbours define no plane.
    let planar = values[1] > 1e-10 * values[0] && total > 0.0;
    if !planar {
        return ([0.0; 3], 0.0);
    }
    #[allow(clippy::cast_possible_truncation)]
    let variation = (values[2].max(0.0) / total) as f32;
    (super::to_f32(normal), variation)
}

/// How to choose the sign of each normal.
#[derive(Debug, Clone, PartialEq)]
pub enum Orientation<'a> {
    /// Towards a point (the scanner), in the same local coordinates.
    TowardsViewpoint([f64; 3]),
    /// Agree with the corresponding normal in this slice (one per point;
    /// zero entries fall back to [`Orientation::Consistent`] propagation).
    Like(&'a [[f32; 3]]),
    /// Consistent over the surface by propagation along a minimum spanning
    /// tree of the k-nearest-neighbour graph, each piece facing away from
    /// the centroid.
    Consistent {
        /// Neighbours per point in the graph.
        k: usize,
    },
}

/// Returns `normals` with signs chosen by `orientation`. Zero normals stay
/// zero.
///
/// # Errors
/// Lengths differ, the viewpoint is not finite, or the points cannot be
/// indexed.
pub fn orient(
    points: &[[f32; 3]],
    mut normals: Vec<[f32; 3]>,
    orientation: &Orientation<'_>,
) -> Result<Vec<[f32; 3]>, NormalError> {
    if normals.len() != points.len() {
        return Err(NormalError::LengthMismatch {
            normals: normals.len(),
            points: points.len(),
        });
    }
    match orientation {
        Orientation::TowardsViewpoint(view) => {
            if !view.iter().all(|c| c.is_finite()) {
                return Err(NormalError::BadViewpoint);
            }
            normals.par_iter_mut().zip(points).for_each(|(n, p)| {
                let to_view = [0, 1, 2].map(|a| view[a] - f64::from(p[a]));
                if dot3(to_f64(*n), to_view) < 0.0 {
                    *n = n.map(|c| -c);
                }
            });
            Ok(normals)
        }
        Orientation::Like(reference) => {
            if reference.len() != points.len() {
                return Err(NormalError::LengthMismatch {
                    normals: reference.len(),
                    points: points.len(),
                });
            }
            let mut unknown = false;
            for (n, r) in normals.iter_mut().zip(reference.iter()) {
                let d = dot3(to_f64(*n), to_f64(*r));
                if d < 0.0 {
                    *n = n.map(|c| -c);
                } else if d == 0.0 {
                    unknown = true;
                }
            }
            if unknown {
                // Fill the gaps by propagation from the oriented points.
                let seeds: Vec<bool> = normals
                    .iter()
                    .zip(reference.iter())
                    .map(|(n, r)| dot3(to_f64(*n), to_f64(*r)) != 0.0)
                    .collect();
                propagate(points, &mut normals, 10, Some(&seeds))?;
            }
            Ok(normals)
        }
        Orientation::Consistent { k } => {
            propagate(points, &mut normals, (*k).max(3), None)?;
            Ok(normals)
        }
    }
}

/// As [`orient`] with [`Orientation::Consistent`], propagating over a
/// neighbour graph the caller already has (`stride` neighbours per point,
/// as [`estimate_with_neighbours`] returns), which saves the search.
///
/// # Errors
/// Lengths differ.
pub fn orient_consistent_on(
    points: &[[f32; 3]],
    mut normals: Vec<[f32; 3]>,
    graph: &[u32],
    stride: usize,
) -> Result<Vec<[f32; 3]>, NormalError> {
    if normals.len() != points.len() || graph.len() != points.len() * stride {
        return Err(NormalError::LengthMismatch {
            normals: normals.len(),
            points: points.len(),
        });
    }
    propagate_on(points, &mut normals, graph, stride, None);
    Ok(normals)
}

/// Minimum-spanning-tree sign propagation. With `fixed`, points marked true
/// keep their sign and seed the propagation; without, each connected piece
/// is seeded arbitrarily and then voted to face away from the centroid.
fn propagate(
    points: &[[f32; 3]],
    normals: &mut [[f32; 3]],
    k: usize,
    fixed: Option<&[bool]>,
) -> Result<(), NormalError> {
    if points.is_empty() {
        return Ok(());
    }
    let index = PointIndex::build(points)?;
    let lists: Vec<u32> = points
        .par_iter()
        .map_init(Vec::new, |near, p| {
            index.k_nearest(p, k + 1, near);
            near.resize(k + 1, near.first().copied().unwrap_or(0));
            near.clone()
        })
        .flatten()
        .collect();
    propagate_on(points, normals, &lists, k + 1, fixed);
    Ok(())
}

/// Sign propagation over a given neighbour graph (`stride` per point).
fn propagate_on(
    points: &[[f32; 3]],
    normals: &mut [[f32; 3]],
    graph: &[u32],
    stride: usize,
    fixed: Option<&[bool]>,
) {
    let n = points.len();
    if n == 0 || stride == 0 {
        return;
    }
    // Symmetric graph.
    let mut edges: Vec<(u32, u32)> = Vec::with_capacity(n * stride * 2);
    for (i, list) in graph.chunks(stride).enumerate() {
        #[allow(clippy::cast_possible_truncation)]
        let i = i as u32;
        for &j in list {
            if j != i && (j as usize) < n {
                edges.push((i, j));
                edges.push((j, i));
            }
        }
    }
    edges.par_sort_unstable();
    edges.dedup();
    let mut start = vec![0usize; n + 1];
    for &(i, _) in &edges {
        start[i as usize + 1] += 1;
    }
    for i in 0..n {
        start[i + 1] += start[i];
    }
    let mut done = vec![false; n];
    let centroid = {
        let mut m = Moments::default();
        for p in points {
            m.add(to_f64(*p));
        }
        m.mean()
    };
    let mut heap: BinaryHeap<Reverse<(u64, u32, u32)>> = BinaryHeap::new();
    let mut piece: Vec<usize> = Vec::new();
    let graph = Graph {
        edges: &edges,
        start: &start,
    };
    // With fixed seeds, all of them start in one tree (weight 0 edges from a
    // virtual root), so each piece is oriented from its nearest seed.
    let seeds: Vec<usize> = match fixed {
        Some(f) => (0..n).filter(|&i| f[i] && normals[i] != [0.0; 3]).collect(),
        None => Vec::new(),
    };
    let mut order: Vec<usize> = seeds.clone();
    order.extend(0..n);
    let mut first_round = !seeds.is_empty();
    for root in order {
        if done[root] || normals[root] == [0.0; 3] {
            continue;
        }
        piece.clear();
        if first_round {
            for &s in &seeds {
                if !done[s] {
                    done[s] = true;
                    piece.push(s);
                    graph.push(&mut heap, normals, &done, s);
                }
            }
            first_round = false;
        } else {
            done[root] = true;
            piece.push(root);
            graph.push(&mut heap, normals, &done, root);
        }
        while let Some(Reverse((_, from, to))) = heap.pop() {
            let to = to as usize;
            if done[to] || normals[to] == [0.0; 3] {
                continue;
            }
            done[to] = true;
            if dot3(to_f64(normals[from as usize]), to_f64(normals[to])) < 0.0 {
                normals[to] = normals[to].map(|c| -c);
            }
            piece.push(to);
            graph.push(&mut heap, normals, &done, to);
        }
        // A piece not reached from a fixed seed gets the centroid vote.
        let seeded = fixed.is_some_and(|f| piece.iter().any(|&i| f[i]));
        if !seeded {
            let vote: f64 = piece
                .iter()
                .map(|&i| {
                    let out = [0, 1, 2].map(|a| f64::from(points[i][a]) - centroid[a]);
                    dot3(to_f64(normals[i]), out).signum()
                })
                .sum();
            if vote < 0.0 {
                for &i in &piece {
                    normals[i] = normals[i].map(|c| -c);
                }
            }
        }
    }
}

/// A graph in compressed-row form.
struct Graph<'a> {
    edges: &'a [(u32, u32)],
    start: &'a [usize],
}

impl Graph<'_> {
    /// Pushes the edges from `i` to unvisited points, weighted by how much
    /// the normals disagree in direction (`1 − |n_i · n_j|`).
    fn push(
        &self,
        heap: &mut BinaryHeap<Reverse<(u64, u32, u32)>>,
        normals: &[[f32; 3]],
        done: &[bool],
        i: usize,
    ) {
        for &(_, j) in &self.edges[self.start[i]..self.start[i + 1]] {
            if !done[j as usize] {
                let d = dot3(to_f64(normals[i]), to_f64(normals[j as usize])).abs();
                // Non-negative floats order as their bits.
                let w = (1.0 - d).max(0.0).to_bits();
                #[allow(clippy::cast_possible_truncation)]
                heap.push(Reverse((w, i as u32, j)));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn saddle(n: usize) -> Vec<[f32; 3]> {
        (0..n * n)
            .map(|i| {
                let x = (i % n) as f32 / n as f32 - 0.5;
                let y = (i / n) as f32 / n as f32 - 0.5;
                [x, y, 0.3 * (x * x - y * y)]
            })
            .collect()
    }

    #[test]
    fn plane_normals_and_orientations() {
        let points: Vec<[f32; 3]> = (0..400)
            .map(|i| [(i % 20) as f32, (i / 20) as f32, 5.0])
            .collect();
        let est = estimate(&points, &NormalConfig::default()).unwrap();
        assert_eq!(est.undefined, 0);
        for n in &est.normals {
            assert!(n[2].abs() > 0.9999);
        }
        let down = orient(
            &points,
            est.normals.clone(),
            &Orientation::TowardsViewpoint([0.0, 0.0, -10.0]),
        )
        .unwrap();
        assert!(down.iter().all(|n| n[2] < -0.9999));
        let like = orient(&points, est.normals, &Orientation::Like(&down)).unwrap();
        assert_eq!(like, down);
    }

    #[test]
    fn consistent_orientation_on_a_saddle_agrees_everywhere() {
        let points = saddle(60);
        let est = estimate(&points, &NormalConfig::default()).unwrap();
        let normals = orient(&points, est.normals, &Orientation::Consistent { k: 10 }).unwrap();
        let up = normals.iter().filter(|n| n[2] > 0.0).count();
        assert!(up == normals.len() || up == 0, "{up} of {}", normals.len());
    }

    #[test]
    fn collinear_points_get_no_normal() {
        let points: Vec<[f32; 3]> = (0..50).map(|i| [i as f32, 2.0 * i as f32, 0.0]).collect();
        let est = estimate(&points, &NormalConfig::default()).unwrap();
        assert_eq!(est.undefined, 50);
        let oriented = orient(&points, est.normals, &Orientation::Consistent { k: 8 }).unwrap();
        assert!(oriented.iter().all(|n| *n == [0.0; 3]));
    }

    #[test]
    fn mismatched_lengths_are_errors() {
        let points = saddle(5);
        assert!(matches!(
            orient(
                &points,
                vec![[0.0; 3]; 3],
                &Orientation::Consistent { k: 8 }
            ),
            Err(NormalError::LengthMismatch { .. })
        ));
        assert!(matches!(
            estimate(&points, &NormalConfig { k: 2, radius: None }),
            Err(NormalError::TooFewNeighbours(2))
        ));
    }
}
