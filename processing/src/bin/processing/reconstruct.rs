//! `processing reconstruct CLOUD --out MESH.(ply|stl)`: a triangle mesh of
//! the measured surface (TSDF fusion on a sparse voxel hash, marching
//! tetrahedra).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use serde_json::json;

use mobiscan_algorithms::io::{Encoding, ReadOptions, read_cloud};
use mobiscan_algorithms::mesh::{write_ply_mesh, write_stl};
use mobiscan_algorithms::reconstruct::{ReconstructConfig, Viewpoints, reconstruct};

#[derive(Args, Debug)]
pub(crate) struct ReconstructArgs {
    /// Fused cloud (.ply, .pcd, .xyz, .xyzn); its normals are used when it has them.
    cloud: PathBuf,
    /// Output mesh: .ply (vertices and faces) or .stl (binary).
    #[arg(long)]
    out: PathBuf,
    /// Voxel size, in the cloud's units (default: twice the surface spacing).
    #[arg(long, allow_negative_numbers = true)]
    voxel: Option<f64>,
    /// Truncation distance, in voxels.
    #[arg(long, default_value_t = 3.0, allow_negative_numbers = true)]
    truncation: f64,
    /// Every point was seen from this scanner position (x,y,z in the cloud's
    /// frame): fuse along the rays instead of along normals.
    #[arg(
        long,
        value_delimiter = ',',
        num_args = 3,
        allow_negative_numbers = true
    )]
    viewpoint: Option<Vec<f64>>,
    /// Minimum weight of every corner of a meshed cube.
    #[arg(long, default_value_t = 1.0)]
    min_weight: f32,
    /// Drop connected pieces with fewer than this share of the triangles.
    #[arg(long, default_value_t = 0.01)]
    min_component_share: f64,
    /// Write PLY as text instead of binary.
    #[arg(long)]
    ascii: bool,
    /// Print one JSON object with the figures on stdout.
    #[arg(long)]
    json: bool,
}

pub(crate) fn run(args: &ReconstructArgs) -> Result<()> {
    let started = Instant::now();
    let extension = args
        .out
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let is_ply = match extension.as_deref() {
        Some("ply") => true,
        Some("stl") => false,
        _ => bail!(
            "{}: the output must end in .ply or .stl",
            args.out.display()
        ),
    };
    let loaded = read_cloud(&args.cloud, &ReadOptions::default())?;
    let config = ReconstructConfig {
        voxel: args.voxel,
        truncation_voxels: args.truncation,
        min_weight: args.min_weight,
        min_component_share: args.min_component_share,
        ..ReconstructConfig::default()
    };
    let runs = args
        .viewpoint
        .as_ref()
        .map(|v| vec![(loaded.cloud.len(), [v[0], v[1], v[2]])]);
    let viewpoints = runs.as_deref().map_or(Viewpoints::None, Viewpoints::Runs);
    let result = reconstruct(&loaded.cloud, viewpoints, &config)
        .with_context(|| format!("cannot reconstruct {}", args.cloud.display()))?;
    let written = if is_ply {
        let encoding = if args.ascii {
            Encoding::Ascii
        } else {
            Encoding::Binary
        };
        write_ply_mesh(&args.out, &result.mesh, encoding)
    } else {
        write_stl(&args.out, &result.mesh)
    };
    written.with_context(|| format!("cannot write {}", args.out.display()))?;
    let s = &result.stats;
    if args.json {
        println!(
            "{}",
            json!({
                "input": args.cloud.display().to_string(),
                "output": args.out.display().to_string(),
                "parameters": {
                    "voxel": s.voxel,
                    "truncation": s.truncation,
                    "truncation_voxels": args.truncation,
                    "footprint": s.footprint,
                    "min_weight": args.min_weight,
                    "min_component_share": args.min_component_share,
                },
                "stats": s,
                "seconds_total": started.elapsed().as_secs_f64(),
            })
        );
    }
    eprintln!(
        "{}: {} triangles, {} vertices, area {:.6}, {} piece(s) ({} fragments dropped), {} boundary edges; voxel {:.6}, {} blocks ({:.1} MB); {:.1} s",
        args.out.display(),
        s.triangles,
        s.vertices,
        s.area,
        s.components,
        s.components_dropped,
        s.boundary_edges,
        s.voxel,
        s.blocks,
        s.volume_bytes as f64 / 1e6,
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
