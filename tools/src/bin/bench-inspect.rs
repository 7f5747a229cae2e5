//! `bench-inspect`: time per million points of the signed cloud-to-mesh
//! distance (and of the whole inspection) on this machine, side by side with
//! Open3D on the same data.
//!
//! ```text
//! bench-inspect [--sizes 1000000] [--repeats 3] [--skip-inspect] [--skip-real] [--json]
//! ```
//!
//! Data: seeded synthetic scans of the built-in turbine blade and of the
//! fandisk CAD model from the shared data (scaled to a 1 m diagonal), written
//! once as binary PLY (`f32`) beside a binary STL of the design; every tool
//! reads those same files. Ours: [`SignedDistance`] (parry3d BVH, exact
//! closest point, pseudo-normal sign), in input order and in Morton order
//! (queries sorted along a space-filling curve, so that consecutive queries
//! walk the same BVH nodes; timed on the points shuffled, since a scan comes
//! in an order that is already local), and the whole [`inspect`] (global best fit,
//! distances, coverage, sections; no report files). Open3D
//! (`tools/peers/open3d_distance.py`): `RaycastingScene.compute_signed_distance`
//! and `compute_distance`, and `compute_point_cloud_distance` to as many
//! points sampled on the mesh. Times are each tool's own timer around the
//! call, best of the repeats, on all cores for both. Agreement: the largest
//! difference of the signed distances, and the share of points (farther than
//! 1 µm from the surface) whose signs agree.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Parser;
use rayon::prelude::*;
use serde_json::{Value, json};

use mobiscan_algorithms::cloud::PointCloud;
use mobiscan_algorithms::inspect::distance::SignedDistance;
use mobiscan_algorithms::inspect::{InspectConfig, inspect};
use mobiscan_algorithms::io::{ReadOptions, WriteOptions, read_cloud, write_cloud};
use mobiscan_algorithms::mesh::shapes::{BladeSpec, turbine_blade};
use mobiscan_algorithms::mesh::{TriangleMesh, write_stl};
use mobiscan_algorithms::spatial::morton::MortonFrame;
use mobiscan_algorithms::synth::{ScanConfig, scan_mesh};
use mobiscan_shared::data::DataDir;

#[derive(Parser, Debug)]
#[command(about = "Signed cloud-to-mesh distance benchmark: mobiscan vs Open3D")]
struct Args {
    /// Synthetic cloud sizes (points).
    #[arg(long, value_delimiter = ',', default_value = "1000000")]
    sizes: Vec<usize>,
    /// Timed repeats per measurement (best is reported).
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// Skip the whole-inspection timing.
    #[arg(long)]
    skip_inspect: bool,
    /// Skip the CAD model from the shared data.
    #[arg(long)]
    skip_real: bool,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Where generated clouds and meshes are cached.
    #[arg(long, default_value = "target/bench-data")]
    cache: PathBuf,
}

struct Dataset {
    name: String,
    cloud: PathBuf,
    mesh: PathBuf,
}

fn main() -> Result<()> {
    let args = Args::parse();
    std::fs::create_dir_all(&args.cache)
        .with_context(|| format!("cannot create {}", args.cache.display()))?;
    let have_open3d = Command::new("python3")
        .args(["-c", "import open3d"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !have_open3d {
        eprintln!("SKIP Open3D: not installed (pip install open3d-cpu)");
    }
    let mut parts: Vec<(String, TriangleMesh)> =
        vec![("blade".into(), turbine_blade(&BladeSpec::default()))];
    if !args.skip_real {
        let path = DataDir::locate()
            .root()
            .join("cad_models")
            .join("jigsaw_fandisk.stl");
        if path.exists() {
            let mut mesh = TriangleMesh::read(&path)?;
            let (lo, hi) = mesh.bounds();
            let diag = (0..3).map(|k| (hi[k] - lo[k]).powi(2)).sum::<f64>().sqrt();
            mesh.map_vertices(|v| v.map(|c| c / diag));
            parts.push(("fandisk".into(), mesh));
        } else {
            eprintln!("SKIP fandisk: {} not found", path.display());
        }
    }
    let mut datasets = Vec::new();
    for (part, mesh) in &parts {
        let mesh_path = args.cache.join(format!("{part}.stl"));
        if !mesh_path.exists() {
            write_stl(&mesh_path, mesh)?;
        }
        for &size in &args.sizes {
            let cloud_path = args.cache.join(format!("{part}_inspect_{size}.ply"));
            if !cloud_path.exists() {
                eprintln!("generating {} ...", cloud_path.display());
                let scan = scan_mesh(
                    mesh,
                    &ScanConfig {
                        target_points: size,
                        isolated_rate: 0.0,
                        dust_rate: 0.0,
                        ..ScanConfig::default()
                    },
                    7,
                )?;
                write_cloud(
                    &cloud_path,
                    &PointCloud::from_positions(scan.points),
                    &WriteOptions::default(),
                )?;
            }
            datasets.push(Dataset {
                name: format!("{part} {}", human(size)),
                cloud: cloud_path,
                mesh: mesh_path.clone(),
            });
        }
    }
    let mut rows = Vec::new();
    for d in &datasets {
        let row = bench(d, &args, have_open3d)?;
        eprintln!("  {row}");
        rows.push(row);
    }
    if args.json {
        println!(
            "{}",
            json!({ "threads": rayon::current_num_threads(), "rows": rows })
        );
    } else {
        print_table(&rows);
    }
    Ok(())
}

fn best_of<T>(repeats: usize, mut run: impl FnMut() -> Result<T>) -> Result<(f64, T)> {
    let mut best: Option<(f64, T)> = None;
    for _ in 0..repeats.max(1) {
        let started = Instant::now();
        let out = run()?;
        let seconds = started.elapsed().as_secs_f64();
        if best.as_ref().is_none_or(|(b, _)| seconds < *b) {
            best = Some((seconds, out));
        }
    }
    best.context("no runs")
}

/// Signed distances with the queries sorted along a Morton curve.
fn query_morton(sdf: &SignedDistance, points: &[[f64; 3]]) -> Vec<f64> {
    let Some(frame) = MortonFrame::fit(points) else {
        return Vec::new();
    };
    let mut order: Vec<(u64, u32)> = points
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            #[allow(clippy::cast_possible_truncation)]
            let index = i as u32;
            (frame.key(p), index)
        })
        .collect();
    order.par_sort_unstable();
    let sorted: Vec<[f64; 3]> = order.iter().map(|&(_, i)| points[i as usize]).collect();
    let samples = sdf.query_all(&sorted);
    let mut out = vec![0.0; points.len()];
    for (&(_, i), s) in order.iter().zip(&samples) {
        out[i as usize] = s.distance;
    }
    out
}

fn bench(d: &Dataset, args: &Args, have_open3d: bool) -> Result<Value> {
    let cloud = read_cloud(&d.cloud, &ReadOptions::default())?.cloud;
    let mesh = TriangleMesh::read(&d.mesh)?;
    let n = cloud.len();
    eprintln!(
        "{}: {n} points, {} triangles",
        d.name,
        mesh.triangles().len()
    );
    #[allow(clippy::cast_precision_loss)]
    let millions = n as f64 / 1e6;
    let points: Vec<[f64; 3]> = (0..n).map(|i| cloud.point_in_frame(i)).collect();
    let (build, sdf) = best_of(args.repeats, || Ok(SignedDistance::new(&mesh)?))?;
    let (signed, ours) = best_of(args.repeats, || {
        Ok(sdf
            .query_all(&points)
            .iter()
            .map(|s| s.distance)
            .collect::<Vec<f64>>())
    })?;
    // A fused cloud need not come in scan order (a voxel hash, a merge of
    // stations): the same points shuffled, then sorted back along a curve.
    let mut shuffled = points.clone();
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    for i in (1..shuffled.len()).rev() {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        #[allow(clippy::cast_possible_truncation)]
        let j = (state % (i as u64 + 1)) as usize;
        shuffled.swap(i, j);
    }
    let (signed_shuffled, _) = best_of(args.repeats, || Ok(sdf.query_all(&shuffled).len()))?;
    let (morton, _) = best_of(args.repeats, || Ok(query_morton(&sdf, &shuffled)))?;
    let ours_morton = query_morton(&sdf, &points);
    if ours_morton != ours {
        bail!(
            "{}: Morton-ordered distances differ from the plain ones",
            d.name
        );
    }
    let inspect_row = if args.skip_inspect {
        Value::Null
    } else {
        let (seconds, inspection) = best_of(1, || {
            Ok(inspect(
                &cloud,
                &mesh,
                &InspectConfig::with_tolerance_mm(1.0),
            )?)
        })?;
        json!({
            "seconds": seconds,
            "per_million": seconds / millions,
            "stages": inspection.report.seconds,
        })
    };
    let peer = if have_open3d {
        run_open3d(d, &args.cache, args.repeats, &ours)?
    } else {
        Value::Null
    };
    Ok(json!({
        "dataset": d.name,
        "points": n,
        "triangles": mesh.triangles().len(),
        "ours": {
            "build_seconds": build,
            "signed_seconds": signed,
            "signed_per_million": signed / millions,
            "shuffled_seconds": signed_shuffled,
            "shuffled_per_million": signed_shuffled / millions,
            "morton_seconds": morton,
            "morton_per_million": morton / millions,
            "inspect": inspect_row,
        },
        "open3d": peer,
    }))
}

fn run_open3d(d: &Dataset, cache: &Path, repeats: usize, ours: &[f64]) -> Result<Value> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("peers")
        .join("open3d_distance.py");
    let out = cache.join("open3d_signed.f32");
    let output = Command::new("python3")
        .arg(&script)
        .arg(&d.cloud)
        .arg(&d.mesh)
        .arg(&out)
        .arg(repeats.to_string())
        .output()
        .with_context(|| format!("cannot run {}", script.display()))?;
    if !output.status.success() {
        bail!(
            "{} failed: {}",
            script.display(),
            String::from_utf8_lossy(&output.stderr)
        );
    }
    let mut value: Value = serde_json::from_slice(&output.stdout)
        .with_context(|| format!("{} printed no JSON", script.display()))?;
    let bytes = std::fs::read(&out).with_context(|| format!("cannot read {}", out.display()))?;
    let theirs: Vec<f64> = bytes
        .chunks_exact(4)
        .map(|c| f64::from(f32::from_le_bytes([c[0], c[1], c[2], c[3]])))
        .collect();
    if theirs.len() != ours.len() {
        bail!(
            "Open3D returned {} distances for {} points",
            theirs.len(),
            ours.len()
        );
    }
    let (worst, max_diff) = ours
        .iter()
        .zip(&theirs)
        .map(|(a, b)| (a.abs() - b.abs()).abs())
        .enumerate()
        .fold(
            (0, 0.0),
            |best, (i, d)| if d > best.1 { (i, d) } else { best },
        );
    let (mut compared, mut agree) = (0usize, 0usize);
    for (a, b) in ours.iter().zip(&theirs) {
        if a.abs() > 1e-6 {
            compared += 1;
            if (*a > 0.0) == (*b > 0.0) {
                agree += 1;
            }
        }
    }
    #[allow(clippy::cast_precision_loss)]
    let millions = ours.len() as f64 / 1e6;
    if let Some(object) = value.as_object_mut() {
        for key in ["signed", "unsigned", "cloud_to_cloud"] {
            let seconds = object
                .get(&format!("{key}_seconds"))
                .and_then(Value::as_f64)
                .unwrap_or(f64::NAN);
            object.insert(format!("{key}_per_million"), (seconds / millions).into());
        }
        object.insert("max_abs_difference".into(), max_diff.into());
        object.insert(
            "max_difference_at".into(),
            json!({ "index": worst, "ours": ours[worst], "open3d": theirs[worst] }),
        );
        #[allow(clippy::cast_precision_loss)]
        object.insert(
            "sign_agreement".into(),
            (agree as f64 / compared.max(1) as f64).into(),
        );
    }
    Ok(value)
}

fn human(n: usize) -> String {
    if n >= 1_000_000 && n.is_multiple_of(1_000_000) {
        format!("{}M", n / 1_000_000)
    } else {
        n.to_string()
    }
}

fn print_table(rows: &[Value]) {
    let f = |v: &Value, path: &[&str]| -> String {
        let mut at = v;
        for key in path {
            at = &at[*key];
        }
        at.as_f64()
            .map_or_else(|| "—".into(), |x| format!("{x:.3}"))
    };
    println!(
        "Seconds per million points ({} threads, best of the repeats; build = whole mesh, once).\n",
        rayon::current_num_threads()
    );
    println!(
        "| data | points | triangles | ours build s | ours signed, scan order | ours signed, shuffled | ours signed, shuffled then Morton-sorted | ours whole inspect | Open3D build s | Open3D signed | Open3D unsigned | Open3D cloud-to-cloud | max abs Δ | sign agreement |"
    );
    println!(
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"
    );
    for r in rows {
        let agreement = r["open3d"]["sign_agreement"]
            .as_f64()
            .map_or_else(|| "—".into(), |x| format!("{:.4} %", 100.0 * x));
        let diff = r["open3d"]["max_abs_difference"]
            .as_f64()
            .map_or_else(|| "—".into(), |x| format!("{x:.2e}"));
        println!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {diff} | {agreement} |",
            r["dataset"].as_str().unwrap_or("?"),
            r["points"],
            r["triangles"],
            f(r, &["ours", "build_seconds"]),
            f(r, &["ours", "signed_per_million"]),
            f(r, &["ours", "shuffled_per_million"]),
            f(r, &["ours", "morton_per_million"]),
            f(r, &["ours", "inspect", "per_million"]),
            f(r, &["open3d", "build_seconds"]),
            f(r, &["open3d", "signed_per_million"]),
            f(r, &["open3d", "unsigned_per_million"]),
            f(r, &["open3d", "cloud_to_cloud_per_million"]),
        );
    }
}
