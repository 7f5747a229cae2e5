//! Triangle meshes: design models (STL, OBJ later) and the ray casting and
//! closest-point queries that simulation and inspection need.
//!
//! Vertices are `f64` (design models of 20 m parts need more than `f32`);
//! duplicate STL corners are merged on load so that the mesh has topology.
//! Queries go through a bounding-volume hierarchy from `parry3d-f64`.
//!
//! ```
//! use mobiscan_algorithms::mesh::TriangleMesh;
//! let mesh = TriangleMesh::try_new(
//!     vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
//!     vec![[0, 1, 2]],
//! )?;
//! assert!((mesh.area() - 0.5).abs() < 1e-12);
//! let hit = mesh.to_query()?.cast_ray([0.2, 0.2, 1.0], [0.0, 0.0, -1.0], 10.0).unwrap();
//! assert!((hit.distance - 1.0).abs() < 1e-12);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

mod obj;
mod ply_mesh;
pub mod shapes;
mod stl;

use std::path::Path;

use parry3d_f64::math::Vector;
use parry3d_f64::query::{Ray, RayCast};
use parry3d_f64::shape::TriMesh;

pub use obj::{read_obj, read_obj_bytes};
pub use ply_mesh::write_ply_mesh;
pub use stl::{ReadMeshError, read_stl, read_stl_bytes, write_stl};

/// An indexed triangle mesh.
#[derive(Debug, Clone, PartialEq)]
pub struct TriangleMesh {
    vertices: Vec<[f64; 3]>,
    triangles: Vec<[u32; 3]>,
}

/// A mesh is malformed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum MeshError {
    /// A triangle refers to a vertex that does not exist.
    #[error("triangle {triangle} refers to vertex {vertex}, but the mesh has {vertices} vertices")]
    BadIndex {
        /// The triangle.
        triangle: usize,
        /// The index.
        vertex: u32,
        /// Vertices in the mesh.
        vertices: usize,
    },
    /// The mesh has no triangles.
    #[error("the mesh has no triangles")]
    Empty,
    /// A vertex coordinate is not finite.
    #[error("vertex {0} has a coordinate that is not finite")]
    NonFinite(usize),
}

impl TriangleMesh {
    /// A mesh from vertices and triangles.
    ///
    /// # Errors
    /// Out-of-range indices, non-finite vertices, or no triangles.
    pub fn try_new(vertices: Vec<[f64; 3]>, triangles: Vec<[u32; 3]>) -> Result<Self, MeshError> {
        if triangles.is_empty() {
            return Err(MeshError::Empty);
        }
        if let Some(i) = vertices
            .iter()
            .position(|v| v.iter().any(|c| !c.is_finite()))
        {
            return Err(MeshError::NonFinite(i));
        }
        for (t, tri) in triangles.iter().enumerate() {
            if let Some(&vertex) = tri.iter().find(|&&v| v as usize >= vertices.len()) {
                return Err(MeshError::BadIndex {
                    triangle: t,
                    vertex,
                    vertices: vertices.len(),
                });
            }
        }
        Ok(Self {
            vertices,
            triangles,
        })
    }

    /// Vertices.
    pub fn vertices(&self) -> &[[f64; 3]] {
        &self.vertices
    }

    /// Triangles as vertex indices.
    pub fn triangles(&self) -> &[[u32; 3]] {
        &self.triangles
    }

    /// The three corners of triangle `t`.
    pub fn corners(&self, t: usize) -> [[f64; 3]; 3] {
        self.triangles[t].map(|v| self.vertices[v as usize])
    }

    /// Area of triangle `t`.
    pub fn triangle_area(&self, t: usize) -> f64 {
        let [a, b, c] = self.corners(t);
        0.5 * norm(cross(sub(b, a), sub(c, a)))
    }

    /// Total surface area.
    pub fn area(&self) -> f64 {
        (0..self.triangles.len())
            .map(|t| self.triangle_area(t))
            .sum()
    }

    /// Unit normal of triangle `t` (right-hand rule), or zero if degenerate.
    pub fn triangle_normal(&self, t: usize) -> [f64; 3] {
        let [a, b, c] = self.corners(t);
        let n = cross(sub(b, a), sub(c, a));
        let len = norm(n);
        if len > 0.0 {
            n.map(|x| x / len)
        } else {
            [0.0; 3]
        }
    }

    /// Axis-aligned bounds.
    pub fn bounds(&self) -> ([f64; 3], [f64; 3]) {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for v in &self.vertices {
            for a in 0..3 {
                lo[a] = lo[a].min(v[a]);
                hi[a] = hi[a].max(v[a]);
            }
        }
        (lo, hi)
    }

    /// Applies `f` to every vertex (e.g. scaling or placing the part).
    pub fn map_vertices(&mut self, f: impl Fn([f64; 3]) -> [f64; 3]) {
        for v in &mut self.vertices {
            *v = f(*v);
        }
    }

    /// Reads a mesh, choosing the format by extension (`.obj`, else STL).
    ///
    /// # Errors
    /// As [`read_stl`] and [`read_obj`].
    pub fn read(path: impl AsRef<Path>) -> Result<Self, ReadMeshError> {
        let path = path.as_ref();
        if path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("obj"))
        {
            read_obj(path)
        } else {
            read_stl(path)
        }
    }

    /// Builds the query structure (bounding-volume hierarchy).
    ///
    /// # Errors
    /// When the mesh has no triangles.
    pub fn to_query(&self) -> Result<MeshQuery, MeshError> {
        let vertices = self
            .vertices
            .iter()
            .map(|v| Vector::new(v[0], v[1], v[2]))
            .collect();
        let mesh = TriMesh::new(vertices, self.triangles.clone()).map_err(|_| MeshError::Empty)?;
        Ok(MeshQuery { mesh })
    }
}

/// Ray casting and closest-point queries over a mesh.
pub struct MeshQuery {
    mesh: TriMesh,
}

impl std::fmt::Debug for MeshQuery {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MeshQuery")
            .field("triangles", &self.mesh.num_triangles())
            .finish()
    }
}

/// Where a ray met the mesh.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RayHit {
    /// Distance along the (unit) ray direction.
    pub distance: f64,
    /// The triangle hit.
    pub triangle: u32,
    /// The triangle's unit normal (facing as the mesh orients it).
    pub normal: [f64; 3],
}

impl MeshQuery {
    /// The first hit of the ray `origin + t·direction` (direction need not be
    /// unit; distances are then in its units) within `max_distance`.
    pub fn cast_ray(
        &self,
        origin: [f64; 3],
        direction: [f64; 3],
        max_distance: f64,
    ) -> Option<RayHit> {
        let len = norm(direction);
        if len == 0.0 || !len.is_finite() {
            return None;
        }
        let unit = direction.map(|c| c / len);
        let ray = Ray::new(
            Vector::new(origin[0], origin[1], origin[2]),
            Vector::new(unit[0], unit[1], unit[2]),
        );
        let hit = self
            .mesh
            .cast_local_ray_and_get_normal(&ray, max_distance, false)?;
        let triangle = match hit.feature {
            parry3d_f64::shape::FeatureId::Face(f) => f,
            _ => 0,
        };
        let triangle = triangle % self.mesh.num_triangles().max(1) as u32;
        Some(RayHit {
            distance: hit.time_of_impact,
            triangle,
            normal: [hit.normal.x, hit.normal.y, hit.normal.z],
        })
    }
}

pub(crate) fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub(crate) fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

pub(crate) fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub(crate) fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}
