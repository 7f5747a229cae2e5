//! Local shape descriptors at key points: the paper's Regional Mean Feature
//! Descriptor as written (`rmfd-paper`), a repaired variant (`rmfd`), and
//! FPFH (Rusu 2009) as the established baseline.
//!
//! # `rmfd-paper`: eqs. 4–5 exactly as stated, and why it degenerates
//!
//! For a key point `p` the neighbourhood `N(p)` is every point within `r`;
//! its centroid `c` (eq. 4) is subtracted; PCA of the centred set gives axes
//! `u1, u2, u3`; the centred points are projected on them and the descriptor
//! is the means, variances and covariances of the projections (eq. 5):
//! `[μx, μy, μz, σx², σy², σz², cov_xy, cov_xz, cov_yz]`. It is computed here
//! literally, projection by projection. But after centring on the centroid
//! every mean is zero by construction, and in the PCA frame the covariance
//! matrix is diagonal, so the covariances are zero and the variances are the
//! eigenvalues `λ1 ≥ λ2 ≥ λ3`: six of the nine numbers are rounding noise and
//! the descriptor is the eigenvalue triple. On a smooth surface with a fixed
//! radius `λ1 ≈ λ2 ≈ r²/4` everywhere (they measure the disc, not the
//! shape) and only `λ3` carries curvature, so nearly every key point looks
//! like every other, and the sign ambiguity of the PCA axes (which would make
//! any signed statistic unstable) is hidden only because the signed numbers
//! are zero anyway. Matching it is done exactly as the paper says: Euclidean
//! distance on the raw nine numbers.
//!
//! # `rmfd`: the repair
//!
//! The idea kept: first and second moments of the key point's neighbourhood
//! projected into a local frame, nine numbers, cheap to compute (one radius
//! query, no histograms). What is changed, and why:
//!
//! 1. **Moments about the key point, not the centroid.** Heights above the
//!    tangent plane through `p` are what a surface's shape is; about the
//!    centroid they average to zero by construction.
//! 2. **A frame without sign or order ambiguity.** Only one axis is used: the
//!    normal `z`, from the distance-weighted covariance about `p` (as SHOT's
//!    local reference frame, weights `r − d`), with its sign taken from the
//!    consistently oriented point normal. The two tangent axes are not used
//!    at all: on near-isotropic patches their order and signs flip from one
//!    scan to the next, so every statistic is made invariant to rotation
//!    about `z` instead.
//! 3. **Regional sub-volumes.** The neighbourhood is split into three shells
//!    of equal area by distance from `p` (boundaries `r/√3`, `r√(2/3)`, `r`),
//!    and the statistics are taken per shell: a smooth surface is described
//!    by how it curves at three scales, not by one average.
//!
//! Per shell `k`, with heights `h = (q − p)·z` and in-plane angle `θ`:
//! the mean height `h̄_k / r` (mean curvature at that scale), the height
//! spread `σ_k / r` (anisotropy and roughness), and the magnitude of the
//! second azimuthal harmonic `|Σ h e^{2iθ}| / (m_k r)` (how differently the
//! surface bends in its two principal directions, independent of which
//! tangent axis is which). The nine numbers are ordered like the paper's,
//! `[means; spreads; harmonics]`. Before matching, each dimension is divided
//! by its spread over both clouds' descriptors (pooled, so both clouds get
//! the same scaling), since the dimensions have different natural ranges.
//!
//! # `fpfh`
//!
//! As Open3D's `compute_fpfh_feature`: for every point the simplified point
//! feature histogram (11 bins each for the angles α, φ, θ of the Darboux
//! frame between the point and each neighbour, each histogram summing to
//! 100), then per key point its own SPFH plus the neighbours' SPFH weighted
//! by `1 / d²` and renormalised. Neighbours: within `r`, at most 100.
//!
//! ```
//! use mobiscan_algorithms::geometry::{grid::Grid, normals};
//! use mobiscan_algorithms::register::descriptor::{rmfd, rmfd_paper, DescriptorInput};
//! // A sphere cap: the repaired descriptor sees its curvature, the paper's
//! // has zeros where the means and covariances should be.
//! let points: Vec<[f32; 3]> = (0..4000)
//!     .map(|i| {
//!         let z = 1.0 - i as f32 / 4000.0;
//!         let r = (1.0 - z * z).sqrt();
//!         let a = i as f32 * 2.399963;
//!         [r * a.cos(), r * a.sin(), z]
//!     })
//!     .collect();
//! let est = normals::estimate(&points, &normals::NormalConfig::default())?;
//! let oriented = normals::orient(&points, est.normals, &normals::Orientation::TowardsViewpoint([0.0, 0.0, 3.0]))?;
//! let grid = Grid::build(&points, 0.3)?;
//! let input = DescriptorInput { grid: &grid, normals: &oriented, radius: 0.3 };
//! let paper = rmfd_paper(&input, &[1000]);
//! let repaired = rmfd(&input, &[1000]);
//! let d = paper[0].ok_or("no descriptor")?;
//! assert!(d[0].abs() < 1e-6 && d[6].abs() < 1e-6);
//! let d = repaired[0].ok_or("no descriptor")?;
//! assert!(d[2] < -0.05); // the outer shell bends away from the outward normal
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use rayon::prelude::*;

use crate::geometry::grid::Grid;
use crate::geometry::{
    Moments, cross3, diff, dot3, eigen_sym3, norm3, smallest_eigen_sym3, to_f64,
};

/// Dimensions of RMFD (both variants).
pub const RMFD_DIM: usize = 9;
/// Dimensions of FPFH.
pub const FPFH_DIM: usize = 33;

/// What a descriptor is computed from: an indexed cloud, its oriented
/// normals and the neighbourhood radius.
#[derive(Debug, Clone, Copy)]
pub struct DescriptorInput<'a> {
    /// The cloud, bucketed (cells of about the radius are fastest).
    pub grid: &'a Grid<'a>,
    /// Oriented unit normals, one per point (zero where undefined).
    pub normals: &'a [[f32; 3]],
    /// Neighbourhood radius.
    pub radius: f64,
}

/// Fewest neighbours a descriptor is computed from.
pub const MIN_NEIGHBOURS: usize = 8;

/// The paper's RMFD (eqs. 4–5) at each key point; `None` where the
/// neighbourhood has fewer than [`MIN_NEIGHBOURS`] points.
pub fn rmfd_paper(input: &DescriptorInput<'_>, keypoints: &[u32]) -> Vec<Option<[f32; RMFD_DIM]>> {
    let points = input.grid.points();
    let r = input.radius;
    keypoints
        .par_iter()
        .map_init(Vec::new, |near, &k| {
            let p = points[k as usize];
            input.grid.within(&p, r, near);
            if near.len() < MIN_NEIGHBOURS {
                return None;
            }
            // Eq. 4: the centroid (accumulated about p for precision).
            let mut m = Moments::default();
            for &j in near.iter() {
                m.add(diff(points[j as usize], p));
            }
            let c = m.mean();
            // PCA of the centred set: u1, u2, u3 by decreasing variance.
            let (_, axes) = eigen_sym3(m.covariance());
            // Project the centred points and take the statistics of eq. 5,
            // literally.
            #[allow(clippy::cast_precision_loss)]
            let n = near.len() as f64;
            let proj: Vec<[f64; 3]> = near
                .iter()
                .map(|&j| {
                    let d = diff(points[j as usize], p);
                    let centred = [d[0] - c[0], d[1] - c[1], d[2] - c[2]];
                    axes.map(|u| dot3(centred, u))
                })
                .collect();
            let mu = [0, 1, 2].map(|a| proj.iter().map(|x| x[a]).sum::<f64>() / n);
            let cov = |a: usize, b: usize| {
                proj.iter()
                    .map(|x| (x[a] - mu[a]) * (x[b] - mu[b]))
                    .sum::<f64>()
                    / n
            };
            let d = [
                mu[0],
                mu[1],
                mu[2],
                cov(0, 0),
                cov(1, 1),
                cov(2, 2),
                cov(0, 1),
                cov(0, 2),
                cov(1, 2),
            ];
            #[allow(clippy::cast_possible_truncation)]
            Some(d.map(|v| v as f32))
        })
        .collect()
}

/// The repaired RMFD at each key point; `None` where the key point has no
/// normal or a shell has fewer than 3 points.
pub fn rmfd(input: &DescriptorInput<'_>, keypoints: &[u32]) -> Vec<Option<[f32; RMFD_DIM]>> {
    let points = input.grid.points();
    let r = input.radius;
    let inner = r / 3f64.sqrt();
    let middle = r * (2.0f64 / 3.0).sqrt();
    keypoints
        .par_iter()
        .map_init(Vec::new, |near, &k| {
            let p = points[k as usize];
            let normal = to_f64(input.normals[k as usize]);
            if normal == [0.0; 3] {
                return None;
            }
            input.grid.within(&p, r, near);
            if near.len() < MIN_NEIGHBOURS {
                return None;
            }
            // Distance-weighted covariance about p (SHOT's frame): its
            // smallest axis is the normal over the whole support.
            let mut cov = [[0.0f64; 3]; 3];
            let mut wsum = 0.0;
            for &j in near.iter() {
                let d = diff(points[j as usize], p);
                let w = (r - norm3(d)).max(0.0);
                wsum += w;
                for a in 0..3 {
                    for b in 0..3 {
                        cov[a][b] += w * d[a] * d[b];
                    }
                }
            }
            if wsum.is_nan() || wsum <= 0.0 {
                return None;
            }
            let (values, mut z) = smallest_eigen_sym3(cov);
            if values[1].is_nan() || values[1] <= 1e-12 * values[0] {
                return None;
            }
            if dot3(z, normal) < 0.0 {
                z = z.map(|c| -c);
            }
            // Any tangent basis: the statistics do not depend on it.
            let helper = if z[0].abs() < 0.9 {
                [1.0, 0.0, 0.0]
            } else {
                [0.0, 1.0, 0.0]
            };
            let e1 = {
                let v = cross3(z, helper);
                let l = norm3(v);
                v.map(|c| c / l)
            };
            let e2 = cross3(z, e1);
            let mut shells = [Shell::default(); 3];
            for &j in near.iter() {
                if j == k {
                    continue;
                }
                let d = diff(points[j as usize], p);
                let dist = norm3(d);
                let shell = if dist < inner {
                    0
                } else if dist < middle {
                    1
                } else {
                    2
                };
                let (x, y, h) = (dot3(d, e1), dot3(d, e2), dot3(d, z));
                shells[shell].add(x, y, h);
            }
            if shells.iter().any(|s| s.m < 3.0) {
                return None;
            }
            let mut out = [0.0f32; RMFD_DIM];
            for (i, s) in shells.iter().enumerate() {
                let mean = s.sh / s.m;
                let var = (s.shh / s.m - mean * mean).max(0.0);
                let harmonic = (s.sc * s.sc + s.ss * s.ss).sqrt() / s.m;
                #[allow(clippy::cast_possible_truncation)]
                {
                    out[i] = (mean / r) as f32;
                    out[3 + i] = (var.sqrt() / r) as f32;
                    out[6 + i] = (harmonic / r) as f32;
                }
            }
            Some(out)
        })
        .collect()
}

/// Per-shell sums for [`rmfd`].
#[derive(Debug, Clone, Copy, Default)]
struct Shell {
    m: f64,
    sh: f64,
    shh: f64,
    /// `Σ h cos 2θ`.
    sc: f64,
    /// `Σ h sin 2θ`.
    ss: f64,
}

impl Shell {
    fn add(&mut self, x: f64, y: f64, h: f64) {
        self.m += 1.0;
        self.sh += h;
        self.shh += h * h;
        let rho2 = x * x + y * y;
        if rho2 > 0.0 {
            self.sc += h * (x * x - y * y) / rho2;
            self.ss += h * 2.0 * x * y / rho2;
        }
    }
}

/// FPFH at each key point (Open3D's definition); `None` where the key
/// point or all its neighbours lack normals or it has no neighbours.
pub fn fpfh(
    input: &DescriptorInput<'_>,
    keypoints: &[u32],
    max_neighbours: usize,
) -> Vec<Option<[f32; FPFH_DIM]>> {
    let points = input.grid.points();
    let normals = input.normals;
    let r = input.radius;
    let n = points.len();
    // Neighbourhoods of the key points; the SPFH is needed at them and at
    // their neighbours.
    let hood = |i: usize, near: &mut Vec<u32>, scratch: &mut Vec<(f64, u32)>| {
        input
            .grid
            .within_nearest(&points[i], r, max_neighbours, near, scratch);
    };
    let lists: Vec<Vec<u32>> = keypoints
        .par_iter()
        .map_init(
            || (Vec::new(), Vec::new()),
            |(near, scratch), &k| {
                hood(k as usize, near, scratch);
                near.clone()
            },
        )
        .collect();
    let mut needed = vec![false; n];
    for list in &lists {
        for &j in list {
            needed[j as usize] = true;
        }
    }
    // Key points whose own neighbourhood is already listed.
    let mut listed: Vec<Option<u32>> = vec![None; n];
    for (slot, &k) in keypoints.iter().enumerate() {
        needed[k as usize] = true;
        #[allow(clippy::cast_possible_truncation)]
        {
            listed[k as usize] = Some(slot as u32);
        }
    }
    let spfh: Vec<Option<[f64; FPFH_DIM]>> = (0..n)
        .into_par_iter()
        .map_init(
            || (Vec::new(), Vec::new()),
            |(near, scratch), i| {
                if !needed[i] || normals[i] == [0.0; 3] {
                    return None;
                }
                if let Some(slot) = listed[i] {
                    return spfh_of(points, normals, i, &lists[slot as usize]);
                }
                hood(i, near, scratch);
                spfh_of(points, normals, i, near)
            },
        )
        .collect();
    keypoints
        .par_iter()
        .zip(lists.par_iter())
        .map(|(&k, near)| {
            let own = spfh[k as usize]?;
            let p = points[k as usize];
            let mut hist = [0.0f64; FPFH_DIM];
            let mut sum = [0.0f64; 3];
            for &j in near {
                if j == k {
                    continue;
                }
                let Some(other) = &spfh[j as usize] else {
                    continue;
                };
                let d = diff(points[j as usize], p);
                let d2 = dot3(d, d);
                if d2 == 0.0 {
                    continue;
                }
                for b in 0..FPFH_DIM {
                    let v = other[b] / d2;
                    hist[b] += v;
                    sum[b / 11] += v;
                }
            }
            for b in 0..FPFH_DIM {
                let s = sum[b / 11];
                let scaled = if s > 0.0 { hist[b] * 100.0 / s } else { 0.0 };
                hist[b] = scaled + own[b];
            }
            #[allow(clippy::cast_possible_truncation)]
            Some(hist.map(|v| v as f32))
        })
        .collect()
}

/// The simplified point feature histogram of point `i`.
fn spfh_of(
    points: &[[f32; 3]],
    normals: &[[f32; 3]],
    i: usize,
    near: &[u32],
) -> Option<[f64; FPFH_DIM]> {
    let others: Vec<u32> = near
        .iter()
        .copied()
        .filter(|&j| j as usize != i && normals[j as usize] != [0.0; 3])
        .collect();
    if others.is_empty() {
        return None;
    }
    #[allow(clippy::cast_precision_loss)]
    let increment = 100.0 / others.len() as f64;
    let mut hist = [0.0f64; FPFH_DIM];
    let (p1, n1) = (to_f64(points[i]), to_f64(normals[i]));
    for &j in &others {
        let (p2, n2) = (to_f64(points[j as usize]), to_f64(normals[j as usize]));
        let Some([f0, f1, f2]) = pair_features(p1, n1, p2, n2) else {
            continue;
        };
        let bin = |v: f64| -> usize {
            #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
            let b = v.floor().clamp(0.0, 10.0) as usize;
            b
        };
        hist[bin(11.0 * (f0 + std::f64::consts::PI) / (2.0 * std::f64::consts::PI))] += increment;
        hist[11 + bin(11.0 * (f1 + 1.0) * 0.5)] += increment;
        hist[22 + bin(11.0 * (f2 + 1.0) * 0.5)] += increment;
    }
    Some(hist)
}

/// The Darboux-frame angles between two oriented points, in the order
/// Open3D bins them: (θ as atan2, α, φ) — `None` when undefined.
fn pair_features(p1: [f64; 3], n1: [f64; 3], p2: [f64; 3], n2: [f64; 3]) -> Option<[f64; 3]> {
    let mut dp = [p2[0] - p1[0], p2[1] - p1[1], p2[2] - p1[2]];
    let len = norm3(dp);
    if len == 0.0 {
        return None;
    }
    let (mut a, mut b) = (n1, n2);
    let angle1 = dot3(n1, dp) / len;
    let angle2 = dot3(n2, dp) / len;
    // The source of the frame is the point whose normal makes the smaller
    // angle with the line between them (acos is decreasing, so compare the
    // cosines).
    let f2 = if angle1.abs() < angle2.abs() {
        a = n2;
        b = n1;
        dp = dp.map(|c| -c);
        -angle2
    } else {
        angle1
    };
    let v = cross3(dp, a);
    let vn = norm3(v);
    if vn == 0.0 {
        return None;
    }
    let v = v.map(|c| c / vn);
    let w = cross3(a, v);
    let f1 = dot3(v, b);
    let f0 = dot3(w, b).atan2(dot3(a, b));
    Some([f0, f1, f2])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::normals::{NormalConfig, Orientation, estimate, orient};

    fn cap(n: usize, curvature: f32) -> Vec<[f32; 3]> {
        (0..n * n)
            .map(|i| {
                let x = (i % n) as f32 / n as f32 - 0.5;
                let y = (i / n) as f32 / n as f32 - 0.5;
                [x, y, 0.5 * curvature * (x * x + 0.3 * y * y)]
            })
            .collect()
    }

    fn describe(points: &[[f32; 3]], k: u32) -> ([f32; 9], [f32; 9], [f32; 33]) {
        let grid = Grid::build(points, 0.15).unwrap();
        let est = estimate(points, &NormalConfig::default()).unwrap();
        let normals = orient(
            points,
            est.normals,
            &Orientation::TowardsViewpoint([0.0, 0.0, 5.0]),
        )
        .unwrap();
        let input = DescriptorInput {
            grid: &grid,
            normals: &normals,
            radius: 0.15,
        };
        (
            rmfd_paper(&input, &[k])[0].unwrap(),
            rmfd(&input, &[k])[0].unwrap(),
            fpfh(&input, &[k], 100)[0].unwrap(),
        )
    }

    #[test]
    fn paper_descriptor_is_the_eigenvalues_and_zeros() {
        let points = cap(60, 2.0);
        let (paper, _, _) = describe(&points, 30 * 60 + 30);
        for i in [0, 1, 2, 6, 7, 8] {
            assert!(paper[i].abs() < 1e-7, "{paper:?}");
        }
        assert!(paper[3] >= paper[4] && paper[4] >= paper[5] && paper[5] > 0.0);
    }

    #[test]
    fn descriptors_are_rigid_invariant() {
        let points = cap(60, 2.0);
        let t =
            crate::register::transform::from_rotation_vector([0.4, -1.0, 2.2], [3.0, 1.0, -2.0]);
        let moved: Vec<[f32; 3]> = points
            .iter()
            .map(|p| crate::geometry::to_f32(crate::register::transform::apply(&t, to_f64(*p))))
            .collect();
        let k = 30 * 60 + 25;
        let (a_paper, a, af) = describe(&points, k);
        // The viewpoint must move with the cloud for the normal signs.
        let grid = Grid::build(&moved, 0.15).unwrap();
        let est = estimate(&moved, &NormalConfig::default()).unwrap();
        let view = crate::register::transform::apply(&t, [0.0, 0.0, 5.0]);
        let normals = orient(&moved, est.normals, &Orientation::TowardsViewpoint(view)).unwrap();
        let input = DescriptorInput {
            grid: &grid,
            normals: &normals,
            radius: 0.15,
        };
        let b_paper = rmfd_paper(&input, &[k])[0].unwrap();
        let b = rmfd(&input, &[k])[0].unwrap();
        let bf = fpfh(&input, &[k], 100)[0].unwrap();
        for i in 3..6 {
            assert!((a_paper[i] - b_paper[i]).abs() < 1e-5 * a_paper[3]);
        }
        for i in 0..9 {
            assert!((a[i] - b[i]).abs() < 1e-3, "{a:?} vs {b:?}");
        }
        for i in 0..33 {
            assert!((af[i] - bf[i]).abs() < 0.5, "{af:?} vs {bf:?}");
        }
    }

    #[test]
    fn repaired_descriptor_tells_curvatures_apart() {
        let flat = describe(&cap(60, 0.0), 30 * 60 + 30).1;
        let bent = describe(&cap(60, 3.0), 30 * 60 + 30).1;
        assert!(flat[0].abs() < 1e-4 && flat[2].abs() < 1e-4);
        // Bending towards +z (the normal side) gives positive mean heights
        // that grow with the shell radius.
        assert!(
            bent[2] > bent[1] && bent[1] > bent[0] && bent[0] > 0.0,
            "{bent:?}"
        );
        // Anisotropic bending (x curves more than y) shows in the harmonics.
        assert!(bent[8] > 1e-3, "{bent:?}");
    }
}
