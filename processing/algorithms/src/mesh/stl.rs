//! STL (stereolithography) reading and writing, ascii and binary.
//!
//! STL stores every triangle's three corners separately; corners with the
//! same coordinates are merged into one vertex on load.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use super::{TriangleMesh, cross, norm, sub};
use crate::io::{Position, ReadProblem};

/// A mesh file could not be read.
#[derive(Debug, thiserror::Error)]
#[error("{}: {position}: {problem}", path.display())]
pub struct ReadMeshError {
    /// The file.
    pub path: PathBuf,
    /// Where in it.
    pub position: Position,
    /// What is wrong.
    #[source]
    pub problem: ReadProblem,
}

/// Reads an STL file (binary or ascii, detected from the content).
///
/// # Errors
/// A [`ReadMeshError`] naming the file, line or byte, and the problem.
pub fn read_stl(path: impl AsRef<Path>) -> Result<TriangleMesh, ReadMeshError> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| ReadMeshError {
        path: path.to_path_buf(),
        position: Position::File,
        problem: ReadProblem::Io(e),
    })?;
    read_stl_bytes(path, &bytes)
}

/// Reads STL from memory; `path` names it in errors.
///
/// # Errors
/// As [`read_stl`].
pub fn read_stl_bytes(path: &Path, bytes: &[u8]) -> Result<TriangleMesh, ReadMeshError> {
    let fail = |position, problem| ReadMeshError {
        path: path.to_path_buf(),
        position,
        problem,
    };
    let binary_count = (bytes.len() >= 84)
        .then(|| u32::from_le_bytes([bytes[80], bytes[81], bytes[82], bytes[83]]));
    let looks_binary = binary_count.is_some_and(|n| 84 + 50 * u64::from(n) == bytes.len() as u64);
    let mut merger = Merger::default();
    if looks_binary || !bytes.starts_with(b"solid") {
        let Some(n) = binary_count else {
            return Err(fail(
                Position::Byte(bytes.len() as u64),
                ReadProblem::Truncated("a binary STL needs an 84-byte header".into()),
            ));
        };
        let needed = 84 + 50 * u64::from(n);
        if needed > bytes.len() as u64 {
            return Err(fail(
                Position::Byte(80),
                ReadProblem::Truncated(format!(
                    "header declares {n} triangles ({needed} bytes) but the file has {} bytes",
                    bytes.len()
                )),
            ));
        }
        for t in 0..n as usize {
            let record = &bytes[84 + 50 * t..84 + 50 * (t + 1)];
            let corner = |c: usize| {
                let at = 12 + 12 * c;
                let f = |o: usize| {
                    f32::from_le_bytes([
                        record[at + o],
                        record[at + o + 1],
                        record[at + o + 2],
                        record[at + o + 3],
                    ])
                };
                [f(0), f(4), f(8)]
            };
            let corners = [corner(0), corner(1), corner(2)];
            if corners.iter().flatten().any(|c| !c.is_finite()) {
                return Err(fail(
                    Position::Byte(84 + 50 * t as u64),
                    ReadProblem::Value(format!("triangle {t} has a non-finite corner")),
                ));
            }
            merger.push(corners.map(|c| c.map(f64::from)));
        }
    } else {
        read_ascii(bytes, &mut merger)
            .map_err(|(line, problem)| fail(Position::Line(line), problem))?;
    }
    merger
        .finish()
        .map_err(|e| fail(Position::File, ReadProblem::Value(e.to_string())))
}

fn read_ascii(bytes: &[u8], merger: &mut Merger) -> Result<(), (u64, ReadProblem)> {
    let text = std::str::from_utf8(bytes).map_err(|e| {
        let line = bytes[..e.valid_up_to()]
            .iter()
            .filter(|&&b| b == b'\n')
            .count() as u64
            + 1;
        (line, ReadProblem::Value("not text (invalid UTF-8)".into()))
    })?;
    let mut corners: Vec<[f64; 3]> = Vec::with_capacity(3);
    let mut last_line = 0;
    for (index, line) in text.lines().enumerate() {
        let line_no = index as u64 + 1;
        last_line = line_no;
        let mut words = line.split_whitespace();
        match words.next() {
            Some("vertex") => {
                let mut c = [0.0; 3];
                for slot in &mut c {
                    let word = words.next().ok_or((
                        line_no,
                        ReadProblem::Value("vertex needs three numbers".into()),
                    ))?;
                    *slot = word.parse::<f64>().ok().filter(|v| v.is_finite()).ok_or((
                        line_no,
                        ReadProblem::Value(format!("{word:?} is not a finite number")),
                    ))?;
                }
                if corners.len() == 3 {
                    return Err((
                        line_no,
                        ReadProblem::Value("more than three vertices in a facet".into()),
                    ));
                }
                corners.push(c);
            }
            Some("endloop") => {
                let [a, b, c] = corners[..] else {
                    return Err((
                        line_no,
                        ReadProblem::Value(format!("facet has {} vertices, not 3", corners.len())),
                    ));
                };
                merger.push([a, b, c]);
                corners.clear();
            }
            Some("solid" | "facet" | "outer" | "endfacet" | "endsolid") | None => {}
            Some(other) => {
                return Err((
                    line_no,
                    ReadProblem::Value(format!("unexpected keyword {other:?}")),
                ));
            }
        }
    }
    if !corners.is_empty() {
        return Err((
            last_line,
            ReadProblem::Truncated("file ends inside a facet".into()),
        ));
    }
    Ok(())
}

#[derive(Default)]
struct Merger {
    index: HashMap<[u64; 3], u32>,
    vertices: Vec<[f64; 3]>,
    triangles: Vec<[u32; 3]>,
}

impl Merger {
    fn push(&mut self, corners: [[f64; 3]; 3]) {
        let tri = corners.map(|c| {
            // +0.0 and -0.0 are the same corner.
            let key = c.map(|v| (v + 0.0).to_bits());
            let next = self.vertices.len() as u32;
            *self.index.entry(key).or_insert_with(|| {
                self.vertices.push(c);
                next
            })
        });
        self.triangles.push(tri);
    }

    fn finish(self) -> Result<TriangleMesh, super::MeshError> {
        TriangleMesh::try_new(self.vertices, self.triangles)
    }
}

/// Writes a binary STL.
///
/// # Errors
/// The operating system's failure; an earlier file at `path` is left as it was.
pub fn write_stl(path: impl AsRef<Path>, mesh: &TriangleMesh) -> std::io::Result<()> {
    crate::io::write_atomically(path.as_ref(), |out| {
        let mut header = [0u8; 80];
        let tag = b"binary STL written by mobiscan";
        header[..tag.len()].copy_from_slice(tag);
        out.write_all(&header)?;
        let n = u32::try_from(mesh.triangles().len())
            .map_err(|_| std::io::Error::other("too many triangles for STL"))?;
        out.write_all(&n.to_le_bytes())?;
        for t in 0..mesh.triangles().len() {
            let [a, b, c] = mesh.corners(t);
            let n = cross(sub(b, a), sub(c, a));
            let len = norm(n);
            let n = if len > 0.0 {
                n.map(|x| x / len)
            } else {
                [0.0; 3]
            };
            #[allow(clippy::cast_possible_truncation)]
            for v in [n, a, b, c] {
                for x in v {
                    out.write_all(&(x as f32).to_le_bytes())?;
                }
            }
            out.write_all(&[0, 0])?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ascii_and_binary_agree_and_merge_corners() {
        let text = "solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\nendloop\nendfacet\nfacet normal 0 0 1\nouter loop\nvertex 1 0 0\nvertex 1 1 0\nvertex 0 1 0\nendloop\nendfacet\nendsolid t\n";
        let mesh = read_stl_bytes(Path::new("t.stl"), text.as_bytes()).unwrap();
        assert_eq!(mesh.vertices().len(), 4);
        assert_eq!(mesh.triangles().len(), 2);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.stl");
        write_stl(&path, &mesh).unwrap();
        let again = read_stl(&path).unwrap();
        assert_eq!(again, mesh);
    }

    #[test]
    fn truncated_binary_names_the_byte() {
        let mut bytes = vec![0u8; 84];
        bytes[80..84].copy_from_slice(&1000u32.to_le_bytes());
        bytes.extend_from_slice(&[0u8; 60]);
        let err = read_stl_bytes(Path::new("cut.stl"), &bytes).unwrap_err();
        assert_eq!(err.position, Position::Byte(80));
        assert!(err.to_string().starts_with("cut.stl: byte 80: truncated"));
    }

    #[test]
    fn bad_ascii_names_the_line() {
        let text = "solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 zero\n";
        let err = read_stl_bytes(Path::new("bad.stl"), text.as_bytes()).unwrap_err();
        assert_eq!(err.position, Position::Line(4));
    }
}
