//! Read-only access to the report directory: path checks that make
//! anything outside it unreachable, and the deviation cloud in the page's
//! binary form.

use std::path::{Path, PathBuf};

/// Binary deviation magic (`MSD1`, `u32` count, `f32` tolerance in mm, then
/// `count` × (x, y, z in m, deviation in mm) as `f32`).
pub const DEVIATION_MAGIC: &[u8; 4] = b"MSD1";

/// Most deviation points sent to the page.
pub const MAX_DEVIATION_POINTS: usize = 200_000;

/// Why a report file was not served.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum ReportFileError {
    /// The name has characters or components that are not allowed.
    #[error("bad file name {0:?}: letters, digits, '.', '_', '-' and '/' only, no '..'")]
    BadName(String),
    /// No such file in the report directory.
    #[error("no report file {0:?}")]
    NotFound(String),
    /// The name resolves outside the report directory (e.g. a symlink).
    #[error("{0:?} is outside the report directory")]
    Outside(String),
}

impl ReportFileError {
    /// The HTTP status.
    pub fn status(&self) -> u16 {
        match self {
            Self::BadName(_) => 400,
            Self::NotFound(_) => 404,
            Self::Outside(_) => 403,
        }
    }
}

/// Resolves `name` (relative, as in `/report/NAME`) to a regular file inside
/// `dir`: the name may only hold `[A-Za-z0-9._-/]`, no empty, `.` or `..`
/// components; the result is canonicalized (symlinks resolved) and must
/// still lie under the canonical `dir`.
///
/// # Errors
/// [`ReportFileError`].
pub fn resolve(dir: &Path, name: &str) -> Result<PathBuf, ReportFileError> {
    let allowed = |b: u8| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-' | b'/');
    if name.is_empty()
        || name.len() > 255
        || !name.bytes().all(allowed)
        || name
            .split('/')
            .any(|c| c.is_empty() || c == "." || c == "..")
    {
        return Err(ReportFileError::BadName(name.to_string()));
    }
    let root = dir
        .canonicalize()
        .map_err(|_| ReportFileError::NotFound(name.to_string()))?;
    let full = root
        .join(name)
        .canonicalize()
        .map_err(|_| ReportFileError::NotFound(name.to_string()))?;
    if !full.starts_with(&root) {
        return Err(ReportFileError::Outside(name.to_string()));
    }
    if !full.is_file() {
        return Err(ReportFileError::NotFound(name.to_string()));
    }
    Ok(full)
}

/// `Content-Type` by extension.
pub fn content_type(path: &Path) -> &'static str {
    match path.extension().and_then(|e| e.to_str()) {
        Some("html") => "text/html; charset=utf-8",
        Some("json") => "application/json",
        Some("png") => "image/png",
        Some("svg") => "image/svg+xml",
        Some("csv") => "text/csv",
        Some("txt" | "md") => "text/plain; charset=utf-8",
        _ => "application/octet-stream",
    }
}

/// Why the deviation cloud could not be read.
#[derive(Debug, thiserror::Error)]
pub enum DeviationError {
    /// The file could not be read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The file is not the report's deviation PLY.
    #[error("{}: byte {offset}: {what}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// Where.
        offset: usize,
        /// What is wrong.
        what: &'static str,
    },
}

/// The header `processing inspect` writes for `deviation.ply`.
const EXPECTED_PROPERTIES: &str = "property double x\nproperty double y\nproperty double z\nproperty float deviation_mm\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n";

/// Reads the report's `deviation.ply` (binary little-endian, x y z double,
/// deviation_mm float, rgb) and encodes at most [`MAX_DEVIATION_POINTS`]
/// (evenly spaced) in the page's binary form with `tolerance_mm`.
///
/// # Errors
/// [`DeviationError`] naming the file and byte.
pub fn deviation_binary(path: &Path, tolerance_mm: f64) -> Result<Vec<u8>, DeviationError> {
    let bytes = std::fs::read(path).map_err(|source| DeviationError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let fail = |offset: usize, what: &'static str| DeviationError::Format {
        path: path.to_path_buf(),
        offset,
        what,
    };
    let head_end = bytes
        .windows(11)
        .position(|w| w == b"end_header\n")
        .map(|i| i + 11)
        .ok_or_else(|| fail(0, "no end_header"))?;
    let head =
        std::str::from_utf8(&bytes[..head_end]).map_err(|_| fail(0, "header is not text"))?;
    if !head.starts_with("ply\nformat binary_little_endian 1.0\n") {
        return Err(fail(0, "not a binary little-endian PLY"));
    }
    let count: usize = head
        .lines()
        .find_map(|l| l.strip_prefix("element vertex "))
        .and_then(|n| n.trim().parse().ok())
        .ok_or_else(|| fail(0, "no vertex count"))?;
    let props_at = head
        .find("property ")
        .ok_or_else(|| fail(0, "no properties"))?;
    if &head[props_at..] != EXPECTED_PROPERTIES {
        return Err(fail(
            props_at,
            "properties are not x y z deviation_mm red green blue",
        ));
    }
    const STRIDE: usize = 3 * 8 + 4 + 3;
    let body = &bytes[head_end..];
    let need = count
        .checked_mul(STRIDE)
        .ok_or_else(|| fail(head_end, "vertex count too large"))?;
    if body.len() < need {
        return Err(fail(bytes.len(), "file ends before the last vertex"));
    }
    let step = count.div_ceil(MAX_DEVIATION_POINTS).max(1);
    let kept = count.div_ceil(step);
    let mut out = Vec::with_capacity(12 + kept * 16);
    out.extend_from_slice(DEVIATION_MAGIC);
    out.extend_from_slice(&(kept as u32).to_le_bytes());
    #[allow(clippy::cast_possible_truncation)]
    out.extend_from_slice(&(tolerance_mm as f32).to_le_bytes());
    let f64_at = |r: &[u8], i: usize| {
        let mut b = [0u8; 8];
        b.copy_from_slice(&r[i..i + 8]);
        f64::from_le_bytes(b)
    };
    for record in body[..need].chunks_exact(STRIDE).step_by(step) {
        for i in 0..3 {
            #[allow(clippy::cast_possible_truncation)]
            out.extend_from_slice(&(f64_at(record, 8 * i) as f32).to_le_bytes());
        }
        out.extend_from_slice(&record[24..28]);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_outside_or_odd_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("report.json"), "{}").unwrap();
        assert!(resolve(dir.path(), "report.json").is_ok());
        for bad in [
            "../etc/passwd",
            "a/../report.json",
            "/etc/passwd",
            "./report.json",
            "x%2e",
            "a//b",
            "",
        ] {
            assert!(
                matches!(resolve(dir.path(), bad), Err(ReportFileError::BadName(_))),
                "{bad}"
            );
        }
        assert!(matches!(
            resolve(dir.path(), "missing.json"),
            Err(ReportFileError::NotFound(_))
        ));
        let outside = tempfile::NamedTempFile::new().unwrap();
        std::os::unix::fs::symlink(outside.path(), dir.path().join("link.json")).unwrap();
        assert!(matches!(
            resolve(dir.path(), "link.json"),
            Err(ReportFileError::Outside(_))
        ));
    }

    #[test]
    fn deviation_ply_is_checked() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("deviation.ply");
        let mut ply = format!(
            "ply\nformat binary_little_endian 1.0\nelement vertex 2\n{EXPECTED_PROPERTIES}"
        )
        .into_bytes();
        for (x, d) in [(1.0f64, 0.25f32), (2.0, -0.5)] {
            for v in [x, 0.0, 0.0] {
                ply.extend_from_slice(&v.to_le_bytes());
            }
            ply.extend_from_slice(&d.to_le_bytes());
            ply.extend_from_slice(&[1, 2, 3]);
        }
        std::fs::write(&p, &ply).unwrap();
        let b = deviation_binary(&p, 0.5).unwrap();
        assert_eq!(&b[..4], DEVIATION_MAGIC);
        assert_eq!(b.len(), 12 + 2 * 16);
        assert_eq!(f32::from_le_bytes([b[24], b[25], b[26], b[27]]), 0.25);
        std::fs::write(&p, &ply[..ply.len() - 5]).unwrap();
        let e = deviation_binary(&p, 0.5).unwrap_err().to_string();
        assert!(e.contains("ends before the last vertex"), "{e}");
    }
}
