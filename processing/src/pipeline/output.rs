//! The end of a run: a global SOR over the fused voxel centroids (the
//! `denoise --auto` parameters) and the files in `--out DIR`:
//! `fused.ply`, `station_NNN.ply` per mission step, `fused_frames.txt`
//! (the ids of the frames fused, one per line: what a replay needs to
//! reproduce the run) and `summary.json`.
//!
//! ```
//! use mobiscan_processing::pipeline::output::{write_outputs, OutputOptions, read_frame_ids};
//! use mobiscan_processing::pipeline::{OwnedFrame, Pipeline, PipelineParams};
//! let fusion = Pipeline::<OwnedFrame>::try_start(&PipelineParams::default()).unwrap().finish().unwrap();
//! let dir = tempfile::tempdir().unwrap();
//! let written = write_outputs(dir.path(), &fusion, &OutputOptions::default()).unwrap();
//! assert_eq!(written.fused_points, 0);
//! assert!(read_frame_ids(&dir.path().join("fused_frames.txt")).unwrap().is_empty());
//! ```

use std::io::Write;
use std::path::{Path, PathBuf};

use serde_json::{Value, json};

use mobiscan_algorithms::cloud::PointCloud;
use mobiscan_algorithms::denoise::tiled::TileOptions;
use mobiscan_algorithms::denoise::{self, AutoSorConfig};
use mobiscan_algorithms::io::{self, Encoding, WriteOptions};

use super::Fusion;
use super::voxel::VoxelMap;

/// Above this many fused points the final SOR runs in tiles
/// ([`denoise::tiled`]): the same points kept, about half the memory.
pub const TILED_SOR_ABOVE_POINTS: usize = 2_000_000;

/// What to write.
#[derive(Debug, Clone)]
pub struct OutputOptions {
    /// Run the global SOR before writing `fused.ply`.
    pub sor: bool,
    /// Write per-station clouds.
    pub stations: bool,
}

impl Default for OutputOptions {
    fn default() -> Self {
        Self {
            sor: true,
            stations: true,
        }
    }
}

/// Writing the outputs failed.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    /// The directory could not be created.
    #[error("{path}: cannot create output directory: {cause}")]
    Dir {
        /// Directory.
        path: PathBuf,
        /// The OS error.
        cause: std::io::Error,
    },
    /// A cloud could not be written.
    #[error(transparent)]
    Cloud(#[from] io::WriteCloudError),
    /// A text file could not be written.
    #[error("{path}: cannot write: {cause}")]
    Text {
        /// File.
        path: PathBuf,
        /// The OS error.
        cause: std::io::Error,
    },
}

/// A frame-id list that could not be read.
#[derive(Debug, thiserror::Error)]
pub enum FrameIdsError {
    /// The file could not be read.
    #[error("{path}: {cause}")]
    Io {
        /// File.
        path: PathBuf,
        /// The OS error.
        cause: std::io::Error,
    },
    /// A line is not a frame id.
    #[error("{path}:{line}: `{text}` is not a frame id")]
    Parse {
        /// File.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// The offending text.
        text: String,
    },
}

/// What was written.
#[derive(Debug, Clone)]
pub struct Written {
    /// Voxels before the SOR.
    pub voxels: usize,
    /// Points in `fused.ply`.
    pub fused_points: usize,
    /// The SOR's figures (`null` when skipped).
    pub sor: Value,
    /// Files written.
    pub files: Vec<PathBuf>,
}

impl Written {
    /// As JSON.
    pub fn json(&self) -> Value {
        json!({
            "voxels": self.voxels,
            "fused_points": self.fused_points,
            "sor": self.sor,
            "files": self.files,
        })
    }
}

/// The global SOR over a cloud (auto parameters). Returns the kept cloud
/// and its figures; clouds too small for the neighbourhood are kept whole.
pub fn global_sor(cloud: &PointCloud) -> (PointCloud, Value) {
    let config = AutoSorConfig::default();
    if cloud.len() <= config.k + 1 {
        return (
            cloud.clone(),
            json!({"skipped": format!("{} points: too few for k = {}", cloud.len(), config.k)}),
        );
    }
    // A large cloud is denoised in tiles: the same kept set, with the
    // neighbour index bounded by a tile instead of the part.
    let result = if cloud.len() > TILED_SOR_ABOVE_POINTS {
        denoise::tiled::tiled_auto_parameters(cloud.positions(), &config, &TileOptions::default())
            .map(|(choice, outcome, _)| (choice, outcome))
    } else {
        denoise::auto_parameters(cloud.positions(), &config, &|_| {})
    };
    match result {
        Ok((choice, outcome)) => {
            let kept = cloud.select(&outcome.kept);
            let figures = json!({
                "k": choice.k,
                "std_ratio": choice.std_ratio,
                "threshold": choice.threshold,
                "points_in": cloud.len(),
                "points_kept": kept.len(),
            });
            (kept, figures)
        }
        Err(e) => (cloud.clone(), json!({"skipped": e.to_string()})),
    }
}

fn write_cloud(
    path: &Path,
    cloud: &PointCloud,
    files: &mut Vec<PathBuf>,
) -> Result<(), OutputError> {
    io::write_cloud(
        path,
        cloud,
        &WriteOptions {
            encoding: Encoding::Binary,
        },
    )?;
    files.push(path.to_path_buf());
    Ok(())
}

fn write_text(
    path: &Path,
    body: impl FnOnce(&mut dyn Write) -> std::io::Result<()>,
    files: &mut Vec<PathBuf>,
) -> Result<(), OutputError> {
    io::write_atomically(path, |out| body(out)).map_err(|cause| OutputError::Text {
        path: path.to_path_buf(),
        cause,
    })?;
    files.push(path.to_path_buf());
    Ok(())
}

fn station_cloud(map: &VoxelMap, sor: bool) -> PointCloud {
    let c = map.centroids();
    if sor { global_sor(&c).0 } else { c }
}

/// Writes `fused.ply`, the station clouds, `fused_frames.txt` and
/// `summary.json` (the fusion summary plus `extra`) into `dir`.
///
/// # Errors
/// [`OutputError`] naming the file.
pub fn write_outputs(
    dir: &Path,
    fusion: &Fusion,
    options: &OutputOptions,
) -> Result<Written, OutputError> {
    write_outputs_with(dir, fusion, options, &Value::Null)
}

/// [`write_outputs`] with extra figures merged into `summary.json`.
///
/// # Errors
/// [`OutputError`] naming the file.
pub fn write_outputs_with(
    dir: &Path,
    fusion: &Fusion,
    options: &OutputOptions,
    extra: &Value,
) -> Result<Written, OutputError> {
    std::fs::create_dir_all(dir).map_err(|cause| OutputError::Dir {
        path: dir.to_path_buf(),
        cause,
    })?;
    let mut files = Vec::new();
    let centroids = fusion.map.centroids();
    let (fused, sor) = if options.sor {
        global_sor(&centroids)
    } else {
        (centroids.clone(), Value::Null)
    };
    write_cloud(&dir.join("fused.ply"), &fused, &mut files)?;
    if options.stations {
        for (step, map) in &fusion.stations {
            let path = dir.join(format!("station_{step:03}.ply"));
            write_cloud(&path, &station_cloud(map, options.sor), &mut files)?;
        }
    }
    let ids = &fusion.fused_ids;
    write_text(
        &dir.join("fused_frames.txt"),
        |out| {
            for id in ids {
                writeln!(out, "{id}")?;
            }
            Ok(())
        },
        &mut files,
    )?;
    let written = Written {
        voxels: centroids.len(),
        fused_points: fused.len(),
        sor,
        files,
    };
    let mut summary = fusion.summary();
    if let Some(o) = summary.as_object_mut() {
        o.insert("output".into(), written.json());
        if let Some(extra) = extra.as_object() {
            for (k, v) in extra {
                o.insert(k.clone(), v.clone());
            }
        }
    }
    let mut written = written;
    let text = summary.to_string();
    write_text(
        &dir.join("summary.json"),
        |out| writeln!(out, "{text}"),
        &mut written.files,
    )?;
    Ok(written)
}

/// Reads a `fused_frames.txt` (one decimal frame id a line; blank lines
/// ignored), sorted and deduplicated.
///
/// # Errors
/// [`FrameIdsError`] naming the file and line.
pub fn read_frame_ids(path: &Path) -> Result<Vec<u64>, FrameIdsError> {
    let text = std::fs::read_to_string(path).map_err(|cause| FrameIdsError::Io {
        path: path.to_path_buf(),
        cause,
    })?;
    let mut ids = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let t = line.trim();
        if t.is_empty() {
            continue;
        }
        ids.push(t.parse::<u64>().map_err(|_| FrameIdsError::Parse {
            path: path.to_path_buf(),
            line: i + 1,
            text: t.chars().take(40).collect(),
        })?);
    }
    ids.sort_unstable();
    ids.dedup();
    Ok(ids)
}
