//! Geometry basics that registration, reconstruction and inspection build on:
//! point spacing, voxel downsampling, PCA normals with a consistent
//! orientation, and ISS key points.
//!
//! Everything works on local `f32` positions (as a
//! [`PointCloud`](crate::cloud::PointCloud) stores them) and accumulates in
//! `f64`, so results do not depend on where the cloud's origin sits. Every
//! per-point loop runs on the rayon pool and is deterministic: results never
//! depend on the number of threads.
//!
//! - [`search`]: a k-d tree over positions (kiddo) with the three queries
//!   the algorithms need (nearest, k nearest, within a radius).
//! - [`grid`]: a uniform hash grid for fixed-radius neighbourhoods (faster
//!   than the tree when every query has the same radius).
//! - [`resolution`]: the typical point spacing of a cloud, from which every
//!   radius in registration is derived.
//! - [`voxel`]: voxel-grid downsampling (centroid per occupied voxel).
//! - [`normals`]: PCA normals and their orientation (towards a viewpoint,
//!   following given normals, or made consistent over the surface).
//! - [`iss`]: Intrinsic Shape Signature key points (Zhong 2009), with
//!   Open3D's defaults.
//!
//! ```
//! use mobiscan_algorithms::geometry::{normals, resolution, voxel};
//! // A 40 x 40 grid with 1 cm spacing in the z = 0 plane.
//! let points: Vec<[f32; 3]> = (0..1600)
//!     .map(|i| [(i % 40) as f32 * 0.01, (i / 40) as f32 * 0.01, 0.0])
//!     .collect();
//! let spacing = resolution::estimate(&points)?;
//! assert!((spacing - 0.01).abs() < 1e-6);
//! let coarse = voxel::downsample(&points, 0.02)?;
//! assert_eq!(coarse.len(), 400);
//! let estimate = normals::estimate(&coarse, &normals::NormalConfig::default())?;
//! let oriented = normals::orient(
//!     &coarse,
//!     estimate.normals,
//!     &normals::Orientation::TowardsViewpoint([0.0, 0.0, 1.0]),
//! )?;
//! assert!(oriented.iter().all(|n| n[2] > 0.99));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod grid;
pub mod iss;
pub mod normals;
pub mod resolution;
pub mod search;
pub mod voxel;

/// `a - b` in `f64`.
#[inline]
pub(crate) fn diff(a: [f32; 3], b: [f32; 3]) -> [f64; 3] {
    [
        f64::from(a[0]) - f64::from(b[0]),
        f64::from(a[1]) - f64::from(b[1]),
        f64::from(a[2]) - f64::from(b[2]),
    ]
}

/// Dot product.
#[inline]
pub(crate) fn dot3(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Cross product.
#[inline]
pub(crate) fn cross3(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// Euclidean norm.
#[inline]
pub(crate) fn norm3(a: [f64; 3]) -> f64 {
    dot3(a, a).sqrt()
}

/// Whether all coordinates are finite.
#[inline]
pub(crate) fn finite(p: &[f32; 3]) -> bool {
    p.iter().all(|c| c.is_finite())
}

/// Widens to `f64`.
#[inline]
pub(crate) fn to_f64(p: [f32; 3]) -> [f64; 3] {
    p.map(f64::from)
}

/// Narrows to `f32` (rounding to nearest).
#[inline]
#[allow(clippy::cast_possible_truncation)]
pub(crate) fn to_f32(p: [f64; 3]) -> [f32; 3] {
    p.map(|c| c as f32)
}

/// The eigen decomposition of a symmetric 3x3 matrix, eigenvalues in
/// descending order with matching unit eigenvectors (columns of a
/// right-handed frame: `vectors[2] = vectors[0] x vectors[1]`).
pub(crate) fn eigen_sym3(m: [[f64; 3]; 3]) -> ([f64; 3], [[f64; 3]; 3]) {
    let mat = nalgebra::Matrix3::from_fn(|r, c| m[r][c]);
    let eig = nalgebra::SymmetricEigen::new(mat);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let values = order.map(|i| eig.eigenvalues[i]);
    let col = |i: usize| {
        let v = eig.eigenvectors.column(i);
        [v[0], v[1], v[2]]
    };
    let v0 = col(order[0]);
    let v1 = col(order[1]);
    let v2 = cross3(v0, v1);
    (values, [v0, v1, v2])
}

/// Eigenvalues (descending) of a symmetric 3x3 matrix and the unit
/// eigenvector of the smallest, in closed form (the trigonometric solution
/// of the characteristic cubic, then the largest cross product of two rows
/// of `A − λ3 I`). About ten times faster than an iterative solver; falls
/// back to one when the smallest eigenvalue is not separated.
pub(crate) fn smallest_eigen_sym3(m: [[f64; 3]; 3]) -> ([f64; 3], [f64; 3]) {
    let scale = m.iter().flatten().fold(0.0f64, |acc, v| acc.max(v.abs()));
    if scale.is_nan() || scale <= 0.0 || !scale.is_finite() {
        return ([0.0; 3], [0.0, 0.0, 1.0]);
    }
    let a = m.map(|r| r.map(|v| v / scale));
    let p1 = a[0][1] * a[0][1] + a[0][2] * a[0][2] + a[1][2] * a[1][2];
    let q = (a[0][0] + a[1][1] + a[2][2]) / 3.0;
    let p2 = (a[0][0] - q).powi(2) + (a[1][1] - q).powi(2) + (a[2][2] - q).powi(2) + 2.0 * p1;
    let p = (p2 / 6.0).sqrt();
    if p.is_nan() || p <= 1e-12 {
        // A multiple of the identity: every direction is an eigenvector.
        return ([q * scale; 3], [0.0, 0.0, 1.0]);
    }
    let b = |i: usize, j: usize| (a[i][j] - if i == j { q } else { 0.0 }) / p;
    let det = b(0, 0) * (b(1, 1) * b(2, 2) - b(1, 2) * b(2, 1))
        - b(0, 1) * (b(1, 0) * b(2, 2) - b(1, 2) * b(2, 0))
        + b(0, 2) * (b(1, 0) * b(2, 1) - b(1, 1) * b(2, 0));
    let r = (det / 2.0).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    let l1 = q + 2.0 * p * phi.cos();
    let l3 = q + 2.0 * p * (phi + 2.0 * std::f64::consts::PI / 3.0).cos();
    let l2 = 3.0 * q - l1 - l3;
    let values = [l1 * scale, l2 * scale, l3 * scale];
    // Separation of the smallest eigenvalue decides whether rows of
    // A − λ3 I span a plane whose normal is the eigenvector.
    if l2 - l3 > 1e-6 * (l1 - l3).max(1e-300) {
        let rows = [
            [a[0][0] - l3, a[0][1], a[0][2]],
            [a[1][0], a[1][1] - l3, a[1][2]],
            [a[2][0], a[2][1], a[2][2] - l3],
        ];
        let candidates = [
            cross3(rows[0], rows[1]),
            cross3(rows[0], rows[2]),
            cross3(rows[1], rows[2]),
        ];
        let best = candidates
            .iter()
            .copied()
            .max_by(|x, y| dot3(*x, *x).total_cmp(&dot3(*y, *y)))
            .unwrap_or([0.0, 0.0, 1.0]);
        let n = norm3(best);
        if n > 1e-150 {
            return (values, best.map(|v| v / n));
        }
    }
    let (values, vectors) = eigen_sym3(m);
    (values, vectors[2])
}

/// Covariance accumulator (sums in `f64` about a reference point, which
/// keeps the sums small and the result exact to rounding).
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Moments {
    pub n: f64,
    pub s: [f64; 3],
    pub ss: [[f64; 3]; 3],
}

impl Moments {
    #[inline]
    pub fn add(&mut self, d: [f64; 3]) {
        self.n += 1.0;
        for a in 0..3 {
            self.s[a] += d[a];
            for b in a..3 {
                self.ss[a][b] += d[a] * d[b];
            }
        }
    }

    /// Mean offset from the reference point.
    pub fn mean(&self) -> [f64; 3] {
        self.s.map(|v| v / self.n)
    }

    /// Population covariance (divided by n) about the mean.
    pub fn covariance(&self) -> [[f64; 3]; 3] {
        let m = self.mean();
        let mut c = [[0.0; 3]; 3];
        for a in 0..3 {
            for b in a..3 {
                let v = self.ss[a][b] / self.n - m[a] * m[b];
                c[a][b] = v;
                c[b][a] = v;
            }
        }
        c
    }
}
