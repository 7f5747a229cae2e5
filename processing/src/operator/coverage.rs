//! Coverage on the design surface, for the operator page and the Foxglove
//! stream: the part's triangles grouped into at most a fixed number of
//! *regions*, and per region the share of its area measured so far, by
//! the same definition as the report ([`mobiscan_algorithms::inspect::analysis::coverage`]:
//! design-surface samples with a measured point within the radius,
//! weighted by triangle area).
//!
//! A part with few triangles has one region per triangle; a large one has
//! its triangles grouped by a grid over their centroids, coarsened until
//! at most `max_regions` cells are occupied, so what is sent per update is
//! bounded whatever the part (one byte per region) and the
//! triangle → region map goes out once.
//!
//! Wire formats (little-endian), served by the page server:
//! - `/api/coverage/regions` ([`REGIONS_MAGIC`] `MSR1`): `u32` triangles,
//!   `u32` regions, triangles × `u32` region of each triangle, regions ×
//!   `f32` area (m²). Sent once.
//! - `/api/coverage` ([`COVERAGE_MAGIC`] `MSV1`): `u32` regions, `f32` the
//!   covered fraction of the whole surface, regions × `u8` the covered share
//!   of each region × 255 (rounded). Replaced with every coverage update.
//!
//! ```
//! use mobiscan_algorithms::inspect::analysis::coverage;
//! use mobiscan_algorithms::mesh::TriangleMesh;
//! use mobiscan_processing::operator::coverage::{CoverageRegions, decode_coverage};
//! // A 1 m square of two triangles; points on its lower-left half.
//! let mesh = TriangleMesh::try_new(
//!     vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]],
//!     vec![[0, 1, 2], [0, 2, 3]],
//! ).unwrap();
//! let regions = CoverageRegions::new(&mesh, 1000);
//! assert_eq!(regions.len(), 2);
//! let points: Vec<[f64; 3]> = (0..50).flat_map(|i| (0..=i).map(move |j| {
//!     [i as f64 / 50.0, j as f64 / 50.0, 0.0]
//! })).collect();
//! let c = coverage(&mesh, &points, 0.02, 0.03, 10_000);
//! let shares = regions.shares(&c);
//! let bytes = regions.encode_coverage(&shares, c.fraction);
//! let (fraction, per_region) = decode_coverage(&bytes).unwrap();
//! assert!((f64::from(fraction) - c.fraction).abs() < 1e-6);
//! // The points reach a radius past the diagonal: a sliver of the other is measured.
//! assert!(per_region[0] > 240 && per_region[1] < 40, "{per_region:?}");
//! assert!((regions.fraction_of(&per_region) - c.fraction).abs() < 1.0 / 255.0);
//! ```

use mobiscan_algorithms::inspect::analysis::Coverage;
use mobiscan_algorithms::mesh::TriangleMesh;
use std::collections::HashMap;

/// Region map magic (`MSR1`).
pub const REGIONS_MAGIC: &[u8; 4] = b"MSR1";
/// Coverage update magic (`MSV1`).
pub const COVERAGE_MAGIC: &[u8; 4] = b"MSV1";
/// Default most regions (one byte each per update: 64 KiB at most).
pub const MAX_REGIONS: usize = 65_536;
/// A region counts as covered (on the page's count, and in colour) when
/// at least this share of it is measured.
pub const COVERED_SHARE: f32 = 0.5;

/// The part's triangles grouped into regions.
#[derive(Debug, Clone, PartialEq)]
pub struct CoverageRegions {
    region_of_triangle: Vec<u32>,
    triangle_area: Vec<f64>,
    area: Vec<f64>,
    centroid: Vec<[f64; 3]>,
}

impl CoverageRegions {
    /// Groups `mesh`'s triangles into at most `max_regions` regions (one
    /// per triangle when there are no more triangles than that).
    pub fn new(mesh: &TriangleMesh, max_regions: usize) -> Self {
        let n = mesh.triangles().len();
        let max_regions = max_regions.max(1);
        let triangle_area: Vec<f64> = (0..n).map(|t| mesh.triangle_area(t)).collect();
        let centre = |t: usize| {
            let [a, b, c] = mesh.corners(t);
            [0, 1, 2].map(|k| (a[k] + b[k] + c[k]) / 3.0)
        };
        #[allow(clippy::cast_possible_truncation)]
        let region_of_triangle: Vec<u32> = if n <= max_regions {
            (0..n as u32).collect()
        } else {
            // Grid cells over the centroids, coarsened until few enough.
            // The first edge is sized for a surface (a cell per
            // area / max_regions), not a filled volume, which would give a
            // surface only about max_regions^(2/3) cells.
            let (lo, _) = mesh.bounds();
            let total_area: f64 = triangle_area.iter().sum();
            #[allow(clippy::cast_precision_loss)]
            let mut edge = (total_area / max_regions as f64).sqrt().max(1e-9);
            loop {
                let mut ids: HashMap<[i64; 3], u32> = HashMap::new();
                let mut map = Vec::with_capacity(n);
                for t in 0..n {
                    let c = centre(t);
                    #[allow(clippy::cast_possible_truncation)]
                    let key = [0, 1, 2].map(|k| ((c[k] - lo[k]) / edge).floor() as i64);
                    let next = ids.len() as u32;
                    map.push(*ids.entry(key).or_insert(next));
                }
                if ids.len() <= max_regions {
                    break map;
                }
                edge *= 1.5;
            }
        };
        let regions = region_of_triangle
            .iter()
            .map(|&r| r as usize + 1)
            .max()
            .unwrap_or(0);
        let mut area = vec![0.0; regions];
        let mut weighted = vec![[0.0; 3]; regions];
        for (t, &r) in region_of_triangle.iter().enumerate() {
            let r = r as usize;
            area[r] += triangle_area[t];
            let c = centre(t);
            for k in 0..3 {
                weighted[r][k] += triangle_area[t] * c[k];
            }
        }
        let centroid = weighted
            .iter()
            .zip(&area)
            .map(|(w, &a)| if a > 0.0 { w.map(|v| v / a) } else { *w })
            .collect();
        Self {
            region_of_triangle,
            triangle_area,
            area,
            centroid,
        }
    }

    /// Regions.
    pub fn len(&self) -> usize {
        self.area.len()
    }

    /// No regions (an empty mesh).
    pub fn is_empty(&self) -> bool {
        self.area.is_empty()
    }

    /// The region of each triangle.
    pub fn region_of_triangle(&self) -> &[u32] {
        &self.region_of_triangle
    }

    /// Each region's area-weighted centre (world, m).
    pub fn centroids(&self) -> &[[f64; 3]] {
        &self.centroid
    }

    /// Each region's covered share from a [`Coverage`] of the same mesh
    /// (area-weighted over its triangles, as the whole fraction is).
    pub fn shares(&self, coverage: &Coverage) -> Vec<f32> {
        let mut covered = vec![0.0f64; self.len()];
        for (t, &r) in self.region_of_triangle.iter().enumerate() {
            let f = coverage
                .triangle_fraction
                .get(t)
                .copied()
                .map_or(0.0, f64::from);
            covered[r as usize] += f * self.triangle_area[t];
        }
        #[allow(clippy::cast_possible_truncation)]
        covered
            .iter()
            .zip(&self.area)
            .map(|(&c, &a)| if a > 0.0 { (c / a) as f32 } else { 0.0 })
            .collect()
    }

    /// The covered fraction of the whole surface from per-region shares
    /// as sent (`u8`, × 255): what the page computes.
    pub fn fraction_of(&self, per_region: &[u8]) -> f64 {
        let total: f64 = self.area.iter().sum();
        if total <= 0.0 {
            return 0.0;
        }
        let covered: f64 = self
            .area
            .iter()
            .zip(per_region)
            .map(|(&a, &s)| a * f64::from(s) / 255.0)
            .sum();
        covered / total
    }

    /// The region map, `MSR1` (see the module documentation).
    pub fn encode_regions(&self) -> Vec<u8> {
        let mut bytes =
            Vec::with_capacity(12 + 4 * self.region_of_triangle.len() + 4 * self.area.len());
        bytes.extend_from_slice(REGIONS_MAGIC);
        #[allow(clippy::cast_possible_truncation)]
        {
            bytes.extend_from_slice(&(self.region_of_triangle.len() as u32).to_le_bytes());
            bytes.extend_from_slice(&(self.area.len() as u32).to_le_bytes());
        }
        for r in &self.region_of_triangle {
            bytes.extend_from_slice(&r.to_le_bytes());
        }
        for a in &self.area {
            #[allow(clippy::cast_possible_truncation)]
            bytes.extend_from_slice(&(*a as f32).to_le_bytes());
        }
        bytes
    }

    /// A coverage update, `MSV1` (see the module documentation).
    pub fn encode_coverage(&self, shares: &[f32], fraction: f64) -> Vec<u8> {
        let mut bytes = Vec::with_capacity(12 + self.len());
        bytes.extend_from_slice(COVERAGE_MAGIC);
        #[allow(clippy::cast_possible_truncation)]
        {
            bytes.extend_from_slice(&(self.len() as u32).to_le_bytes());
            bytes.extend_from_slice(&(fraction as f32).to_le_bytes());
        }
        bytes.extend((0..self.len()).map(|r| share_byte(shares.get(r).copied().unwrap_or(0.0))));
        bytes
    }
}

/// A share (0..1) as sent: × 255, rounded.
pub fn share_byte(share: f32) -> u8 {
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let b = (share.clamp(0.0, 1.0) * 255.0).round() as u8;
    b
}

/// The colour of a region's share, as the page draws it: not covered
/// (dark red) → covered (green), linear in the share.
pub fn share_rgb(share: f32) -> [u8; 3] {
    let s = share.clamp(0.0, 1.0);
    let lerp = |a: f32, b: f32| {
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let v = (a + (b - a) * s).round().clamp(0.0, 255.0) as u8;
        v
    };
    [lerp(170.0, 40.0), lerp(50.0, 200.0), lerp(50.0, 80.0)]
}

/// Reads an `MSV1` coverage update: the whole fraction and the per-region
/// bytes; `None` when malformed.
pub fn decode_coverage(bytes: &[u8]) -> Option<(f32, Vec<u8>)> {
    if bytes.get(..4)? != COVERAGE_MAGIC {
        return None;
    }
    let n = u32::from_le_bytes(bytes.get(4..8)?.try_into().ok()?) as usize;
    let fraction = f32::from_le_bytes(bytes.get(8..12)?.try_into().ok()?);
    let body = bytes.get(12..12usize.checked_add(n)?)?;
    Some((fraction, body.to_vec()))
}

/// Reads an `MSR1` region map: the region of each triangle and each
/// region's area; `None` when malformed.
pub fn decode_regions(bytes: &[u8]) -> Option<(Vec<u32>, Vec<f32>)> {
    if bytes.get(..4)? != REGIONS_MAGIC {
        return None;
    }
    let t = u32::from_le_bytes(bytes.get(4..8)?.try_into().ok()?) as usize;
    let r = u32::from_le_bytes(bytes.get(8..12)?.try_into().ok()?) as usize;
    let map_end = 12usize.checked_add(t.checked_mul(4)?)?;
    let end = map_end.checked_add(r.checked_mul(4)?)?;
    let map = bytes.get(12..map_end)?;
    let areas = bytes.get(map_end..end)?;
    let word = |c: &[u8]| <[u8; 4]>::try_from(c).ok();
    Some((
        map.chunks_exact(4)
            .filter_map(word)
            .map(u32::from_le_bytes)
            .collect(),
        areas
            .chunks_exact(4)
            .filter_map(word)
            .map(f32::from_le_bytes)
            .collect(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The unit square [0, 1]² at z = 0, `n` × `n` cells of two triangles.
    fn grid(n: usize) -> TriangleMesh {
        let mut mesh = mobiscan_algorithms::mesh::shapes::grid_plane(1.0, 1.0, n, n);
        mesh.map_vertices(|[x, y, z]| [x + 0.5, y + 0.5, z]);
        mesh
    }

    #[test]
    fn large_meshes_are_grouped_into_at_most_the_bound() {
        let mesh = grid(60); // 7200 triangles
        let regions = CoverageRegions::new(&mesh, 500);
        // A grid sized for the surface: 225 regions (one sized for a filled
        // volume gave 64).
        assert!(
            regions.len() <= 500 && regions.len() > 200,
            "{}",
            regions.len()
        );
        assert_eq!(regions.region_of_triangle().len(), 7200);
        let total: f64 = regions.area.iter().sum();
        assert!((total - 1.0).abs() < 1e-9);
        let (map, areas) = decode_regions(&regions.encode_regions()).unwrap();
        assert_eq!(map, regions.region_of_triangle());
        assert_eq!(areas.len(), regions.len());
        assert!(decode_regions(&regions.encode_regions()[..20]).is_none());
        assert!(decode_coverage(b"MSV1\xff\xff\xff\xff").is_none());
    }

    #[test]
    fn shares_weight_triangles_by_area_like_the_report() {
        let mesh = grid(4);
        let regions = CoverageRegions::new(&mesh, 4);
        let c = Coverage {
            fraction: 0.0,
            area: 1.0,
            samples: 0,
            measured_samples: 0,
            radius: 0.0,
            triangle_fraction: (0..32)
                .map(|t| if t % 2 == 0 { 1.0 } else { 0.0 })
                .collect(),
        };
        let shares = regions.shares(&c);
        // Each region's share is its triangles' area-weighted mean.
        for (r, share) in shares.iter().enumerate() {
            let (mut covered, mut area) = (0.0, 0.0);
            for t in 0..32 {
                if regions.region_of_triangle()[t] as usize == r {
                    area += mesh.triangle_area(t);
                    covered += mesh.triangle_area(t) * f64::from(c.triangle_fraction[t]);
                }
            }
            assert!((f64::from(*share) - covered / area).abs() < 1e-6);
        }
        let whole: f64 = shares
            .iter()
            .zip(&regions.area)
            .map(|(s, a)| f64::from(*s) * a)
            .sum();
        assert!((whole - 0.5).abs() < 1e-6, "{whole}");
        let bytes = regions.encode_coverage(&shares, 0.5);
        let (_, per_region) = decode_coverage(&bytes).unwrap();
        assert!((regions.fraction_of(&per_region) - 0.5).abs() < 1.0 / 255.0);
        assert_eq!(share_rgb(0.0), [170, 50, 50]);
        assert_eq!(share_rgb(1.0), [40, 200, 80]);
    }
}
