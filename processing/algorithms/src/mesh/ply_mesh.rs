//! Writing a triangle mesh as PLY (vertices and faces).
//!
//! Vertices are written as `double`: a reconstructed 20 m part keeps its
//! micrometres (an `f32` at 20 m resolves only about 2 µm), and every PLY
//! reader that matters (Open3D, MeshLab, CloudCompare, Blender) reads
//! doubles. Faces are `list uchar int`, the layout those readers expect.
//!
//! ```
//! use mobiscan_algorithms::io::Encoding;
//! use mobiscan_algorithms::mesh::{TriangleMesh, write_ply_mesh};
//! let mesh = TriangleMesh::try_new(
//!     vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
//!     vec![[0, 1, 2]],
//! )?;
//! let dir = tempfile::tempdir()?;
//! let path = dir.path().join("t.ply");
//! write_ply_mesh(&path, &mesh, Encoding::Ascii)?;
//! let text = std::fs::read_to_string(&path)?;
//! assert!(text.contains("element face 1") && text.ends_with("3 0 1 2\n"));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::io::Write;
use std::path::Path;

use super::TriangleMesh;
use crate::io::{Encoding, write_atomically};

/// Writes `mesh` as PLY: `Ascii`, `BinaryBigEndian`, or little-endian binary
/// for the other encodings.
///
/// # Errors
/// The operating system's failure, or more vertices than a PLY `int` index
/// can name; an earlier file at `path` is left as it was.
pub fn write_ply_mesh(
    path: impl AsRef<Path>,
    mesh: &TriangleMesh,
    encoding: Encoding,
) -> std::io::Result<()> {
    if i32::try_from(mesh.vertices().len()).is_err() {
        return Err(std::io::Error::other(
            "too many vertices for PLY int indices",
        ));
    }
    let format = match encoding {
        Encoding::Ascii => "ascii",
        Encoding::BinaryBigEndian => "binary_big_endian",
        Encoding::Binary | Encoding::Compressed => "binary_little_endian",
    };
    write_atomically(path.as_ref(), |out| {
        write!(
            out,
            "ply\nformat {format} 1.0\ncomment written by mobiscan\nelement vertex {}\nproperty double x\nproperty double y\nproperty double z\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
            mesh.vertices().len(),
            mesh.triangles().len()
        )?;
        match encoding {
            Encoding::Ascii => {
                for v in mesh.vertices() {
                    // `{}` prints the shortest text that reads back exactly.
                    writeln!(out, "{} {} {}", v[0], v[1], v[2])?;
                }
                for t in mesh.triangles() {
                    writeln!(out, "3 {} {} {}", t[0], t[1], t[2])?;
                }
            }
            Encoding::BinaryBigEndian => {
                for v in mesh.vertices() {
                    for c in v {
                        out.write_all(&c.to_be_bytes())?;
                    }
                }
                for t in mesh.triangles() {
                    out.write_all(&[3])?;
                    for &i in t {
                        out.write_all(&i.to_be_bytes())?;
                    }
                }
            }
            Encoding::Binary | Encoding::Compressed => {
                for v in mesh.vertices() {
                    for c in v {
                        out.write_all(&c.to_le_bytes())?;
                    }
                }
                for t in mesh.triangles() {
                    out.write_all(&[3])?;
                    for &i in t {
                        out.write_all(&i.to_le_bytes())?;
                    }
                }
            }
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn binary_layout_is_exact() {
        let mesh = TriangleMesh::try_new(
            vec![[0.5, -1.0, 2.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
            vec![[2, 1, 0]],
        )
        .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.ply");
        write_ply_mesh(&path, &mesh, Encoding::Binary).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let end = b"end_header\n";
        let at = bytes.windows(end.len()).position(|w| w == end).unwrap() + end.len();
        let body = &bytes[at..];
        assert_eq!(body.len(), 3 * 24 + 13);
        assert_eq!(f64::from_le_bytes(body[0..8].try_into().unwrap()), 0.5);
        assert_eq!(f64::from_le_bytes(body[8..16].try_into().unwrap()), -1.0);
        assert_eq!(body[72], 3);
        assert_eq!(i32::from_le_bytes(body[73..77].try_into().unwrap()), 2);
        assert_eq!(i32::from_le_bytes(body[81..85].try_into().unwrap()), 0);
    }
}
