//! `processing register-multi VIEW... --out DIR`: brings overlapping views
//! into the frame of the first (pairwise RMFD/FPFH + ICP edges, a pose
//! graph, ICP refinement), and writes each view's pose and the merged
//! cloud.
//!
//! DIR receives `poses.json` (every view's file, status and 4×4
//! `reference_from_view`, every edge), one `NN_<stem>.txt` transform per
//! placed view (4 lines of 4 numbers, the view into the reference frame),
//! and `merged.ply`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use serde_json::json;

use mobiscan_algorithms::cloud::PointCloud;
use mobiscan_algorithms::io::{self, ReadOptions, WriteOptions};
use mobiscan_algorithms::register::icp::IcpMode;
use mobiscan_algorithms::register::multi::{
    MultiConfig, MultiError, MultiResult, merge, register_multi,
};
use mobiscan_algorithms::register::transform::{self, Rigid};
use mobiscan_algorithms::register::{Method, RegisterConfig};

use crate::register::write_transform;

#[derive(Args, Debug)]
pub(crate) struct RegisterMultiArgs {
    /// The views (at least two; the first is the reference frame).
    #[arg(required = true, num_args = 2..)]
    views: Vec<PathBuf>,
    /// Output folder (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Coarse method.
    #[arg(long, default_value = "rmfd", value_parser = ["rmfd", "rmfd-paper", "fpfh"])]
    method: String,
    /// Fine stage metric.
    #[arg(long, default_value = "plane", value_parser = ["point", "plane"])]
    icp: String,
    /// Pairs overlapping less than this share give no edge.
    #[arg(long, default_value_t = 0.15)]
    min_edge_fitness: f64,
    /// The views are already in one frame (e.g. the per-station clouds of a
    /// tracked mission): no coarse stage, every view starts at the
    /// identity, and each result is that view's correction, a check of the
    /// tracking between stations (`corrections` in the report).
    #[arg(long)]
    in_place: bool,
    /// Downsample the merged cloud to this voxel (default: keep every point).
    #[arg(long)]
    merged_voxel: Option<f64>,
    /// Print one JSON object with the result on stdout.
    #[arg(long)]
    json: bool,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
}

/// One transform file per registered view (`NN_STEM.txt` in `--out`);
/// `None` for a view no overlap placed.
fn write_transforms(
    args: &RegisterMultiArgs,
    world_from_view: &[Option<Rigid>],
) -> Result<Vec<Option<PathBuf>>> {
    let mut files = Vec::new();
    for (k, (path, pose)) in args.views.iter().zip(world_from_view).enumerate() {
        let Some(pose) = pose else {
            files.push(None);
            continue;
        };
        let stem = path
            .file_stem()
            .map_or_else(|| format!("view{k}"), |s| s.to_string_lossy().into_owned());
        let file = args.out.join(format!("{k:02}_{stem}.txt"));
        write_transform(&file, pose)?;
        files.push(Some(file));
    }
    Ok(files)
}

/// All placed views in the reference's frame, downsampled to
/// `merged_voxel` when given.
fn merged_cloud(
    views: &[PointCloud],
    result: &MultiResult,
    merged_voxel: Option<f64>,
) -> Result<PointCloud> {
    let merged = merge(views, &result.world_from_view, result.reference);
    Ok(match merged_voxel {
        Some(v) => {
            let points = mobiscan_algorithms::geometry::voxel::downsample(merged.positions(), v)
                .context("cannot downsample the merged cloud")?;
            let mut out = PointCloud::with_origin(merged.origin());
            for p in points {
                out.push_local(p);
            }
            out
        }
        None => merged,
    })
}

/// How far registration moved each view from where it came in: for
/// tracked views, the tracking's station-to-station disagreement. The
/// displacement is taken at the view's centroid, so a small turn of a view
/// far from the origin does not read as a large shift.
fn corrections(world_from_view: &[Option<Rigid>], views: &[PointCloud]) -> Vec<serde_json::Value> {
    world_from_view
        .iter()
        .zip(views)
        .map(|(pose, view)| match pose {
            Some(p) => {
                let c = nalgebra::Point3::from(mobiscan_algorithms::register::eval::centroid(view));
                json!({
                    "rotation_deg": transform::rotation_error_deg(p, &Rigid::identity()),
                    "translation_mm_at_centroid": (p * c - c).norm() * 1e3,
                })
            }
            None => serde_json::Value::Null,
        })
        .collect()
}

pub(crate) fn run(args: &RegisterMultiArgs) -> Result<()> {
    if let Some(threads) = args.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build_global()
            .context("cannot set up worker threads")?;
    }
    if let Some(v) = args.merged_voxel
        && !(v > 0.0 && v.is_finite())
    {
        bail!("--merged-voxel {v} is not a positive number");
    }
    let started = Instant::now();
    let views: Vec<_> = args
        .views
        .iter()
        .map(|p| io::read_cloud(p, &ReadOptions::default()).map(|l| l.cloud))
        .collect::<Result<_, _>>()?;
    let read_seconds = started.elapsed().as_secs_f64();
    let method: Method = args.method.parse().map_err(anyhow::Error::msg)?;
    let config = MultiConfig {
        pair: RegisterConfig {
            method,
            fine: Some(if args.icp == "point" {
                IcpMode::Point
            } else {
                IcpMode::Plane
            }),
            ..RegisterConfig::default()
        },
        min_edge_fitness: args.min_edge_fitness,
        in_place: args.in_place,
        ..MultiConfig::default()
    };
    let result = register_multi(&views, &config).map_err(|e| match e {
        MultiError::View { view, source } => anyhow::Error::new(source).context(
            args.views
                .get(view)
                .map_or_else(String::new, |p| p.display().to_string()),
        ),
        other => anyhow::Error::new(other),
    })?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("{}: cannot create the output folder", args.out.display()))?;
    let write_started = Instant::now();
    let files = write_transforms(args, &result.world_from_view)?;
    let merged = merged_cloud(&views, &result, args.merged_voxel)?;
    let merged_path = args.out.join("merged.ply");
    io::write_cloud(&merged_path, &merged, &WriteOptions::default())?;
    let placed = result
        .world_from_view
        .iter()
        .filter(|p| p.is_some())
        .count();
    let corrections = corrections(&result.world_from_view, &views);
    let worst = |key: &str| {
        corrections
            .iter()
            .filter_map(|c| c[key].as_f64())
            .fold(0.0, f64::max)
    };
    let (worst_rotation_deg, worst_translation_mm) =
        (worst("rotation_deg"), worst("translation_mm_at_centroid"));
    let report = json!({
        "in_place": args.in_place,
        "corrections": corrections,
        "max_correction": { "rotation_deg": worst_rotation_deg, "translation_mm_at_centroid": worst_translation_mm },
        "reference": args.views.get(result.reference),
        "views": args.views.iter().zip(&result.world_from_view).zip(&files).map(|((path, pose), file)| json!({
            "file": path,
            "registered": pose.is_some(),
            "transform": pose.map(|p| transform::to_matrix(&p)),
            "transform_file": file,
        })).collect::<Vec<_>>(),
        "edges": result.edges,
        "voxel": result.voxel,
        "merged": { "file": merged_path, "points": merged.len() },
        "seconds": {
            "read": read_seconds,
            "prepare": result.seconds.prepare,
            "pairs": result.seconds.pairs,
            "optimise": result.seconds.optimise,
            "refine": result.seconds.refine,
            "register": result.seconds.total,
            "write": write_started.elapsed().as_secs_f64(),
        },
        "threads": rayon::current_num_threads(),
    });
    let report_path = args.out.join("poses.json");
    let text = serde_json::to_string_pretty(&report).context("cannot encode the report")?;
    io::write_atomically(&report_path, |out| {
        use std::io::Write;
        out.write_all(text.as_bytes())?;
        Ok(())
    })
    .with_context(|| format!("{}: cannot write", report_path.display()))?;
    if args.json {
        println!("{report}");
    } else {
        let used = result.edges.iter().filter(|e| e.used).count();
        if args.in_place {
            eprintln!(
                "largest correction of a view: {worst_rotation_deg:.4}° / {worst_translation_mm:.3} mm at its centroid"
            );
        }
        eprintln!(
            "{placed} of {} views registered into {}'s frame ({used} edges); wrote {} and {}; {:.2} s",
            views.len(),
            args.views[result.reference].display(),
            merged_path.display(),
            report_path.display(),
            result.seconds.total
        );
    }
    if placed < views.len() {
        let missing: Vec<String> = args
            .views
            .iter()
            .zip(&result.world_from_view)
            .filter(|(_, p)| p.is_none())
            .map(|(f, _)| f.display().to_string())
            .collect();
        eprintln!(
            "error: no overlap connects {} to the reference; they are not in the result",
            missing.join(", ")
        );
        std::process::exit(2);
    }
    Ok(())
}
