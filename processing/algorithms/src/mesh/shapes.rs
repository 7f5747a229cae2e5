//! Built-in parts, generated: no files needed.
//!
//! The default part of the demo is a wind-turbine blade section: NACA
//! four-digit aerofoils stacked along the span with taper and twist.
//!
//! ```
//! use mobiscan_algorithms::mesh::shapes::{turbine_blade, BladeSpec};
//! let blade = turbine_blade(&BladeSpec::default());
//! let (lo, hi) = blade.bounds();
//! assert!((hi[2] - lo[2] - 2.0).abs() < 1e-9); // 2 m span along z
//! ```

use super::TriangleMesh;

/// A blade section: NACA `mpxx` aerofoils along the span.
#[derive(Debug, Clone, PartialEq)]
pub struct BladeSpec {
    /// Span (along +z), metres.
    pub span: f64,
    /// Chord at the root and at the tip, metres.
    pub chord: (f64, f64),
    /// Twist at the root and at the tip, degrees (about the span axis).
    pub twist_deg: (f64, f64),
    /// Maximum camber as a fraction of the chord (the NACA "m").
    pub camber: f64,
    /// Position of maximum camber as a fraction of the chord (the NACA "p").
    pub camber_position: f64,
    /// Thickness as a fraction of the chord at root and tip (the NACA "xx").
    pub thickness: (f64, f64),
    /// Points along each of the upper and lower surfaces of an aerofoil.
    pub chord_points: usize,
    /// Aerofoil stations along the span.
    pub stations: usize,
}

impl Default for BladeSpec {
    fn default() -> Self {
        Self {
            span: 2.0,
            chord: (0.8, 0.5),
            twist_deg: (12.0, 2.0),
            camber: 0.04,
            camber_position: 0.4,
            thickness: (0.24, 0.15),
            chord_points: 60,
            stations: 40,
        }
    }
}

impl From<&mobiscan_shared::mission::BladeParams> for BladeSpec {
    /// The mission's blade; the aerofoil resolution follows the chord and
    /// the sections follow `section_spacing` (the demo section's defaults
    /// give exactly [`BladeSpec::default`]).
    fn from(p: &mobiscan_shared::mission::BladeParams) -> Self {
        let default = Self::default();
        let widest = p.chord[0].max(p.chord[1]);
        // Keep the demo's aerofoil spacing (0.8 m chord over 60 points) on
        // wider chords, so a 1.8 m root is no coarser than the demo.
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let chord_points = ((widest / 0.8 * 60.0).ceil() as usize).max(default.chord_points);
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let stations = ((p.span / p.section_spacing).round() as usize).max(2);
        Self {
            span: p.span,
            chord: (p.chord[0], p.chord[1]),
            twist_deg: (p.twist_deg[0], p.twist_deg[1]),
            camber: p.camber,
            camber_position: p.camber_position,
            thickness: (p.thickness[0], p.thickness[1]),
            chord_points,
            stations,
        }
    }
}

/// The upper and lower surface of a NACA four-digit aerofoil of unit chord,
/// from the trailing edge over the upper side to the leading edge and back
/// along the lower side (a closed loop, trailing edge not repeated).
pub fn naca_loop(camber: f64, position: f64, thickness: f64, points: usize) -> Vec<[f64; 2]> {
    let n = points.max(4);
    let half_thickness = |x: f64| {
        // Closed trailing edge variant (-0.1036 instead of -0.1015).
        5.0 * thickness
            * (0.2969 * x.sqrt() - 0.1260 * x - 0.3516 * x * x + 0.2843 * x.powi(3)
                - 0.1036 * x.powi(4))
    };
    let camber_line = |x: f64| {
        if camber == 0.0 || position <= 0.0 {
            (0.0, 0.0)
        } else if x < position {
            (
                camber / (position * position) * (2.0 * position * x - x * x),
                2.0 * camber / (position * position) * (position - x),
            )
        } else {
            let q = (1.0 - position) * (1.0 - position);
            (
                camber / q * ((1.0 - 2.0 * position) + 2.0 * position * x - x * x),
                2.0 * camber / q * (position - x),
            )
        }
    };
    let surface = |x: f64, upper: bool| {
        let t = half_thickness(x);
        let (yc, slope) = camber_line(x);
        let theta = slope.atan();
        let sign = if upper { 1.0 } else { -1.0 };
        [x - sign * t * theta.sin(), yc + sign * t * theta.cos()]
    };
    // Cosine spacing clusters points at the leading and trailing edges.
    #[allow(clippy::cast_precision_loss)]
    let x_at = |i: usize| 0.5 * (1.0 - (std::f64::consts::PI * i as f64 / n as f64).cos());
    let mut out = Vec::with_capacity(2 * n);
    for i in (1..=n).rev() {
        out.push(surface(x_at(i), true));
    }
    for i in 0..n {
        if i == 0 {
            continue; // the leading edge is already in the loop
        }
        out.push(surface(x_at(i), false));
    }
    out
}

/// A closed, consistently oriented blade mesh (outward normals), root at
/// z = 0, tip at z = span, chord along x with the pitch axis at quarter chord.
pub fn turbine_blade(spec: &BladeSpec) -> TriangleMesh {
    let stations = spec.stations.max(2);
    let mut vertices = Vec::new();
    let mut triangles = Vec::new();
    let mut ring_len = 0;
    for s in 0..stations {
        #[allow(clippy::cast_precision_loss)]
        let f = s as f64 / (stations - 1) as f64;
        let chord = spec.chord.0 + f * (spec.chord.1 - spec.chord.0);
        let twist = (spec.twist_deg.0 + f * (spec.twist_deg.1 - spec.twist_deg.0)).to_radians();
        let thickness = spec.thickness.0 + f * (spec.thickness.1 - spec.thickness.0);
        let ring = naca_loop(
            spec.camber,
            spec.camber_position,
            thickness,
            spec.chord_points,
        );
        ring_len = ring.len();
        let (sin, cos) = twist.sin_cos();
        for [x, y] in ring {
            let x = (x - 0.25) * chord;
            let y = y * chord;
            vertices.push([cos * x - sin * y, sin * x + cos * y, f * spec.span]);
        }
    }
    let index = |s: usize, i: usize| -> u32 {
        #[allow(clippy::cast_possible_truncation)]
        let v = (s * ring_len + i % ring_len) as u32;
        v
    };
    for s in 0..stations - 1 {
        for i in 0..ring_len {
            let (a, b, c, d) = (
                index(s, i),
                index(s, i + 1),
                index(s + 1, i),
                index(s + 1, i + 1),
            );
            triangles.push([a, b, c]);
            triangles.push([b, d, c]);
        }
    }
    // Caps: fans around each end's centroid.
    for (s, flip) in [(0, true), (stations - 1, false)] {
        let ring = &vertices[s * ring_len..(s + 1) * ring_len];
        #[allow(clippy::cast_precision_loss)]
        let n = ring.len() as f64;
        let c = ring.iter().fold([0.0; 3], |acc, v| {
            [acc[0] + v[0] / n, acc[1] + v[1] / n, acc[2] + v[2] / n]
        });
        #[allow(clippy::cast_possible_truncation)]
        let center = vertices.len() as u32;
        vertices.push(c);
        for i in 0..ring_len {
            let (a, b) = (index(s, i), index(s, i + 1));
            triangles.push(if flip { [center, b, a] } else { [center, a, b] });
        }
    }
    TriangleMesh {
        vertices,
        triangles,
    }
}

/// A cylindrical barrel section (fuselage-like): radius `radius`, length
/// `length` along x, spanning `arc_deg` degrees of the circle, open.
pub fn barrel(radius: f64, length: f64, arc_deg: f64, around: usize, along: usize) -> TriangleMesh {
    let around = around.max(2);
    let along = along.max(2);
    let mut vertices = Vec::with_capacity(around * along);
    for i in 0..along {
        #[allow(clippy::cast_precision_loss)]
        let x = length * i as f64 / (along - 1) as f64;
        for j in 0..around {
            #[allow(clippy::cast_precision_loss)]
            let a = (arc_deg.to_radians()) * (j as f64 / (around - 1) as f64 - 0.5);
            vertices.push([x, radius * a.sin(), radius * a.cos()]);
        }
    }
    let mut triangles = Vec::new();
    #[allow(clippy::cast_possible_truncation)]
    let index = |i: usize, j: usize| (i * around + j) as u32;
    for i in 0..along - 1 {
        for j in 0..around - 1 {
            triangles.push([index(i, j), index(i + 1, j), index(i, j + 1)]);
            triangles.push([index(i, j + 1), index(i + 1, j), index(i + 1, j + 1)]);
        }
    }
    TriangleMesh {
        vertices,
        triangles,
    }
}

/// A sphere of `radius` about `center`, as an icosahedron whose faces are
/// split `subdivisions` times into four (20 · 4ⁿ triangles), every vertex
/// on the sphere: closed, outward normals. Level 6 (81 920 triangles) keeps
/// the faceting within 4·10⁻⁵ of the radius, level 7 within 10⁻⁵.
pub fn icosphere(center: [f64; 3], radius: f64, subdivisions: u32) -> TriangleMesh {
    let t = 0.5 * (1.0 + 5f64.sqrt());
    let mut unit: Vec<[f64; 3]> = [
        [-1.0, t, 0.0],
        [1.0, t, 0.0],
        [-1.0, -t, 0.0],
        [1.0, -t, 0.0],
        [0.0, -1.0, t],
        [0.0, 1.0, t],
        [0.0, -1.0, -t],
        [0.0, 1.0, -t],
        [t, 0.0, -1.0],
        [t, 0.0, 1.0],
        [-t, 0.0, -1.0],
        [-t, 0.0, 1.0],
    ]
    .iter()
    .map(|v| normalized(*v))
    .collect();
    let mut triangles: Vec<[u32; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    for _ in 0..subdivisions {
        let mut midpoints: std::collections::HashMap<(u32, u32), u32> =
            std::collections::HashMap::with_capacity(triangles.len() * 3 / 2);
        let mut next = Vec::with_capacity(triangles.len() * 4);
        for &[a, b, c] in &triangles {
            let mut mid = |p: u32, q: u32| -> u32 {
                *midpoints.entry((p.min(q), p.max(q))).or_insert_with(|| {
                    let (u, v) = (unit[p as usize], unit[q as usize]);
                    unit.push(normalized([u[0] + v[0], u[1] + v[1], u[2] + v[2]]));
                    #[allow(clippy::cast_possible_truncation)]
                    let index = (unit.len() - 1) as u32;
                    index
                })
            };
            let (ab, bc, ca) = (mid(a, b), mid(b, c), mid(c, a));
            next.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        }
        triangles = next;
    }
    let vertices = unit
        .iter()
        .map(|u| {
            [
                center[0] + radius * u[0],
                center[1] + radius * u[1],
                center[2] + radius * u[2],
            ]
        })
        .collect();
    TriangleMesh {
        vertices,
        triangles,
    }
}

fn normalized(v: [f64; 3]) -> [f64; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    v.map(|c| c / n)
}

/// A flat rectangle `size_x` × `size_y` in the z = 0 plane, centred on the
/// origin, as a grid of `cells_x` × `cells_y` squares (two triangles each),
/// normals along +z. Open (a plate of no thickness), for flatness tests.
pub fn grid_plane(size_x: f64, size_y: f64, cells_x: usize, cells_y: usize) -> TriangleMesh {
    let (nx, ny) = (cells_x.max(1), cells_y.max(1));
    let mut vertices = Vec::with_capacity((nx + 1) * (ny + 1));
    for j in 0..=ny {
        for i in 0..=nx {
            #[allow(clippy::cast_precision_loss)]
            vertices.push([
                size_x * (i as f64 / nx as f64 - 0.5),
                size_y * (j as f64 / ny as f64 - 0.5),
                0.0,
            ]);
        }
    }
    #[allow(clippy::cast_possible_truncation)]
    let index = |i: usize, j: usize| (j * (nx + 1) + i) as u32;
    let mut triangles = Vec::with_capacity(2 * nx * ny);
    for j in 0..ny {
        for i in 0..nx {
            triangles.push([index(i, j), index(i + 1, j), index(i + 1, j + 1)]);
            triangles.push([index(i, j), index(i + 1, j + 1), index(i, j + 1)]);
        }
    }
    TriangleMesh {
        vertices,
        triangles,
    }
}

/// A closed, outward-facing box from corner `min` to corner `max` (twelve
/// triangles): a wall, a slab, a fixture.
pub fn cuboid(min: [f64; 3], max: [f64; 3]) -> TriangleMesh {
    let vertices = (0..8u32)
        .map(|i| {
            [
                if i & 1 == 0 { min[0] } else { max[0] },
                if i & 2 == 0 { min[1] } else { max[1] },
                if i & 4 == 0 { min[2] } else { max[2] },
            ]
        })
        .collect();
    let triangles = vec![
        [0, 2, 1],
        [1, 2, 3],
        [4, 5, 6],
        [5, 7, 6],
        [0, 1, 4],
        [1, 5, 4],
        [2, 6, 3],
        [3, 6, 7],
        [0, 4, 2],
        [2, 4, 6],
        [1, 3, 5],
        [3, 7, 5],
    ];
    TriangleMesh {
        vertices,
        triangles,
    }
}

/// Several meshes as one (vertex indices shifted), e.g. the two spheres of
/// a ball bar.
pub fn merged(parts: &[TriangleMesh]) -> TriangleMesh {
    let mut vertices = Vec::new();
    let mut triangles = Vec::new();
    for part in parts {
        #[allow(clippy::cast_possible_truncation)]
        let offset = vertices.len() as u32;
        vertices.extend_from_slice(&part.vertices);
        triangles.extend(part.triangles.iter().map(|t| t.map(|v| v + offset)));
    }
    TriangleMesh {
        vertices,
        triangles,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::{cross, dot, sub};

    #[test]
    fn blade_is_closed_and_outward() {
        let blade = turbine_blade(&BladeSpec::default());
        assert_eq!(
            BladeSpec::from(&mobiscan_shared::mission::BladeParams::default()),
            BladeSpec::default(),
            "the mission's default blade is the demo section"
        );
        let volume = closed_volume(&blade);
        assert!(volume > 0.0, "volume {volume}");
    }

    /// The enclosed volume of a closed mesh (panics naming the first edge
    /// that is not shared by exactly two triangles in opposite directions);
    /// positive when the normals face outward (divergence theorem).
    fn closed_volume(mesh: &TriangleMesh) -> f64 {
        let mut edges = std::collections::HashMap::new();
        for t in mesh.triangles() {
            for e in 0..3 {
                *edges.entry((t[e], t[(e + 1) % 3])).or_insert(0) += 1;
            }
        }
        for (&(a, b), &count) in &edges {
            assert_eq!(count, 1, "edge {a}-{b} repeated");
            assert_eq!(edges.get(&(b, a)), Some(&1), "edge {a}-{b} has no twin");
        }
        (0..mesh.triangles().len())
            .map(|t| {
                let [a, b, c] = mesh.corners(t);
                dot(a, cross(sub(b, a), sub(c, a))) / 6.0
            })
            .sum()
    }

    #[test]
    fn cuboid_is_closed_and_outward() {
        let volume = closed_volume(&cuboid([-1.0, 0.5, 0.0], [2.0, 1.5, 0.25]));
        assert!((volume - 3.0 * 1.0 * 0.25).abs() < 1e-12, "volume {volume}");
    }

    #[test]
    fn naca_thickness_matches_the_designation() {
        let foil = naca_loop(0.0, 0.0, 0.12, 200);
        let max_y = foil.iter().map(|p| p[1]).fold(f64::MIN, f64::max);
        assert!((2.0 * max_y - 0.12).abs() < 0.002, "{max_y}");
    }
}
