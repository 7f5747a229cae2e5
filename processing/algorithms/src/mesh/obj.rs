//! Wavefront OBJ reading (vertices and faces; polygons are fanned into
//! triangles; texture and normal indices are ignored).

use std::path::Path;

use super::TriangleMesh;
use super::stl::ReadMeshError;
use crate::io::{Position, ReadProblem};

/// Reads an OBJ file.
///
/// # Errors
/// A [`ReadMeshError`] naming the file, the line and the problem.
pub fn read_obj(path: impl AsRef<Path>) -> Result<TriangleMesh, ReadMeshError> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| ReadMeshError {
        path: path.to_path_buf(),
        position: Position::File,
        problem: ReadProblem::Io(e),
    })?;
    read_obj_bytes(path, &bytes)
}

/// Reads OBJ from memory; `path` names it in errors.
///
/// # Errors
/// As [`read_obj`].
pub fn read_obj_bytes(path: &Path, bytes: &[u8]) -> Result<TriangleMesh, ReadMeshError> {
    let fail = |line: u64, problem: ReadProblem| ReadMeshError {
        path: path.to_path_buf(),
        position: Position::Line(line),
        problem,
    };
    let text = std::str::from_utf8(bytes).map_err(|e| {
        let line = bytes[..e.valid_up_to()]
            .iter()
            .filter(|&&b| b == b'\n')
            .count() as u64
            + 1;
        fail(line, ReadProblem::Value("not text (invalid UTF-8)".into()))
    })?;
    let mut vertices: Vec<[f64; 3]> = Vec::new();
    let mut triangles: Vec<[u32; 3]> = Vec::new();
    for (index, line) in text.lines().enumerate() {
        let line_no = index as u64 + 1;
        let mut words = line.split_whitespace();
        match words.next() {
            Some("v") => {
                let mut v = [0.0; 3];
                for slot in &mut v {
                    let word = words.next().ok_or_else(|| {
                        fail(
                            line_no,
                            ReadProblem::Value("a vertex needs three numbers".into()),
                        )
                    })?;
                    *slot = word
                        .parse::<f64>()
                        .ok()
                        .filter(|x| x.is_finite())
                        .ok_or_else(|| {
                            fail(
                                line_no,
                                ReadProblem::Value(format!("{word:?} is not a finite number")),
                            )
                        })?;
                }
                vertices.push(v);
            }
            Some("f") => {
                let mut corners = Vec::with_capacity(4);
                for word in words {
                    let first = word.split('/').next().unwrap_or("");
                    let raw: i64 = first.parse().map_err(|_| {
                        fail(
                            line_no,
                            ReadProblem::Value(format!(
                                "face index {word:?} is not a whole number"
                            )),
                        )
                    })?;
                    // OBJ indices are 1-based; negative ones count back from the end.
                    let resolved = if raw > 0 {
                        raw - 1
                    } else {
                        vertices.len() as i64 + raw
                    };
                    let index = u32::try_from(resolved)
                        .ok()
                        .filter(|&i| (i as usize) < vertices.len())
                        .ok_or_else(|| {
                            fail(
                                line_no,
                                ReadProblem::Value(format!(
                                    "face index {raw} refers to no vertex ({} so far)",
                                    vertices.len()
                                )),
                            )
                        })?;
                    corners.push(index);
                }
                if corners.len() < 3 {
                    return Err(fail(
                        line_no,
                        ReadProblem::Value("a face needs at least three corners".into()),
                    ));
                }
                for i in 1..corners.len() - 1 {
                    triangles.push([corners[0], corners[i], corners[i + 1]]);
                }
            }
            _ => {}
        }
    }
    TriangleMesh::try_new(vertices, triangles).map_err(|e| ReadMeshError {
        path: path.to_path_buf(),
        position: Position::File,
        problem: ReadProblem::Value(e.to_string()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quads_are_fanned_and_bad_indices_named() {
        let text = "# quad\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//1 4//1\n";
        let mesh = read_obj_bytes(Path::new("q.obj"), text.as_bytes()).unwrap();
        assert_eq!(mesh.triangles(), &[[0, 1, 2], [0, 2, 3]]);
        let err = read_obj_bytes(Path::new("bad.obj"), b"v 0 0 0\nf 1 2 3\n").unwrap_err();
        assert_eq!(err.position, Position::Line(2));
    }
}
