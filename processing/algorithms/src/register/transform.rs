//! Rigid transforms: the 4×4 file format, conversions between a cloud's
//! frame and its local coordinates, and error measures.
//!
//! A transform is an [`Rigid`] (`nalgebra::Isometry3<f64>`), always in `f64`
//! and named for what it maps: `target_from_source` maps a point given in the
//! source's frame into the target's frame. A transform file is 4 lines of 4
//! numbers, row-major (the last row `0 0 0 1`); blank lines and lines
//! starting with `#` are ignored. Reading checks that the upper-left 3×3 is a
//! rotation (orthonormal to 1e-4, determinant +1) and re-orthonormalises it,
//! so a file written with 6 significant digits reads back as an exact
//! rotation.
//!
//! ```
//! use mobiscan_algorithms::register::transform::{format_matrix, parse_matrix, to_matrix};
//! use nalgebra::{Isometry3, Vector3};
//! let t = Isometry3::new(Vector3::new(1.0, 2.0, 3.0), Vector3::new(0.0, 0.0, 0.5));
//! let text = format_matrix(&t);
//! let back = parse_matrix(&text)?;
//! assert!((to_matrix(&back)[0][3] - 1.0).abs() < 1e-12);
//! assert!(parse_matrix("1 0 0\n").is_err());
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// A rigid transform in `f64`.
pub type Rigid = Isometry3<f64>;

/// What is wrong with a transform's text.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum MatrixProblem {
    /// A row has the wrong number of entries.
    #[error("expected 4 numbers, found {0}")]
    RowLength(usize),
    /// An entry is not a number.
    #[error("{0:?} is not a number")]
    NotANumber(String),
    /// An entry is NaN or infinite.
    #[error("{0:?} is not finite")]
    NotFinite(String),
    /// More than 4 rows.
    #[error("more than 4 rows")]
    ExtraRow,
    /// Fewer than 4 rows.
    #[error("found {0} rows, expected 4")]
    MissingRows(usize),
    /// The last row is not `0 0 0 1`.
    #[error("the last row must be 0 0 0 1")]
    NotAffine,
    /// The upper-left 3×3 is not a rotation.
    #[error(
        "the upper-left 3x3 is not a rotation (deviates from orthonormal by {deviation:.3e}, determinant {determinant:.6})"
    )]
    NotARotation {
        /// Largest entry of `RᵀR − I`.
        deviation: f64,
        /// Determinant.
        determinant: f64,
    },
}

/// A transform's text is malformed, with the line (1-based) where known.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}{problem}", line.map(|l| format!("line {l}: ")).unwrap_or_default())]
pub struct ParseMatrixError {
    /// The line, when the problem is on one.
    pub line: Option<usize>,
    /// What is wrong.
    pub problem: MatrixProblem,
}

/// A transform file cannot be read.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TransformFileError {
    /// The file cannot be opened or read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The file's content is malformed.
    #[error("{}: {source}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// What and where.
        source: ParseMatrixError,
    },
}

/// Parses 4 rows of 4 numbers into a rigid transform.
///
/// # Errors
/// A [`ParseMatrixError`] naming the line and the problem.
pub fn parse_matrix(text: &str) -> Result<Rigid, ParseMatrixError> {
    let mut rows: Vec<[f64; 4]> = Vec::with_capacity(4);
    let mut last_line = 0;
    for (n, raw) in text.lines().enumerate() {
        let line = n + 1;
        let content = raw.trim();
        if content.is_empty() || content.starts_with('#') {
            continue;
        }
        let at = |problem| ParseMatrixError {
            line: Some(line),
            problem,
        };
        if rows.len() == 4 {
            return Err(at(MatrixProblem::ExtraRow));
        }
        let fields: Vec<&str> = content
            .split(|c: char| c.is_whitespace() || c == ',')
            .filter(|f| !f.is_empty())
            .collect();
        if fields.len() != 4 {
            return Err(at(MatrixProblem::RowLength(fields.len())));
        }
        let mut row = [0.0; 4];
        for (slot, field) in row.iter_mut().zip(&fields) {
            let v: f64 = field
                .parse()
                .map_err(|_| at(MatrixProblem::NotANumber((*field).to_string())))?;
            if !v.is_finite() {
                return Err(at(MatrixProblem::NotFinite((*field).to_string())));
            }
            *slot = v;
        }
        rows.push(row);
        last_line = line;
    }
    if rows.len() < 4 {
        return Err(ParseMatrixError {
            line: None,
            problem: MatrixProblem::MissingRows(rows.len()),
        });
    }
    let m = [rows[0], rows[1], rows[2], rows[3]];
    from_matrix(&m).map_err(|problem| ParseMatrixError {
        line: matches!(problem, MatrixProblem::NotAffine).then_some(last_line),
        problem,
    })
}

/// Reads a transform file.
///
/// # Errors
/// The file cannot be read or is malformed; the error names the file and
/// the line.
pub fn read_matrix(path: impl AsRef<Path>) -> Result<Rigid, TransformFileError> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|source| TransformFileError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_matrix(&text).map_err(|source| TransformFileError::Parse {
        path: path.to_path_buf(),
        source,
    })
}

/// A rigid transform from a row-major 4×4 matrix.
///
/// # Errors
/// The last row is not `0 0 0 1` or the 3×3 block is not a rotation.
pub fn from_matrix(m: &[[f64; 4]; 4]) -> Result<Rigid, MatrixProblem> {
    if m[3] != [0.0, 0.0, 0.0, 1.0] {
        let close = (0..3).all(|c| m[3][c].abs() < 1e-9) && (m[3][3] - 1.0).abs() < 1e-9;
        if !close {
            return Err(MatrixProblem::NotAffine);
        }
    }
    let r = Matrix3::from_fn(|i, j| m[i][j]);
    let gram = r.transpose() * r - Matrix3::identity();
    let deviation = gram.abs().max();
    let determinant = r.determinant();
    if !(deviation < 1e-4 && determinant > 0.0) {
        return Err(MatrixProblem::NotARotation {
            deviation,
            determinant,
        });
    }
    let rotation = Rotation3::from_matrix_eps(&r, 1e-12, 100, Rotation3::identity());
    Ok(Isometry3::from_parts(
        Translation3::new(m[0][3], m[1][3], m[2][3]),
        UnitQuaternion::from_rotation_matrix(&rotation),
    ))
}

/// The row-major 4×4 matrix of a transform.
pub fn to_matrix(t: &Rigid) -> [[f64; 4]; 4] {
    let h = t.to_homogeneous();
    std::array::from_fn(|i| std::array::from_fn(|j| h[(i, j)]))
}

/// 4 lines of 4 numbers, with enough digits to round-trip `f64`.
pub fn format_matrix(t: &Rigid) -> String {
    let m = to_matrix(t);
    let mut out = String::new();
    for row in m {
        let cells: Vec<String> = row.iter().map(|v| format!("{v:.17e}")).collect();
        out.push_str(&cells.join(" "));
        out.push('\n');
    }
    out
}

/// Converts `target_from_source` between clouds' frames into the transform
/// between their local coordinates (`p_frame = origin + p_local`).
pub fn local_from_frame(
    target_from_source: &Rigid,
    source_origin: [f64; 3],
    target_origin: [f64; 3],
) -> Rigid {
    let to_frame = Translation3::new(source_origin[0], source_origin[1], source_origin[2]);
    let to_local = Translation3::new(-target_origin[0], -target_origin[1], -target_origin[2]);
    Isometry3::from_parts(to_local, UnitQuaternion::identity())
        * target_from_source
        * Isometry3::from_parts(to_frame, UnitQuaternion::identity())
}

/// The inverse of [`local_from_frame`].
pub fn frame_from_local(local: &Rigid, source_origin: [f64; 3], target_origin: [f64; 3]) -> Rigid {
    let from_frame = Translation3::new(-source_origin[0], -source_origin[1], -source_origin[2]);
    let to_frame = Translation3::new(target_origin[0], target_origin[1], target_origin[2]);
    Isometry3::from_parts(to_frame, UnitQuaternion::identity())
        * local
        * Isometry3::from_parts(from_frame, UnitQuaternion::identity())
}

/// Angle of the rotation taking `a` to `b`, in degrees.
pub fn rotation_error_deg(a: &Rigid, b: &Rigid) -> f64 {
    a.rotation.angle_to(&b.rotation).to_degrees()
}

/// Distance between where `a` and `b` put the point `at` (the source
/// centroid makes this the error of the registration itself, independent of
/// where the frame's origin happens to be).
pub fn displacement_error(a: &Rigid, b: &Rigid, at: [f64; 3]) -> f64 {
    let p = nalgebra::Point3::new(at[0], at[1], at[2]);
    (a * p - b * p).norm()
}

/// Distance between the translation parts.
pub fn translation_error(a: &Rigid, b: &Rigid) -> f64 {
    (a.translation.vector - b.translation.vector).norm()
}

/// Applies a transform to a point.
#[inline]
pub fn apply(t: &Rigid, p: [f64; 3]) -> [f64; 3] {
    let q = t * nalgebra::Point3::new(p[0], p[1], p[2]);
    [q.x, q.y, q.z]
}

/// A transform from a rotation vector (axis × angle, radians) and a
/// translation.
pub fn from_rotation_vector(rotation: [f64; 3], translation: [f64; 3]) -> Rigid {
    Isometry3::new(
        Vector3::new(translation[0], translation[1], translation[2]),
        Vector3::new(rotation[0], rotation[1], rotation[2]),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_frames() {
        let t = from_rotation_vector([0.3, -1.2, 2.0], [10.0, -5.0, 0.25]);
        let back = parse_matrix(&format_matrix(&t)).unwrap();
        assert!(rotation_error_deg(&t, &back) < 1e-9);
        assert!(translation_error(&t, &back) < 1e-12);
        let (os, ot) = ([100.0, 0.0, 5.0], [-3.0, 7.0, 1.0]);
        let local = local_from_frame(&t, os, ot);
        // A point at local p in the source is at os + p in its frame.
        let p = [0.5, 0.25, -1.0];
        let via_frame = apply(&t, [os[0] + p[0], os[1] + p[1], os[2] + p[2]]);
        let via_local = apply(&local, p);
        for a in 0..3 {
            assert!((via_frame[a] - (ot[a] + via_local[a])).abs() < 1e-9);
        }
        let again = frame_from_local(&local, os, ot);
        assert!(translation_error(&t, &again) < 1e-9);
    }

    #[test]
    fn malformed_text_names_the_line() {
        let e = parse_matrix("1 0 0 0\n0 1 0 0\n0 0 x 0\n0 0 0 1\n").unwrap_err();
        assert_eq!(e.line, Some(3));
        assert_eq!(e.to_string(), "line 3: \"x\" is not a number");
        let e = parse_matrix("# header\n1 0 0 0\n0 1 0\n").unwrap_err();
        assert_eq!(e.line, Some(3));
        let e = parse_matrix("1 0 0 0\n0 1 0 0\n0 0 1 0\n").unwrap_err();
        assert_eq!(e.problem, MatrixProblem::MissingRows(3));
        let e = parse_matrix("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n").unwrap_err();
        assert!(matches!(e.problem, MatrixProblem::NotARotation { .. }));
        let e = parse_matrix("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n").unwrap_err();
        assert_eq!(e.line, Some(4));
        let e = parse_matrix("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n1 1 1 1\n").unwrap_err();
        assert_eq!(e.problem, MatrixProblem::ExtraRow);
        let e = parse_matrix("1 0 0 NaN\n0 1 0 0\n0 0 1 0\n0 0 0 1\n").unwrap_err();
        assert!(matches!(e.problem, MatrixProblem::NotFinite(_)));
        // A reflection is not a rotation.
        let e = parse_matrix("-1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n").unwrap_err();
        assert!(matches!(e.problem, MatrixProblem::NotARotation { .. }));
    }

    #[test]
    fn six_digit_rotations_are_accepted_and_cleaned() {
        let t = from_rotation_vector([0.1, 0.2, 0.3], [1.0, 2.0, 3.0]);
        let m = to_matrix(&t);
        let text: String = m
            .iter()
            .map(|r| format!("{:.6} {:.6} {:.6} {:.6}\n", r[0], r[1], r[2], r[3]))
            .collect();
        let back = parse_matrix(&text).unwrap();
        assert!(rotation_error_deg(&t, &back) < 1e-3);
    }
}
