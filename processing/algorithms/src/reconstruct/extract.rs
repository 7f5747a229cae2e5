//! The zero level set of a [`TsdfVolume`] as a triangle mesh, by marching
//! tetrahedra.
//!
//! Each lattice cube is cut into the six tetrahedra of the Kuhn (Freudenthal)
//! triangulation, all sharing the cube's main diagonal. That triangulation
//! cuts every cube face along the diagonal from its lowest to its highest
//! corner, the same way on both sides of the face, so the tetrahedra of
//! neighbouring cubes meet face to face and the surface has no cracks: unlike
//! marching cubes there are no ambiguous faces to resolve and no 256-case
//! table to get right. Within a tetrahedron the field is linear, so the
//! surface there is one plane, a triangle or a quad, whose orientation
//! follows from which corners are negative; the tables are derived from that
//! rule when first used, not typed in.
//!
//! Every surface vertex lies on a lattice edge and is named by that edge
//! (lower corner, direction), so triangles of neighbouring cubes share their
//! vertices exactly and the mesh is manifold with consistently oriented
//! faces, normals pointing to positive values (out of the material).
//!
//! A cube is used only when all eight corners have at least the minimum
//! weight (so the surface ends at the edge of what was measured instead of
//! closing over unobserved space), and a crossing between two saturated
//! values (−1 to +1, a jump between two truncation bands rather than a
//! surface) is ignored.

use std::collections::HashMap;
use std::sync::LazyLock;

use rayon::prelude::*;

use super::tsdf::{BLOCK_SIDE, TsdfVolume, local_index};

/// A cube's corner `c` (bits: x = 1, y = 2, z = 4) as an offset.
fn corner_offset(c: usize) -> [i64; 3] {
    [(c & 1) as i64, ((c >> 1) & 1) as i64, ((c >> 2) & 1) as i64]
}

/// The Kuhn tetrahedra: for each ordering of the axes, the chain from
/// corner 0 to corner 7 that adds one axis at a time.
fn kuhn_tetrahedra() -> [[usize; 4]; 6] {
    let perms = [
        [0, 1, 2],
        [0, 2, 1],
        [1, 0, 2],
        [1, 2, 0],
        [2, 0, 1],
        [2, 1, 0],
    ];
    perms.map(|[a, b, _]| [0, 1 << a, (1 << a) | (1 << b), 7])
}

/// A lattice edge of a cube: two comparable corners, lower first.
type Edge = (usize, usize);

/// The surface inside one tetrahedron: a polygon (3 or 4 edges) in
/// counter-clockwise order seen from the positive side.
type Polygon = Vec<Edge>;

/// For each tetrahedron and each sign pattern of its corners (bit `k` set
/// when corner `k` is negative), the oriented polygon.
static TABLES: LazyLock<Vec<[Option<Polygon>; 16]>> = LazyLock::new(|| {
    kuhn_tetrahedra()
        .iter()
        .map(|tet| std::array::from_fn(|case| polygon(tet, case)))
        .collect()
});

fn edge(a: usize, b: usize) -> Edge {
    // In a Kuhn tetrahedron every two corners are comparable (one's bits
    // contain the other's), so the one with fewer bits is the lower.
    if a.count_ones() < b.count_ones() {
        (a, b)
    } else {
        (b, a)
    }
}

fn polygon(tet: &[usize; 4], case: usize) -> Option<Polygon> {
    let negative: Vec<usize> = (0..4)
        .filter(|k| case & (1 << k) != 0)
        .map(|k| tet[k])
        .collect();
    let positive: Vec<usize> = (0..4)
        .filter(|k| case & (1 << k) == 0)
        .map(|k| tet[k])
        .collect();
    let mut cycle = match (negative.as_slice(), positive.as_slice()) {
        ([n], [p0, p1, p2]) => vec![edge(*n, *p0), edge(*n, *p1), edge(*n, *p2)],
        ([n0, n1, n2], [p]) => vec![edge(*n0, *p), edge(*n1, *p), edge(*n2, *p)],
        ([n0, n1], [p0, p1]) => vec![
            edge(*n0, *p0),
            edge(*n0, *p1),
            edge(*n1, *p1),
            edge(*n1, *p0),
        ],
        _ => return None,
    };
    // Orientation: with −1 on the negative corners and +1 on the positive
    // ones the surface passes through the edge midpoints and the gradient
    // points from the negative corners' centroid to the positive ones'. The
    // real polygon (any crossing parameters in (0, 1]) is a continuous
    // deformation of that one that never degenerates, so it has the same
    // orientation.
    let mid = |e: &Edge| {
        let (a, b) = (corner_offset(e.0), corner_offset(e.1));
        [0, 1, 2].map(|k| 0.5 * (a[k] + b[k]) as f64)
    };
    let centroid = |set: &[usize]| {
        let n = set.len() as f64;
        [0, 1, 2].map(|k| set.iter().map(|&c| corner_offset(c)[k] as f64).sum::<f64>() / n)
    };
    let (m0, m1, m2) = (mid(&cycle[0]), mid(&cycle[1]), mid(&cycle[2]));
    let u = [0, 1, 2].map(|k| m1[k] - m0[k]);
    let w = [0, 1, 2].map(|k| m2[k] - m0[k]);
    let normal = [
        u[1] * w[2] - u[2] * w[1],
        u[2] * w[0] - u[0] * w[2],
        u[0] * w[1] - u[1] * w[0],
    ];
    let (cn, cp) = (centroid(&negative), centroid(&positive));
    let outward: f64 = (0..3).map(|k| normal[k] * (cp[k] - cn[k])).sum();
    if outward < 0.0 {
        cycle.reverse();
    }
    Some(cycle)
}

/// Extraction settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExtractConfig {
    /// A cube is used only when every corner has at least this weight.
    pub min_weight: f32,
}

/// The surface as indexed triangles (before fragment removal), vertices in
/// the volume's local coordinates.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RawSurface {
    /// Vertex positions.
    pub vertices: Vec<[f64; 3]>,
    /// Triangles, counter-clockwise seen from outside.
    pub triangles: Vec<[u32; 3]>,
}

/// A surface vertex named by its lattice edge: the lower corner's lattice
/// coordinates and the direction bits.
type EdgeKey = ([i64; 3], u8);

/// A triangle before vertices are shared: each corner's edge and position.
type LooseTriangle = [(EdgeKey, [f64; 3]); 3];

/// Marching tetrahedra over every allocated block.
pub fn extract(volume: &TsdfVolume, config: &ExtractConfig) -> RawSurface {
    let tables = &*TABLES;
    let tets = kuhn_tetrahedra();
    let side = BLOCK_SIDE as i64;
    let voxel = volume.voxel();
    // Per block, in block order: triangles as three (edge key, position).
    let per_block: Vec<Vec<LooseTriangle>> = (0..volume.keys().len())
        .into_par_iter()
        .map(|b| {
            let key = volume.keys()[b];
            // The block and its seven neighbours in +x, +y, +z (by corner bits).
            let neighbours: [Option<u32>; 8] = std::array::from_fn(|c| {
                let o = corner_offset(c);
                #[allow(clippy::cast_possible_truncation)]
                let k = [0, 1, 2].map(|a| key[a] + o[a] as i32);
                volume.find(k)
            });
            let base = key.map(|c| i64::from(c) * side);
            let mut out = Vec::new();
            let mut values = [0f32; 8];
            for z in 0..BLOCK_SIDE {
                for y in 0..BLOCK_SIDE {
                    'cube: for x in 0..BLOCK_SIDE {
                        let mut negative = 0u8;
                        for (c, value) in values.iter_mut().enumerate() {
                            let local = [x + (c & 1), y + ((c >> 1) & 1), z + ((c >> 2) & 1)];
                            let mut which = 0;
                            let mut inside = [0usize; 3];
                            for a in 0..3 {
                                if local[a] == BLOCK_SIDE {
                                    which |= 1 << a;
                                } else {
                                    inside[a] = local[a];
                                }
                            }
                            let Some(n) = neighbours[which] else {
                                continue 'cube;
                            };
                            let block = volume.block(n as usize);
                            let i = local_index(inside);
                            if block.weight[i] < config.min_weight {
                                continue 'cube;
                            }
                            *value = block.tsdf[i];
                            if *value < 0.0 {
                                negative |= 1 << c;
                            }
                        }
                        if negative == 0 || negative == 0xff {
                            continue;
                        }
                        #[allow(clippy::cast_possible_wrap)]
                        let origin = [base[0] + x as i64, base[1] + y as i64, base[2] + z as i64];
                        for (t, tet) in tets.iter().enumerate() {
                            let case = (0..4)
                                .filter(|&k| negative & (1 << tet[k]) != 0)
                                .fold(0, |acc, k| acc | (1 << k));
                            let Some(cycle) = &tables[t][case] else {
                                continue;
                            };
                            // A jump between two saturated values is the
                            // seam of two truncation bands, not a surface.
                            if cycle
                                .iter()
                                .any(|&(a, b)| values[a].abs() >= 0.999 && values[b].abs() >= 0.999)
                            {
                                continue;
                            }
                            let vertex = |&(a, b): &Edge| {
                                let (oa, ob) = (corner_offset(a), corner_offset(b));
                                let lower = [0, 1, 2].map(|k| origin[k] + oa[k]);
                                let (fa, fb) = (f64::from(values[a]), f64::from(values[b]));
                                let t = (fa / (fa - fb)).clamp(0.0, 1.0);
                                #[allow(clippy::cast_precision_loss)]
                                let p = [0, 1, 2].map(|k| {
                                    (lower[k] as f64 + t * (ob[k] - oa[k]) as f64) * voxel
                                });
                                #[allow(clippy::cast_possible_truncation)]
                                let dir = (b ^ a) as u8;
                                ((lower, dir), p)
                            };
                            let corners: Vec<(EdgeKey, [f64; 3])> =
                                cycle.iter().map(vertex).collect();
                            if corners.len() == 3 {
                                out.push([corners[0], corners[1], corners[2]]);
                            } else {
                                // Split the quad along its shorter diagonal.
                                let d02 = dist2(corners[0].1, corners[2].1);
                                let d13 = dist2(corners[1].1, corners[3].1);
                                if d02 <= d13 {
                                    out.push([corners[0], corners[1], corners[2]]);
                                    out.push([corners[0], corners[2], corners[3]]);
                                } else {
                                    out.push([corners[1], corners[2], corners[3]]);
                                    out.push([corners[1], corners[3], corners[0]]);
                                }
                            }
                        }
                    }
                }
            }
            out
        })
        .collect();
    let total: usize = per_block.iter().map(Vec::len).sum();
    let mut surface = RawSurface {
        vertices: Vec::with_capacity(total / 2 + 16),
        triangles: Vec::with_capacity(total),
    };
    let mut index: HashMap<EdgeKey, u32> = HashMap::with_capacity(total / 2 + 16);
    for triangles in per_block {
        for tri in triangles {
            let ids = tri.map(|(key, p)| {
                #[allow(clippy::cast_possible_truncation)]
                let next = surface.vertices.len() as u32;
                *index.entry(key).or_insert_with(|| {
                    surface.vertices.push(p);
                    next
                })
            });
            // Two crossings at one lattice corner (a value exactly 0) can
            // make a triangle collapse onto an edge: keep the topology clean.
            if ids[0] != ids[1] && ids[1] != ids[2] && ids[0] != ids[2] {
                surface.triangles.push(ids);
            }
        }
    }
    surface
}

fn dist2(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum()
}

/// Connected components of a triangle soup (by shared vertices): for each
/// triangle, its component's id, and each component's triangle count.
pub fn components(vertices: usize, triangles: &[[u32; 3]]) -> (Vec<u32>, Vec<usize>) {
    let mut parent: Vec<u32> = (0..vertices as u32).collect();
    fn root(parent: &mut [u32], mut v: u32) -> u32 {
        while parent[v as usize] != v {
            let up = parent[parent[v as usize] as usize];
            parent[v as usize] = up;
            v = up;
        }
        v
    }
    for t in triangles {
        let a = root(&mut parent, t[0]);
        for &v in &t[1..] {
            let b = root(&mut parent, v);
            if a != b {
                let (lo, hi) = (a.min(b), a.max(b));
                parent[hi as usize] = lo;
            }
        }
    }
    let mut id_of_root: HashMap<u32, u32> = HashMap::new();
    let mut sizes = Vec::new();
    let ids = triangles
        .iter()
        .map(|t| {
            let r = root(&mut parent, t[0]);
            #[allow(clippy::cast_possible_truncation)]
            let next = sizes.len() as u32;
            let id = *id_of_root.entry(r).or_insert_with(|| {
                sizes.push(0);
                next
            });
            sizes[id as usize] += 1;
            id
        })
        .collect();
    (ids, sizes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tables_cover_every_crossing_case() {
        for table in TABLES.iter() {
            assert!(table[0].is_none() && table[15].is_none());
            for (case, poly) in table.iter().enumerate().take(15).skip(1) {
                let poly = poly.as_ref().unwrap();
                let lone = case.count_ones() == 1 || case.count_ones() == 3;
                assert_eq!(poly.len(), if lone { 3 } else { 4 });
            }
        }
    }

    #[test]
    fn kuhn_tetrahedra_fill_the_cube() {
        // Each has volume 1/6 and the same orientation sign is not needed;
        // together they fill the unit cube.
        let mut volume = 0.0;
        for tet in kuhn_tetrahedra() {
            let p = tet.map(|c| corner_offset(c).map(|x| x as f64));
            let u = [0, 1, 2].map(|k| p[1][k] - p[0][k]);
            let v = [0, 1, 2].map(|k| p[2][k] - p[0][k]);
            let w = [0, 1, 2].map(|k| p[3][k] - p[0][k]);
            let det = u[0] * (v[1] * w[2] - v[2] * w[1]) - u[1] * (v[0] * w[2] - v[2] * w[0])
                + u[2] * (v[0] * w[1] - v[1] * w[0]);
            volume += det.abs() / 6.0;
        }
        assert!((volume - 1.0).abs() < 1e-12);
    }
}
