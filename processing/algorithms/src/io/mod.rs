//! Reading and writing point clouds: PLY, PCD and XYZ.
//!
//! Readers stream the file, never trust a count in a header further than the
//! bytes that follow it (a PLY that claims 10^12 vertices fails at once,
//! without allocating for them), drop non-finite points and count them, and
//! report every problem as `file: line N` or `file: byte N` and what is wrong.
//! Writers go through a temporary file in the target's folder that is renamed
//! into place only when complete, so a failed write never clobbers what was
//! there.
//!
//! ```no_run
//! use mobiscan_algorithms::io::{read_cloud, write_cloud, ReadOptions, WriteOptions};
//! let loaded = read_cloud("scan.pcd", &ReadOptions::default())?;
//! println!("{} points, {} non-finite dropped", loaded.cloud.len(), loaded.dropped_non_finite);
//! write_cloud("scan.ply", &loaded.cloud, &WriteOptions::default())?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

mod error;
mod pcd;
mod ply;
mod source;
mod xyz;

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

pub use error::{Position, ReadCloudError, ReadProblem, WriteCloudError};

use crate::cloud::PointCloud;
use error::{Located, ReadResult};
use source::Source;

/// Cloud file formats, chosen by extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CloudFormat {
    /// Stanford polygon format (`.ply`); faces are skipped.
    Ply,
    /// Point Cloud Library format (`.pcd`).
    Pcd,
    /// Plain text, `x y z` per line (`.xyz`, `.txt`, `.csv`).
    Xyz,
    /// Plain text, `x y z nx ny nz` per line (`.xyzn`).
    Xyzn,
}

impl CloudFormat {
    /// The format a path's extension names, if any.
    pub fn from_path(path: &Path) -> Option<Self> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        match ext.as_str() {
            "ply" => Some(Self::Ply),
            "pcd" => Some(Self::Pcd),
            "xyz" | "txt" | "csv" | "pts" => Some(Self::Xyz),
            "xyzn" => Some(Self::Xyzn),
            _ => None,
        }
    }
}

/// How a body is encoded on disk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Encoding {
    /// Text.
    Ascii,
    /// Binary, little-endian (PLY) or native PCD binary.
    #[default]
    Binary,
    /// Binary, big-endian (PLY only; PCD has no big-endian form).
    BinaryBigEndian,
    /// PCD `binary_compressed` (LZF); PLY writes binary instead.
    Compressed,
}

/// Options for [`read_cloud`].
#[derive(Debug, Clone, Default)]
pub struct ReadOptions {
    /// Also keep every finite point's coordinates exactly as the file gave
    /// them, in `f64` (needed to reproduce peers that compute in double from
    /// text files; costs 24 bytes a point).
    pub keep_f64: bool,
}

/// Options for [`write_cloud`].
#[derive(Debug, Clone, Default)]
pub struct WriteOptions {
    /// Body encoding.
    pub encoding: Encoding,
}

/// A cloud read from a file, with what the reader saw.
#[derive(Debug, Clone)]
pub struct LoadedCloud {
    /// The finite points, in file order.
    pub cloud: PointCloud,
    /// Points dropped because a coordinate was NaN or infinite.
    pub dropped_non_finite: u64,
    /// Width and height of an organized (image-like) cloud, as declared.
    pub organized: Option<(u64, u64)>,
    /// The format read.
    pub format: CloudFormat,
    /// Exact coordinates of the finite points, when [`ReadOptions::keep_f64`].
    pub exact_positions: Option<Vec<[f64; 3]>>,
}

/// Reads a cloud, choosing the format by extension.
///
/// # Errors
/// A [`ReadCloudError`] naming the file, the line or byte, and the problem.
pub fn read_cloud(
    path: impl AsRef<Path>,
    options: &ReadOptions,
) -> Result<LoadedCloud, ReadCloudError> {
    let path = path.as_ref();
    let fail = |located: Located| located.in_file(path.to_path_buf());
    let format = CloudFormat::from_path(path)
        .ok_or_else(|| fail(Located::at(Position::File, ReadProblem::UnknownFormat)))?;
    let file =
        File::open(path).map_err(|e| fail(Located::at(Position::File, ReadProblem::Io(e))))?;
    let len = file
        .metadata()
        .map_err(|e| fail(Located::at(Position::File, ReadProblem::Io(e))))?
        .len();
    read_from(Source::new(file, len), format, options).map_err(fail)
}

/// Reads a cloud from bytes in memory, as if from a file named `name`
/// (whose extension picks the format). Used by fuzzing and tests.
///
/// # Errors
/// As [`read_cloud`].
pub fn read_cloud_bytes(
    name: &str,
    bytes: &[u8],
    options: &ReadOptions,
) -> Result<LoadedCloud, ReadCloudError> {
    let path = PathBuf::from(name);
    let fail = |located: Located| located.in_file(path.clone());
    let format = CloudFormat::from_path(&path)
        .ok_or_else(|| fail(Located::at(Position::File, ReadProblem::UnknownFormat)))?;
    read_from(Source::new(bytes, bytes.len() as u64), format, options).map_err(fail)
}

fn read_from<R: std::io::Read>(
    mut source: Source<R>,
    format: CloudFormat,
    options: &ReadOptions,
) -> ReadResult<LoadedCloud> {
    let mut builder = CloudBuilder::new(options.keep_f64);
    let organized = match format {
        CloudFormat::Ply => ply::read(&mut source, &mut builder),
        CloudFormat::Pcd => pcd::read(&mut source, &mut builder),
        CloudFormat::Xyz => xyz::read(&mut source, &mut builder, false),
        CloudFormat::Xyzn => xyz::read(&mut source, &mut builder, true),
    }?;
    Ok(builder.finish(format, organized))
}

/// Writes a cloud, choosing the format by extension. The file appears
/// complete or not at all.
///
/// # Errors
/// An unknown extension, or the operating system's failure (disk full, no
/// permission); any earlier file at `path` is then left untouched.
pub fn write_cloud(
    path: impl AsRef<Path>,
    cloud: &PointCloud,
    options: &WriteOptions,
) -> Result<(), WriteCloudError> {
    let path = path.as_ref();
    let format = CloudFormat::from_path(path).ok_or_else(|| WriteCloudError::UnknownFormat {
        path: path.to_path_buf(),
    })?;
    let io_error = |source| WriteCloudError::Io {
        path: path.to_path_buf(),
        source,
    };
    write_atomically(path, |out| match format {
        CloudFormat::Ply => ply::write(out, cloud, options.encoding),
        CloudFormat::Pcd => pcd::write(out, cloud, options.encoding),
        CloudFormat::Xyz => xyz::write(out, cloud, false),
        CloudFormat::Xyzn => xyz::write(out, cloud, true),
    })
    .map_err(io_error)
}

/// Runs `body` against a temporary file beside `path`, then renames it over
/// `path`. On failure the temporary file is removed and `path` is untouched.
pub fn write_atomically(
    path: &Path,
    body: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
) -> std::io::Result<()> {
    let dir = match path.parent() {
        Some(parent) if !parent.as_os_str().is_empty() => parent.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let file_name = path
        .file_name()
        .map_or_else(|| "out".into(), |n| n.to_string_lossy().into_owned());
    let tmp = dir.join(format!(".{file_name}.tmp-{}", std::process::id()));
    let result = (|| {
        let mut out = BufWriter::with_capacity(1 << 20, File::create(&tmp)?);
        body(&mut out)?;
        let file = out
            .into_inner()
            .map_err(std::io::IntoInnerError::into_error)?;
        file.sync_data()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        // Best effort: the temporary may not exist if creation failed.
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Collects points from a reader: decides the local origin, drops and counts
/// non-finite points, keeps attribute arrays aligned.
pub(crate) struct CloudBuilder {
    origin: Option<[f64; 3]>,
    positions: Vec<[f32; 3]>,
    normals: Option<Vec<[f32; 3]>>,
    intensities: Option<Vec<f32>>,
    exact: Option<Vec<[f64; 3]>>,
    dropped_non_finite: u64,
}

/// Coordinates at or beyond this magnitude (in file units) get a local origin,
/// so that `f32` offsets keep sub-micrometre resolution on large parts.
const ORIGIN_THRESHOLD: f64 = 64.0;

impl CloudBuilder {
    pub(crate) fn new(keep_f64: bool) -> Self {
        Self {
            origin: None,
            positions: Vec::new(),
            normals: None,
            intensities: None,
            exact: keep_f64.then(Vec::new),
            dropped_non_finite: 0,
        }
    }

    /// Declares which attributes the file carries and reserves room for
    /// `capacity` points (the caller bounds it by the bytes left). The
    /// memory is asked for up front, so that a file larger than the
    /// process may hold (its memory ceiling, `RLIMIT_AS`) is refused with
    /// an error at `at` instead of aborting the process half-way through.
    pub(crate) fn prepare(
        &mut self,
        has_normals: bool,
        has_intensity: bool,
        capacity: usize,
        at: Position,
    ) -> ReadResult<()> {
        let per_point = 12
            + if has_normals { 12 } else { 0 }
            + if has_intensity { 4 } else { 0 }
            + if self.exact.is_some() { 24 } else { 0 };
        let refused = || {
            Located::at(
                at,
                ReadProblem::OutOfMemory(format!(
                    "{capacity} points need {} bytes, more than this process may allocate",
                    capacity.saturating_mul(per_point)
                )),
            )
        };
        self.positions
            .try_reserve_exact(capacity)
            .map_err(|_| refused())?;
        if has_normals {
            let mut normals = Vec::new();
            normals.try_reserve_exact(capacity).map_err(|_| refused())?;
            self.normals = Some(normals);
        }
        if has_intensity {
            let mut intensities = Vec::new();
            intensities
                .try_reserve_exact(capacity)
                .map_err(|_| refused())?;
            self.intensities = Some(intensities);
        }
        if let Some(exact) = &mut self.exact {
            exact.try_reserve_exact(capacity).map_err(|_| refused())?;
        }
        Ok(())
    }

    /// Fixes the origin to zero: the source is `f32`, so offsets gain nothing.
    pub(crate) fn use_zero_origin(&mut self) {
        self.origin.get_or_insert([0.0; 3]);
    }

    /// Uses `origin` (declared by the file) for every point.
    pub(crate) fn set_origin(&mut self, origin: [f64; 3]) {
        self.origin = Some(origin);
    }

    /// The origin chosen so far (`None` before the first finite point).
    pub(crate) fn origin(&self) -> Option<[f64; 3]> {
        self.origin
    }

    /// Adds a point given in `f32` file coordinates (origin must be zero).
    #[inline]
    pub(crate) fn push_f32(&mut self, p: [f32; 3], normal: [f32; 3], intensity: f32) {
        if self.origin.is_some_and(|o| o != [0.0; 3]) {
            // The file declared an origin: store offsets from it.
            self.push_f64(p.map(f64::from), normal, intensity);
            return;
        }
        if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
            self.dropped_non_finite += 1;
            return;
        }
        self.use_zero_origin();
        self.positions.push(p);
        if let Some(exact) = &mut self.exact {
            exact.push([f64::from(p[0]), f64::from(p[1]), f64::from(p[2])]);
        }
        self.push_attributes(normal, intensity);
    }

    /// Adds a point given in `f64` file coordinates.
    #[inline]
    pub(crate) fn push_f64(&mut self, p: [f64; 3], normal: [f32; 3], intensity: f32) {
        if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
            self.dropped_non_finite += 1;
            return;
        }
        let origin = *self.origin.get_or_insert_with(|| origin_for(p));
        #[allow(clippy::cast_possible_truncation)]
        let local = [
            (p[0] - origin[0]) as f32,
            (p[1] - origin[1]) as f32,
            (p[2] - origin[2]) as f32,
        ];
        if !(local[0].is_finite() && local[1].is_finite() && local[2].is_finite()) {
            // Finite in f64 but beyond f32's range from the origin.
            self.dropped_non_finite += 1;
            return;
        }
        self.positions.push(local);
        if let Some(exact) = &mut self.exact {
            exact.push(p);
        }
        self.push_attributes(normal, intensity);
    }

    /// Adds an `f32` point (origin zero) whose exact text value was `exact`.
    #[inline]
    pub(crate) fn push_f32_with_exact(
        &mut self,
        p: [f32; 3],
        exact: [f64; 3],
        normal: [f32; 3],
        intensity: f32,
    ) {
        if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
            self.dropped_non_finite += 1;
            return;
        }
        self.use_zero_origin();
        self.positions.push(p);
        if let Some(store) = &mut self.exact {
            store.push(exact);
        }
        self.push_attributes(normal, intensity);
    }

    #[inline]
    fn push_attributes(&mut self, normal: [f32; 3], intensity: f32) {
        if let Some(normals) = &mut self.normals {
            normals.push(normal);
        }
        if let Some(intensities) = &mut self.intensities {
            intensities.push(intensity);
        }
    }

    pub(crate) fn wants_exact(&self) -> bool {
        self.exact.is_some()
    }

    fn finish(self, format: CloudFormat, organized: Option<(u64, u64)>) -> LoadedCloud {
        let origin = self.origin.unwrap_or([0.0; 3]);
        let cloud =
            PointCloud::try_from_parts(origin, self.positions, self.normals, self.intensities);
        // The builder pushes every attribute with every position, so the
        // lengths always agree; fall back to positions only if they ever do not.
        let cloud = match cloud {
            Ok(cloud) => cloud,
            Err(_) => PointCloud::new(),
        };
        LoadedCloud {
            cloud,
            dropped_non_finite: self.dropped_non_finite,
            organized,
            format,
            exact_positions: self.exact,
        }
    }
}

/// The origin for a cloud whose first finite point is `p`: zero for small
/// coordinates (so text values round-trip exactly), else `p` rounded to whole
/// units.
pub(crate) fn origin_for(p: [f64; 3]) -> [f64; 3] {
    if p.iter().all(|c| c.abs() < ORIGIN_THRESHOLD) {
        [0.0; 3]
    } else {
        [p[0].round(), p[1].round(), p[2].round()]
    }
}

/// The comment that records a cloud's local origin, so that mobiscan reads
/// its own files back bit for bit (other readers see frame coordinates).
pub(crate) const ORIGIN_TAG: &str = "mobiscan_origin";

/// The comment body recording `cloud`'s origin, if it has one.
pub(crate) fn origin_comment(cloud: &PointCloud) -> Option<String> {
    let o = cloud.origin();
    (o != [0.0; 3]).then(|| format!("{ORIGIN_TAG} {} {} {}", o[0], o[1], o[2]))
}

/// Parses the body of an origin comment (`mobiscan_origin x y z`).
pub(crate) fn parse_origin_comment(text: &str) -> Option<[f64; 3]> {
    let mut words = text.split_whitespace();
    if words.next()? != ORIGIN_TAG {
        return None;
    }
    let mut o = [0.0; 3];
    for slot in &mut o {
        *slot = words
            .next()?
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())?;
    }
    Some(o)
}

/// Writes a cloud's point `i` in frame coordinates as text, shortest form
/// that reads back to the same value.
pub(crate) fn write_position_text(
    out: &mut impl Write,
    cloud: &PointCloud,
    i: usize,
) -> std::io::Result<()> {
    let p = cloud.positions()[i];
    if cloud.origin() == [0.0; 3] {
        write!(out, "{} {} {}", p[0], p[1], p[2])
    } else {
        let q = cloud.point_in_frame(i);
        write!(out, "{} {} {}", q[0], q[1], q[2])
    }
}

/// Reads up to `n` records of `stride` bytes each from `source` in chunks,
/// calling `each` with every record. Used by the binary readers.
pub(crate) fn for_each_record<R: std::io::Read>(
    source: &mut Source<R>,
    n: u64,
    stride: usize,
    what: &str,
    mut each: impl FnMut(&[u8]),
) -> ReadResult<()> {
    const CHUNK_BYTES: usize = 1 << 20;
    let per_chunk = (CHUNK_BYTES / stride.max(1)).max(1);
    let mut buf = vec![0u8; per_chunk * stride];
    let mut left = n;
    while left > 0 {
        let take = usize::try_from(left).map_or(per_chunk, |l| l.min(per_chunk));
        let bytes = &mut buf[..take * stride];
        source.read_exact(bytes, what)?;
        for record in bytes.chunks_exact(stride) {
            each(record);
        }
        left -= take as u64;
    }
    Ok(())
}
