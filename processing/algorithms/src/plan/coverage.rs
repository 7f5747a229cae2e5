//! Coverage: area-weighted samples of the design surface, candidate line
//! sweeps at the scanner's stand-off (along the normal and tilted), what
//! each sweep sees (depth of field, the line's fan, incidence, occlusion by
//! ray casting against the mesh), and a greedy set cover with overlap for
//! registration.
//!
//! A sweep is a straight pass of the scanner along its own y axis; the laser
//! line lies along scanner x and the optical axis is scanner +z. A surface
//! point is seen when the line passes over it within the depth of field and
//! the fan, the beam meets the surface within the maximum incidence, and
//! nothing lies between.
//!
//! ```
//! use mobiscan_algorithms::mesh::shapes::grid_plane;
//! use mobiscan_algorithms::plan::coverage::{Surface, SweepModel, candidate_views, visible};
//! let plate = grid_plane(0.4, 0.4, 8, 8);
//! let surface = Surface::sample(&plate, 500, 1);
//! let model = SweepModel { standoff: 0.3, depth_of_field: 0.1, line_length: 0.2, sweep_length: 0.3, max_incidence_deg: 60.0 };
//! let views = candidate_views(&surface, &model, 0.2, 0.0);
//! let query = plate.to_query().unwrap();
//! let seen = visible(&views[0], &surface, &query, &model);
//! assert!(!seen.is_empty());
//! ```

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::mesh::{MeshQuery, TriangleMesh};

/// Area-weighted samples of a surface with outward normals.
#[derive(Debug, Clone)]
pub struct Surface {
    /// Sample positions (world).
    pub points: Vec<Vector3<f64>>,
    /// Unit outward normals.
    pub normals: Vec<Vector3<f64>>,
    /// Total surface area, m².
    pub area: f64,
}

impl Surface {
    /// `n` samples, each standing for `area / n` of the surface (triangles
    /// picked in proportion to their area, points uniform inside).
    /// Normals are flipped when the mesh is wound inside out (negative
    /// signed volume).
    pub fn sample(mesh: &TriangleMesh, n: usize, seed: u64) -> Self {
        let tris = mesh.triangles().len();
        let mut cumulative = Vec::with_capacity(tris);
        let mut total = 0.0;
        let mut volume = 0.0;
        for t in 0..tris {
            total += mesh.triangle_area(t);
            cumulative.push(total);
            let [a, b, c] = mesh.corners(t).map(Vector3::from);
            volume += a.dot(&b.cross(&c)) / 6.0;
        }
        let flip = if volume < 0.0 { -1.0 } else { 1.0 };
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut points = Vec::with_capacity(n);
        let mut normals = Vec::with_capacity(n);
        for k in 0..n {
            // Stratified in area: one sample per equal-area stratum.
            #[allow(clippy::cast_precision_loss)]
            let u = (k as f64 + rng.random::<f64>()) / n as f64 * total;
            let t = cumulative.partition_point(|&c| c < u).min(tris - 1);
            let [a, b, c] = mesh.corners(t).map(Vector3::from);
            let (mut r1, mut r2): (f64, f64) = (rng.random(), rng.random());
            if r1 + r2 > 1.0 {
                (r1, r2) = (1.0 - r1, 1.0 - r2);
            }
            points.push(a + (b - a) * r1 + (c - a) * r2);
            normals.push(Vector3::from(mesh.triangle_normal(t)) * flip);
        }
        Self {
            points,
            normals,
            area: total,
        }
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether there are no samples.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// The scanner as the coverage model needs it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepModel {
    /// Stand-off, m.
    pub standoff: f64,
    /// Depth of field (centred on the stand-off), m.
    pub depth_of_field: f64,
    /// Line length at the stand-off, m.
    pub line_length: f64,
    /// Sweep length, m.
    pub sweep_length: f64,
    /// Maximum incidence, degrees.
    pub max_incidence_deg: f64,
}

/// A candidate sweep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    /// The surface sample the sweep is centred on.
    pub centre: usize,
    /// Scanner pose at the start of the sweep.
    pub world_from_scanner_start: Isometry3<f64>,
    /// Sweep length along scanner y, m.
    pub length: f64,
}

impl View {
    /// Scanner pose at fraction `t` (0 = start, 1 = end) of the sweep.
    pub fn world_from_scanner_at(&self, t: f64) -> Isometry3<f64> {
        let step = self.world_from_scanner_start.rotation * Vector3::y() * (t * self.length);
        Isometry3::from_parts(
            Translation3::from(self.world_from_scanner_start.translation.vector + step),
            self.world_from_scanner_start.rotation,
        )
    }
}

/// Tangent axes at a normal: the first horizontal where possible.
fn tangents(n: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let up = if n.z.abs() < 0.9 {
        Vector3::z()
    } else {
        Vector3::x()
    };
    let t1 = up.cross(n).normalize();
    let t2 = n.cross(&t1);
    (t1, t2)
}

/// Candidate sweeps: centres thinned to `spacing` over the samples; at each,
/// the view along the normal and four views tilted by `tilt_deg` about the
/// two tangent axes, each swept along either tangent.
pub fn candidate_views(
    surface: &Surface,
    model: &SweepModel,
    spacing: f64,
    tilt_deg: f64,
) -> Vec<View> {
    let centres = thin(&surface.points, &surface.normals, spacing);
    let tilt = tilt_deg.to_radians();
    let mut views = Vec::new();
    for c in centres {
        let n = surface.normals[c];
        if n.norm() < 0.5 {
            continue; // degenerate triangle
        }
        let (t1, t2) = tangents(&n);
        let mut dirs = vec![n];
        if tilt > 0.0 {
            for axis in [t1, t2] {
                for sign in [-1.0, 1.0] {
                    let r = Rotation3::from_axis_angle(
                        &nalgebra::Unit::new_normalize(axis),
                        sign * tilt,
                    );
                    dirs.push(r * n);
                }
            }
        }
        for d in dirs {
            for along in [t1, t2] {
                let z = -d;
                let y = along - z * along.dot(&z);
                if y.norm() < 1e-6 {
                    continue;
                }
                let y = y.normalize();
                let x = y.cross(&z);
                let rot = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
                let middle = surface.points[c] + d * model.standoff;
                let start = middle - y * (0.5 * model.sweep_length);
                views.push(View {
                    centre: c,
                    world_from_scanner_start: Isometry3::from_parts(
                        Translation3::from(start),
                        UnitQuaternion::from_rotation_matrix(&rot),
                    ),
                    length: model.sweep_length,
                });
            }
        }
    }
    views
}

/// Indices of points kept so that no two facing the same way (normals
/// within 45°) are closer than `spacing` (greedy, in order; a hash grid
/// keeps it linear). The facing test keeps centres on both sides of thin
/// edges such as a blade's trailing edge.
fn thin(points: &[Vector3<f64>], normals: &[Vector3<f64>], spacing: f64) -> Vec<usize> {
    use std::collections::HashMap;
    let key = |p: &Vector3<f64>| {
        #[allow(clippy::cast_possible_truncation)]
        let k = p.map(|c| (c / spacing).floor() as i64);
        (k.x, k.y, k.z)
    };
    let mut grid: HashMap<(i64, i64, i64), Vec<usize>> = HashMap::new();
    let mut kept = Vec::new();
    for (i, p) in points.iter().enumerate() {
        let (kx, ky, kz) = key(p);
        let mut near = false;
        'search: for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(list) = grid.get(&(kx + dx, ky + dy, kz + dz))
                        && list.iter().any(|&j| {
                            (points[j] - p).norm() < spacing && normals[j].dot(&normals[i]) > 0.7
                        })
                    {
                        near = true;
                        break 'search;
                    }
                }
            }
        }
        if !near {
            grid.entry((kx, ky, kz)).or_default().push(i);
            kept.push(i);
        }
    }
    kept
}

/// The samples a sweep sees.
pub fn visible(view: &View, surface: &Surface, query: &MeshQuery, model: &SweepModel) -> Vec<u32> {
    let start = view.world_from_scanner_start;
    let inverse = start.inverse();
    let near = model.standoff - 0.5 * model.depth_of_field;
    let far = model.standoff + 0.5 * model.depth_of_field;
    let tan_fan = 0.5 * model.line_length / model.standoff;
    let cos_max = model.max_incidence_deg.to_radians().cos();
    let sweep_dir = start.rotation * Vector3::y();
    // Cheap reject: farther from the sweep's middle than any seen point can be.
    let middle = start.translation.vector + sweep_dir * (0.5 * view.length);
    let reach = (0.5 * view.length).hypot(far * tan_fan).hypot(far);
    let mut seen = Vec::new();
    for (i, p) in surface.points.iter().enumerate() {
        if (p - middle).norm() > reach {
            continue;
        }
        let q = inverse * nalgebra::Point3::from(*p);
        if q.y < 0.0 || q.y > view.length || q.z < near || q.z > far || q.x.abs() > q.z * tan_fan {
            continue;
        }
        let scanner = start.translation.vector + sweep_dir * q.y;
        let beam = p - scanner;
        let range = beam.norm();
        if range <= 0.0 {
            continue;
        }
        if -beam.dot(&surface.normals[i]) / range < cos_max {
            continue;
        }
        // Occluded when the mesh is met clearly before the point.
        let blocked = query
            .cast_ray(scanner.into(), beam.into(), range - 2e-3)
            .is_some();
        if !blocked {
            #[allow(clippy::cast_possible_truncation)]
            seen.push(i as u32);
        }
    }
    seen
}

/// [`visible`] for many views in parallel.
pub fn visible_all(
    views: &[View],
    surface: &Surface,
    query: &MeshQuery,
    model: &SweepModel,
) -> Vec<Vec<u32>> {
    views
        .par_iter()
        .map(|v| visible(v, surface, query, model))
        .collect()
}

/// Greedy set cover: picks from `allowed` candidates the one seeing the most
/// not yet covered samples until `target` samples are covered or nothing
/// adds. Returns the picks in order and the covered flags.
pub fn greedy_cover(
    seen: &[Vec<u32>],
    allowed: &[usize],
    samples: usize,
    target: usize,
) -> (Vec<usize>, Vec<bool>) {
    let mut covered = vec![false; samples];
    let mut count = 0;
    // Lazy greedy: a candidate's gain only shrinks, so a stale heap entry
    // whose refreshed gain still tops the heap is the true best.
    let mut heap: std::collections::BinaryHeap<(usize, std::cmp::Reverse<usize>)> = allowed
        .iter()
        .map(|&c| (seen[c].len(), std::cmp::Reverse(c)))
        .collect();
    let mut picks = Vec::new();
    while count < target {
        let Some((gain, std::cmp::Reverse(c))) = heap.pop() else {
            break;
        };
        let fresh = seen[c].iter().filter(|&&s| !covered[s as usize]).count();
        if fresh == 0 {
            continue;
        }
        if fresh < gain {
            heap.push((fresh, std::cmp::Reverse(c)));
            continue;
        }
        for &s in &seen[c] {
            if !covered[s as usize] {
                covered[s as usize] = true;
                count += 1;
            }
        }
        picks.push(c);
    }
    (picks, covered)
}

/// For each pick, the share of its samples that another pick also sees.
pub fn overlaps(seen: &[Vec<u32>], picks: &[usize], samples: usize) -> Vec<f64> {
    let mut times = vec![0u32; samples];
    for &p in picks {
        for &s in &seen[p] {
            times[s as usize] += 1;
        }
    }
    picks
        .iter()
        .map(|&p| {
            let shared = seen[p].iter().filter(|&&s| times[s as usize] > 1).count();
            #[allow(clippy::cast_precision_loss)]
            let share = shared as f64 / seen[p].len().max(1) as f64;
            share
        })
        .collect()
}

/// Adds sweeps until every pick shares at least `share` of its samples with
/// another pick (registration needs overlap): for a pick short of it, the
/// allowed candidate seeing most of that pick's samples is added. Gives up
/// on a pick when no candidate helps. Returns the extended picks.
pub fn ensure_overlap(
    seen: &[Vec<u32>],
    allowed: &[usize],
    mut picks: Vec<usize>,
    samples: usize,
    share: f64,
) -> Vec<usize> {
    for _round in 0..4 {
        let shares = overlaps(seen, &picks, samples);
        let short: Vec<usize> = picks
            .iter()
            .zip(&shares)
            .filter(|(_, s)| **s < share)
            .map(|(p, _)| *p)
            .collect();
        if short.is_empty() {
            break;
        }
        let mut added = false;
        for p in short {
            let mut mine = vec![false; samples];
            for &s in &seen[p] {
                mine[s as usize] = true;
            }
            let best = allowed
                .iter()
                .filter(|c| !picks.contains(c))
                .map(|&c| (seen[c].iter().filter(|&&s| mine[s as usize]).count(), c))
                .max();
            if let Some((n, c)) = best
                && n > 0
            {
                picks.push(c);
                added = true;
            }
        }
        if !added {
            break;
        }
    }
    picks
}
