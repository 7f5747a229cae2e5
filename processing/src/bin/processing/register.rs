//! `processing register SOURCE TARGET`: coarse (RMFD or FPFH + RANSAC)
//! then fine (ICP) registration; the transform maps SOURCE into TARGET's
//! frame.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use serde_json::json;

use mobiscan_algorithms::cloud::PointCloud;
use mobiscan_algorithms::io::{self, ReadOptions, WriteOptions};
use mobiscan_algorithms::register::icp::IcpMode;
use mobiscan_algorithms::register::transform::{self, Rigid};
use mobiscan_algorithms::register::{
    self as reg, Keypoints, Method, RegisterConfig, RegisterError, Registration, Status,
};

#[derive(Args, Debug)]
pub(crate) struct RegisterArgs {
    /// The cloud to move (.ply, .pcd, .xyz, .xyzn).
    source: PathBuf,
    /// The cloud to move it onto.
    target: PathBuf,
    /// Coarse method.
    #[arg(long, default_value = "rmfd", value_parser = ["rmfd", "rmfd-paper", "fpfh"])]
    method: String,
    /// Fine stage.
    #[arg(long, default_value = "plane", value_parser = ["point", "plane", "none"])]
    icp: String,
    /// A starting transform (4 lines of 4 numbers, SOURCE into TARGET); skips the coarse stage.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Write the transform here (4 lines of 4 numbers).
    #[arg(long)]
    transform_out: Option<PathBuf>,
    /// Write SOURCE moved into TARGET's frame here.
    #[arg(long)]
    aligned_out: Option<PathBuf>,
    /// Print one JSON object with the result on stdout.
    #[arg(long)]
    json: bool,
    /// Where descriptors are computed (default: iss for rmfd-paper, all otherwise).
    #[arg(long, value_parser = ["iss", "all"])]
    keypoints: Option<String>,
    /// Coarse voxel size (default: chosen for about --coarse-points points).
    #[arg(long)]
    voxel: Option<f64>,
    /// Points per cloud after coarse downsampling.
    #[arg(long, default_value_t = 4000)]
    coarse_points: usize,
    /// Where SOURCE was scanned from, "x,y,z" in its frame (orients normals).
    #[arg(long, value_parser = parse_point)]
    source_viewpoint: Option<[f64; 3]>,
    /// Where TARGET was scanned from, "x,y,z" in its frame.
    #[arg(long, value_parser = parse_point)]
    target_viewpoint: Option<[f64; 3]>,
    /// Results with less overlap than this share fail.
    #[arg(long, default_value_t = 0.1)]
    min_fitness: f64,
    /// RANSAC seed.
    #[arg(long, default_value_t = 0x5eed)]
    seed: u64,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
}

fn parse_point(text: &str) -> Result<[f64; 3], String> {
    let values: Vec<f64> = text
        .split(',')
        .map(|v| {
            v.trim()
                .parse::<f64>()
                .map_err(|_| format!("{v:?} is not a number"))
        })
        .collect::<Result<_, _>>()?;
    match values.as_slice() {
        [x, y, z] if values.iter().all(|v| v.is_finite()) => Ok([*x, *y, *z]),
        _ => Err(format!(
            "expected three finite numbers \"x,y,z\", got {text:?}"
        )),
    }
}

/// Names the file a pipeline error is about.
pub(crate) fn locate(error: RegisterError, source: &Path, target: &Path) -> anyhow::Error {
    let file = match &error {
        RegisterError::Empty(w)
        | RegisterError::Collinear(w)
        | RegisterError::TooFewPoints { which: w, .. }
        | RegisterError::NonFinite { which: w, .. } => {
            Some(if *w == "source" { source } else { target })
        }
        _ => None,
    };
    match file {
        Some(f) => anyhow::Error::new(error).context(f.display().to_string()),
        None => anyhow::Error::new(error).context(format!(
            "{} -> {}",
            source.display(),
            target.display()
        )),
    }
}

pub(crate) fn run(args: &RegisterArgs) -> Result<()> {
    if let Some(threads) = args.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build_global()
            .context("cannot set up worker threads")?;
    }
    for out in [&args.aligned_out].into_iter().flatten() {
        if io::CloudFormat::from_path(out).is_none() {
            bail!(
                "{}: unknown output format (expected .ply, .pcd, .xyz or .xyzn)",
                out.display()
            );
        }
    }
    // Read the starting transform first: a malformed file should fail
    // before minutes of work.
    let initial = args.init.as_ref().map(transform::read_matrix).transpose()?;
    let started = Instant::now();
    let (source, target) = rayon::join(
        || io::read_cloud(&args.source, &ReadOptions::default()),
        || io::read_cloud(&args.target, &ReadOptions::default()),
    );
    let (source, target) = (source?, target?);
    let read_seconds = started.elapsed().as_secs_f64();
    let method: Method = args.method.parse().map_err(anyhow::Error::msg)?;
    let config = RegisterConfig {
        method,
        keypoints: args.keypoints.as_deref().map(|k| {
            if k == "iss" {
                Keypoints::Iss
            } else {
                Keypoints::All
            }
        }),
        fine: match args.icp.as_str() {
            "point" => Some(IcpMode::Point),
            "none" => None,
            _ => Some(IcpMode::Plane),
        },
        initial,
        coarse_points: args.coarse_points,
        voxel: args.voxel,
        min_fitness: args.min_fitness,
        source_viewpoint: args.source_viewpoint,
        target_viewpoint: args.target_viewpoint,
        seed: args.seed,
        ..RegisterConfig::default()
    };
    let result = reg::register(&source.cloud, &target.cloud, &config)
        .map_err(|e| locate(e, &args.source, &args.target))?;
    let write_started = Instant::now();
    let ok = result.status != Status::Failed;
    if ok {
        if let Some(path) = &args.transform_out {
            write_transform(path, &result.target_from_source)?;
        }
        if let Some(path) = &args.aligned_out {
            let aligned = aligned(
                &source.cloud,
                &result.target_from_source,
                target.cloud.origin(),
            );
            io::write_cloud(path, &aligned, &WriteOptions::default())?;
        }
    }
    let write_seconds = write_started.elapsed().as_secs_f64();
    let summary = summary(
        args,
        &result,
        [source.cloud.len(), target.cloud.len()],
        [source.dropped_non_finite, target.dropped_non_finite],
        read_seconds,
        write_seconds,
    );
    if args.json {
        println!("{summary}");
    } else {
        print_human(args, &result);
    }
    match result.status {
        Status::Failed => {
            // A failed registration is not a transform: say so, exit non-zero.
            eprintln!(
                "error: {} -> {}: registration failed: {}",
                args.source.display(),
                args.target.display(),
                result.failure.as_deref().unwrap_or("no reason given")
            );
            std::process::exit(2);
        }
        Status::Degenerate | Status::Ok => Ok(()),
    }
}

/// SOURCE's points moved into TARGET's frame, relative to TARGET's origin.
pub(crate) fn aligned(cloud: &PointCloud, t: &Rigid, origin: [f64; 3]) -> PointCloud {
    let mut out = PointCloud::with_origin(origin);
    out.reserve(cloud.len());
    for i in 0..cloud.len() {
        let p = transform::apply(t, cloud.point_in_frame(i));
        #[allow(clippy::cast_possible_truncation)]
        out.push_local([0, 1, 2].map(|a| (p[a] - origin[a]) as f32));
    }
    out
}

pub(crate) fn write_transform(path: &Path, t: &Rigid) -> Result<()> {
    use std::io::Write;
    let text = transform::format_matrix(t);
    io::write_atomically(path, |out| {
        out.write_all(text.as_bytes())?;
        Ok(())
    })
    .with_context(|| format!("{}: cannot write the transform", path.display()))
}

fn summary(
    args: &RegisterArgs,
    r: &Registration,
    points: [usize; 2],
    dropped: [u64; 2],
    read_seconds: f64,
    write_seconds: f64,
) -> serde_json::Value {
    let weak = r.degeneracy.as_ref().map(|d| &d.weak);
    json!({
        "source": args.source,
        "target": args.target,
        "method": args.method,
        "icp": args.icp,
        "status": r.status,
        "failure": r.failure,
        "transform": transform::to_matrix(&r.target_from_source),
        "fitness": r.fitness,
        "inlier_rmse": r.inlier_rmse,
        "iterations": r.iterations,
        "converged": r.converged,
        "degenerate": r.degeneracy.as_ref().is_some_and(|d| d.degenerate),
        "weak_directions": weak,
        "degeneracy": r.degeneracy,
        "coarse": r.coarse,
        "parameters": r.parameters,
        "points": { "source": points[0], "target": points[1] },
        "non_finite_dropped": { "source": dropped[0], "target": dropped[1] },
        "seconds": {
            "read": read_seconds,
            "preprocess": r.seconds.preprocess,
            "keypoints": r.seconds.keypoints,
            "descriptors": r.seconds.descriptors,
            "matching": r.seconds.matching,
            "ransac": r.seconds.ransac,
            "icp": r.seconds.icp,
            "register": r.seconds.total,
            "write": write_seconds,
        },
        "threads": rayon::current_num_threads(),
    })
}

fn print_human(args: &RegisterArgs, r: &Registration) {
    let m = transform::to_matrix(&r.target_from_source);
    let status = match r.status {
        Status::Ok => "registered",
        Status::Degenerate => "registered, DEGENERATE",
        Status::Failed => "FAILED",
    };
    eprintln!(
        "{} -> {}: {status}; fitness {:.3}, inlier RMSE {:.3e}, {} ICP iterations{}; {:.3} s",
        args.source.display(),
        args.target.display(),
        r.fitness,
        r.inlier_rmse,
        r.iterations,
        if r.converged { "" } else { " (not converged)" },
        r.seconds.total
    );
    if let Some(d) = &r.degeneracy
        && d.degenerate
    {
        for w in &d.weak {
            eprintln!(
                "  weak direction ({:?}, eigenvalue ratio {:.2e}): translation {:?}, rotation axis {:?} through {:?}; the transform along it is not determined by the data",
                w.kind, w.relative_eigenvalue, w.translation, w.rotation_axis, w.axis_point
            );
        }
    }
    if r.status != Status::Failed {
        for row in m {
            eprintln!(
                "  {:>14.8} {:>14.8} {:>14.8} {:>14.8}",
                row[0], row[1], row[2], row[3]
            );
        }
    }
}
