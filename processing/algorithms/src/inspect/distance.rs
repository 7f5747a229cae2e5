//! Signed distance from measured points to a design mesh.
//!
//! The closest point is exact (a bounding-volume hierarchy over the
//! triangles, then the exact point-triangle projection), and the sign comes
//! from the angle-weighted pseudo-normal of the feature the closest point lies
//! on (Bærentzen & Aanæs, 2005): the face normal inside a triangle, the sum of
//! the adjacent face normals on an edge, the incidence-angle-weighted sum on a
//! vertex. A plain face normal gives the wrong sign near convex edges and
//! vertices, which is exactly where machined parts are measured most.
//! Positive distances are outside the material (along the outward normal).
//!
//! ```
//! use mobiscan_algorithms::inspect::distance::SignedDistance;
//! use mobiscan_algorithms::mesh::TriangleMesh;
//! // A unit tetrahedron with outward normals.
//! let tet = TriangleMesh::try_new(
//!     vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
//!     vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
//! )?;
//! let sdf = SignedDistance::new(&tet)?;
//! assert!(sdf.query([0.1, 0.1, 0.1]).distance < 0.0); // inside
//! let corner = sdf.query([-1.0, -1.0, -1.0]);
//! assert!((corner.distance - 3f64.sqrt()).abs() < 1e-12); // outside, at the vertex
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::collections::HashMap;

use parry3d_f64::math::Vector;
use parry3d_f64::query::PointQueryWithLocation;
use parry3d_f64::shape::{TriMesh, TrianglePointLocation};
use rayon::prelude::*;

use crate::mesh::{MeshError, TriangleMesh, cross, dot, norm, sub};

/// Where on the mesh the closest point lies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Feature {
    /// Inside a triangle.
    Face,
    /// On a triangle edge.
    Edge,
    /// On a vertex.
    Vertex,
}

/// The result of one query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Signed distance (positive outside the material).
    pub distance: f64,
    /// The closest point on the mesh.
    pub closest: [f64; 3],
    /// The triangle it lies on.
    pub triangle: u32,
    /// The feature of that triangle.
    pub feature: Feature,
    /// The pseudo-normal used for the sign (unit).
    pub normal: [f64; 3],
}

/// A design mesh prepared for signed-distance queries.
pub struct SignedDistance {
    mesh: TriMesh,
    triangles: Vec<[u32; 3]>,
    face_normals: Vec<[f64; 3]>,
    vertex_normals: Vec<[f64; 3]>,
    edge_normals: HashMap<(u32, u32), [f64; 3]>,
}

impl std::fmt::Debug for SignedDistance {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SignedDistance")
            .field("triangles", &self.triangles.len())
            .finish_non_exhaustive()
    }
}

fn unit(v: [f64; 3]) -> [f64; 3] {
    let n = norm(v);
    if n > 0.0 { v.map(|c| c / n) } else { [0.0; 3] }
}

fn edge_key(a: u32, b: u32) -> (u32, u32) {
    (a.min(b), a.max(b))
}

impl SignedDistance {
    /// Prepares `mesh` (builds the hierarchy and the pseudo-normals).
    ///
    /// # Errors
    /// When the mesh has no triangles.
    pub fn new(mesh: &TriangleMesh) -> Result<Self, MeshError> {
        let vertices = mesh.vertices();
        let triangles = mesh.triangles().to_vec();
        let mut face_normals = Vec::with_capacity(triangles.len());
        let mut vertex_normals = vec![[0.0; 3]; vertices.len()];
        let mut edge_normals: HashMap<(u32, u32), [f64; 3]> =
            HashMap::with_capacity(triangles.len() * 3 / 2);
        for tri in &triangles {
            let [a, b, c] = tri.map(|v| vertices[v as usize]);
            let n = unit(cross(sub(b, a), sub(c, a)));
            face_normals.push(n);
            for corner in 0..3 {
                let p = vertices[tri[corner] as usize];
                let q = vertices[tri[(corner + 1) % 3] as usize];
                let r = vertices[tri[(corner + 2) % 3] as usize];
                let (u, w) = (unit(sub(q, p)), unit(sub(r, p)));
                let angle = dot(u, w).clamp(-1.0, 1.0).acos();
                let slot = &mut vertex_normals[tri[corner] as usize];
                for axis in 0..3 {
                    slot[axis] += angle * n[axis];
                }
                let e = edge_normals
                    .entry(edge_key(tri[corner], tri[(corner + 1) % 3]))
                    .or_insert([0.0; 3]);
                for axis in 0..3 {
                    e[axis] += n[axis];
                }
            }
        }
        for v in &mut vertex_normals {
            *v = unit(*v);
        }
        for e in edge_normals.values_mut() {
            *e = unit(*e);
        }
        let points = vertices
            .iter()
            .map(|v| Vector::new(v[0], v[1], v[2]))
            .collect();
        let tri_mesh = TriMesh::new(points, triangles.clone()).map_err(|_| MeshError::Empty)?;
        Ok(Self {
            mesh: tri_mesh,
            triangles,
            face_normals,
            vertex_normals,
            edge_normals,
        })
    }

    /// The signed distance of one point (in the mesh's frame).
    pub fn query(&self, p: [f64; 3]) -> Sample {
        let point = Vector::new(p[0], p[1], p[2]);
        let (projection, (triangle, location)) =
            self.mesh.project_local_point_and_get_location(point, false);
        let closest = [projection.point.x, projection.point.y, projection.point.z];
        let tri = self
            .triangles
            .get(triangle as usize)
            .copied()
            .unwrap_or([0; 3]);
        let (feature, normal) = match location {
            TrianglePointLocation::OnVertex(i) => (
                Feature::Vertex,
                self.vertex_normals[tri[i as usize % 3] as usize],
            ),
            TrianglePointLocation::OnEdge(i, _) => {
                // Edge 0 is AB, 1 is BC, 2 is AC.
                let (a, b) = match i {
                    0 => (tri[0], tri[1]),
                    1 => (tri[1], tri[2]),
                    _ => (tri[0], tri[2]),
                };
                let n = self
                    .edge_normals
                    .get(&edge_key(a, b))
                    .copied()
                    .unwrap_or([0.0; 3]);
                (Feature::Edge, n)
            }
            TrianglePointLocation::OnFace(..) | TrianglePointLocation::OnSolid => (
                Feature::Face,
                self.face_normals
                    .get(triangle as usize)
                    .copied()
                    .unwrap_or([0.0; 3]),
            ),
        };
        let offset = sub(p, closest);
        let magnitude = norm(offset);
        let distance = if dot(offset, normal) < 0.0 {
            -magnitude
        } else {
            magnitude
        };
        Sample {
            distance,
            closest,
            triangle,
            feature,
            normal,
        }
    }

    /// Queries many points on all cores.
    pub fn query_all(&self, points: &[[f64; 3]]) -> Vec<Sample> {
        points.par_iter().map(|&p| self.query(p)).collect()
    }

    /// The unit normal of triangle `t`.
    pub fn face_normal(&self, t: u32) -> [f64; 3] {
        self.face_normals
            .get(t as usize)
            .copied()
            .unwrap_or([0.0; 3])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cube() -> TriangleMesh {
        let v = vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
            [1.0, 0.0, 1.0],
            [1.0, 1.0, 1.0],
            [0.0, 1.0, 1.0],
        ];
        let t = vec![
            [0, 2, 1],
            [0, 3, 2],
            [4, 5, 6],
            [4, 6, 7],
            [0, 1, 5],
            [0, 5, 4],
            [1, 2, 6],
            [1, 6, 5],
            [2, 3, 7],
            [2, 7, 6],
            [3, 0, 4],
            [3, 4, 7],
        ];
        TriangleMesh::try_new(v, t).unwrap()
    }

    #[test]
    fn signs_are_right_at_faces_edges_and_vertices() {
        let sdf = SignedDistance::new(&cube()).unwrap();
        // Faces.
        assert!((sdf.query([0.5, 0.5, 1.25]).distance - 0.25).abs() < 1e-12);
        assert!((sdf.query([0.5, 0.5, 0.75]).distance + 0.25).abs() < 1e-12);
        // Outside a convex edge and vertex: a face normal alone can get these wrong.
        let edge = sdf.query([1.1, 0.5, 1.1]);
        assert_eq!(edge.feature, Feature::Edge);
        assert!((edge.distance - 0.02f64.sqrt()).abs() < 1e-12);
        let vertex = sdf.query([1.2, 1.2, 1.2]);
        assert_eq!(vertex.feature, Feature::Vertex);
        assert!((vertex.distance - 0.12f64.sqrt()).abs() < 1e-12);
        // Just inside, near an edge and a vertex.
        assert!(sdf.query([0.99, 0.5, 0.99]).distance < 0.0);
        assert!(sdf.query([0.98, 0.99, 0.99]).distance < 0.0);
    }

    #[test]
    fn brute_force_agrees_on_random_points() {
        use rand::{Rng, SeedableRng};
        let mesh = cube();
        let sdf = SignedDistance::new(&mesh).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        for _ in 0..2000 {
            let p = [
                rng.random_range(-0.5..1.5),
                rng.random_range(-0.5..1.5),
                rng.random_range(-0.5..1.5),
            ];
            let inside = p.iter().all(|&c| (0.0..=1.0).contains(&c));
            // Distance to the unit cube, exactly.
            let outside_d = p
                .iter()
                .map(|&c| {
                    if c < 0.0 {
                        -c
                    } else if c > 1.0 {
                        c - 1.0
                    } else {
                        0.0
                    }
                })
                .map(|d| d * d)
                .sum::<f64>()
                .sqrt();
            let inside_d = p
                .iter()
                .map(|&c| c.min(1.0 - c))
                .fold(f64::INFINITY, f64::min);
            let want = if inside { -inside_d } else { outside_d };
            let got = sdf.query(p).distance;
            assert!((got - want).abs() < 1e-9, "{p:?}: {got} vs {want}");
        }
    }
}
