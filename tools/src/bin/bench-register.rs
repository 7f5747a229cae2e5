//! `bench-register`: registration side by side with Open3D 0.20 and
//! small_gicp, in one run, on the same two cores.
//!
//! ```text
//! bench-register [--trials 10] [--pairs bun000:bun045,...] [--study-pairs 8]
//!                [--skip-peers] [--skip-study] [--json]
//! ```
//!
//! 1. **Global registration** (coarse + fine) of Stanford bunny pairs, each
//!    trial from a seeded random pose of the source: mobiscan `rmfd` and
//!    `fpfh` against Open3D's FPFH + RANSAC + point-to-plane ICP recipe with
//!    the same voxel, radii, RANSAC criteria and ICP clouds. Success: within
//!    0.5° and 1 mm of the published pose (distance at the source centroid).
//! 2. **ICP from the same initial guess** (the ground truth moved by a
//!    seeded 2° / 3 mm): mobiscan point-to-plane and point-to-point against
//!    small_gicp ICP, PLANE_ICP and GICP and Open3D point-to-plane, all on
//!    the same fine source and target points, the same correspondence
//!    distance, iteration limit and convergence thresholds. The ICP column
//!    is the iterations alone (normals, covariances and trees are built
//!    beforehand and reported separately).
//! 3. **Low-feature study**: recall of `rmfd`, `rmfd-paper` and `fpfh` on a
//!    4 m barrel section and the blade scaled to 5 m, 30–60 % overlap.
//!
//! A peer that is not installed is skipped with a visible message. Times
//! are medians over trials; the machine is shared, so they are indicative.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Parser;
use serde_json::{Value, json};

use mobiscan_algorithms::cloud::PointCloud;
use mobiscan_algorithms::geometry::normals::{self, NormalConfig};
use mobiscan_algorithms::geometry::search::PointIndex;
use mobiscan_algorithms::geometry::voxel;
use mobiscan_algorithms::io::{ReadOptions, WriteOptions, read_cloud, write_cloud};
use mobiscan_algorithms::mesh::TriangleMesh;
use mobiscan_algorithms::register::eval::{
    PoseError, StudyPart, about_center, centroid, parse_bun_conf, random_rigid, study_barrel,
    study_pair, transformed,
};
use mobiscan_algorithms::register::icp::{self, IcpConfig, IcpMode, IcpTarget, Neighbours};
use mobiscan_algorithms::register::transform::{
    Rigid, from_matrix, from_rotation_vector, to_matrix,
};
use mobiscan_algorithms::register::{Method, RegisterConfig, Status, register};
use mobiscan_shared::data::DataDir;

#[derive(Parser, Debug)]
#[command(about = "Registration benchmark beside Open3D and small_gicp")]
struct Args {
    /// Trials per pair.
    #[arg(long, default_value_t = 10)]
    trials: u64,
    /// Bunny pairs, "src:tgt" comma-separated.
    #[arg(
        long,
        default_value = "bun000:bun045,bun045:bun090,bun270:bun315,bun315:bun000"
    )]
    pairs: String,
    /// Pairs per part in the low-feature study.
    #[arg(long, default_value_t = 8)]
    study_pairs: usize,
    /// Do not run Open3D or small_gicp.
    #[arg(long)]
    skip_peers: bool,
    /// Do not run the low-feature study.
    #[arg(long)]
    skip_study: bool,
    /// Print one JSON object instead of tables.
    #[arg(long)]
    json: bool,
    /// Where trial clouds are written for the peers.
    #[arg(long, default_value = "target/bench-data/register")]
    cache: PathBuf,
}

const DEGREES: f64 = 0.5;
const METRES: f64 = 0.001;
/// Fine clouds as the pipeline makes them (its defaults), in spacings.
const FINE_SOURCE_VOXEL: f64 = 3.0;
const FINE_TARGET_VOXEL: f64 = 1.5;

/// One method's outcome on one trial.
#[derive(Debug, Clone, Default, serde::Serialize)]
struct Outcome {
    ok: bool,
    rotation_deg: f64,
    displacement: f64,
    /// Distance between the translation parts (frame-origin dependent).
    translation: f64,
    /// ICP iterations, where known.
    iterations: f64,
    preprocess: f64,
    coarse: f64,
    icp: f64,
    total: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.retain(|x| x.is_finite());
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Summary of a method over trials.
fn summarise(name: &str, outcomes: &[Outcome]) -> Value {
    let ok = outcomes.iter().filter(|o| o.ok).count();
    let col = |f: fn(&Outcome) -> f64| median(outcomes.iter().map(f).collect());
    let good = |f: fn(&Outcome) -> f64| median(outcomes.iter().filter(|o| o.ok).map(f).collect());
    json!({
        "method": name,
        "trials": outcomes.len(),
        "success": ok,
        "rotation_deg_median_ok": good(|o| o.rotation_deg),
        "displacement_mm_median_ok": good(|o| o.displacement * 1e3),
        "translation_mm_median_ok": good(|o| o.translation * 1e3),
        "translation_mm_max_ok": outcomes
            .iter()
            .filter(|o| o.ok)
            .map(|o| o.translation * 1e3)
            .fold(f64::NAN, f64::max),
        "preprocess_s": col(|o| o.preprocess),
        "coarse_s": col(|o| o.coarse),
        "icp_s": col(|o| o.icp),
        "coarse_plus_icp_s": col(|o| o.coarse + o.icp),
        "total_s": col(|o| o.total),
        "iterations": col(|o| o.iterations),
    })
}

struct Bunny {
    dir: PathBuf,
    poses: Vec<(String, Rigid)>,
}

impl Bunny {
    fn cloud(&self, name: &str) -> Result<PointCloud> {
        Ok(read_cloud(
            self.dir.join(format!("{name}.ply")),
            &ReadOptions::default(),
        )?
        .cloud)
    }
    fn world_from(&self, name: &str) -> Result<Rigid> {
        let file = format!("{name}.ply");
        self.poses
            .iter()
            .find(|(f, _)| *f == file)
            .map(|p| p.1)
            .with_context(|| format!("{file} is not in bun.conf"))
    }
}

fn peers_available() -> (bool, bool) {
    let has = |module: &str| {
        Command::new("python3")
            .args(["-c", &format!("import {module}")])
            .output()
            .is_ok_and(|o| o.status.success())
    };
    (has("open3d"), has("small_gicp"))
}

/// Runs the peer script on `tasks`, one JSON line back per task.
fn run_peers(tasks: &[Value]) -> Result<Vec<Value>> {
    if tasks.is_empty() {
        return Ok(Vec::new());
    }
    let script = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("peers")
        .join("register_peers.py");
    let threads = rayon::current_num_threads();
    let mut child = Command::new("python3")
        .arg(&script)
        .env("OMP_NUM_THREADS", threads.to_string())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .with_context(|| format!("cannot run {}", script.display()))?;
    let request = json!({ "threads": threads, "tasks": tasks }).to_string();
    child
        .stdin
        .take()
        .context("no stdin for the peer script")?
        .write_all(request.as_bytes())?;
    let output = child.wait_with_output()?;
    if !output.status.success() {
        bail!(
            "{} failed: {}",
            script.display(),
            String::from_utf8_lossy(&output.stderr)
        );
    }
    let lines: Vec<Value> = String::from_utf8_lossy(&output.stdout)
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(serde_json::from_str)
        .collect::<Result<_, _>>()
        .context("the peer script printed something that is not JSON")?;
    Ok(lines)
}

fn matrix_of(v: &Value) -> Option<Rigid> {
    let rows: Vec<Vec<f64>> = serde_json::from_value(v.clone()).ok()?;
    if rows.len() != 4 || rows.iter().any(|r| r.len() != 4) {
        return None;
    }
    let m: [[f64; 4]; 4] = std::array::from_fn(|r| std::array::from_fn(|c| rows[r][c]));
    from_matrix(&m).ok()
}

fn write(path: &Path, points: Vec<[f32; 3]>, origin: [f64; 3]) -> Result<()> {
    let mut cloud = PointCloud::with_origin(origin);
    for p in points {
        cloud.push_local(p);
    }
    write_cloud(path, &cloud, &WriteOptions::default())?;
    Ok(())
}

/// A trial's data, kept for the peers and the ICP comparison.
struct Trial {
    pair: String,
    moved: PointCloud,
    truth: Rigid,
    source_file: PathBuf,
    target_file: PathBuf,
    fine_source_file: PathBuf,
    fine_target_file: PathBuf,
    voxel: f64,
    spacing: f64,
    fine_source: Vec<[f32; 3]>,
    fine_target: Vec<[f32; 3]>,
}

/// ICP's convergence tolerances and iteration cap in the ICP comparison,
/// the same for us and the peers.
const ICP_ROTATION_EPS: f64 = 1e-4;
const ICP_TRANSLATION_EPS: f64 = 1e-5;
const ICP_ITERATIONS: usize = 40;

/// Our global registrations of every trial, and the trials for the peers.
struct GlobalTrials {
    rmfd: Vec<Outcome>,
    fpfh: Vec<Outcome>,
    trials: Vec<Trial>,
    /// Successes per pair, for the report.
    per_pair: Vec<Value>,
}

/// Each pair's trials: the source moved by a seeded random rigid motion,
/// registered from scratch by rmfd and by fpfh; the moved clouds and the
/// fine clouds written for the peers.
fn global_trials(args: &Args, bunny: &Bunny, pairs: &[(String, String)]) -> Result<GlobalTrials> {
    let mut rmfd: Vec<Outcome> = Vec::new();
    let mut fpfh: Vec<Outcome> = Vec::new();
    let mut trials: Vec<Trial> = Vec::new();
    let mut per_pair = Vec::new();
    for (src, tgt) in pairs {
        let source = bunny.cloud(src)?;
        let target = bunny.cloud(tgt)?;
        let truth = bunny.world_from(tgt)?.inverse() * bunny.world_from(src)?;
        let c = centroid(&source);
        let target_file = args.cache.join(format!("{tgt}.ply"));
        write_cloud(&target_file, &target, &WriteOptions::default())?;
        let (mut ok_r, mut ok_f) = (0, 0);
        for trial in 0..args.trials {
            let seed =
                1 + trial * 7919 + u64::from(src.as_bytes().get(3).copied().unwrap_or(0)) * 131;
            let moved_by = about_center(&random_rigid(seed, 0.3), c);
            let moved = transformed(&source, &moved_by);
            let want = truth * moved_by.inverse();
            let at = centroid(&moved);
            let run = |method: Method| -> Result<(Outcome, f64, f64)> {
                let config = RegisterConfig {
                    method,
                    seed: trial,
                    ..RegisterConfig::default()
                };
                let r = register(&moved, &target, &config)?;
                let e = PoseError::between(&r.target_from_source, &want, at);
                Ok((
                    Outcome {
                        ok: r.status != Status::Failed && e.within(DEGREES, METRES),
                        rotation_deg: e.rotation_deg,
                        displacement: e.displacement,
                        translation: e.translation,
                        #[allow(clippy::cast_precision_loss)]
                        iterations: r.iterations as f64,
                        preprocess: r.seconds.preprocess,
                        coarse: r.seconds.coarse(),
                        icp: r.seconds.icp,
                        total: r.seconds.total,
                    },
                    r.parameters.voxel,
                    r.parameters.resolution[0].max(r.parameters.resolution[1]),
                ))
            };
            let (o, voxel_size, _) = run(Method::Rmfd)?;
            ok_r += usize::from(o.ok);
            rmfd.push(o);
            let (o, _, _) = run(Method::Fpfh)?;
            ok_f += usize::from(o.ok);
            fpfh.push(o);
            // The same fine clouds the pipeline uses, for the peers.
            let spacing_s = mobiscan_algorithms::geometry::resolution::estimate(moved.positions())?;
            let spacing_t =
                mobiscan_algorithms::geometry::resolution::estimate(target.positions())?;
            let fine_source = voxel::downsample(moved.positions(), FINE_SOURCE_VOXEL * spacing_s)?;
            let fine_target = voxel::downsample(target.positions(), FINE_TARGET_VOXEL * spacing_t)?;
            let tag = format!("{src}_{tgt}_{trial}");
            let source_file = args.cache.join(format!("{tag}_source.ply"));
            let fine_source_file = args.cache.join(format!("{tag}_fine_source.ply"));
            let fine_target_file = args.cache.join(format!("{tgt}_fine_target.ply"));
            write_cloud(&source_file, &moved, &WriteOptions::default())?;
            write(&fine_source_file, fine_source.clone(), moved.origin())?;
            write(&fine_target_file, fine_target.clone(), target.origin())?;
            trials.push(Trial {
                pair: format!("{src}->{tgt}"),
                moved,
                truth: want,
                source_file,
                target_file: target_file.clone(),
                fine_source_file,
                fine_target_file,
                voxel: voxel_size,
                spacing: spacing_s.max(spacing_t),
                fine_source,
                fine_target,
            });
        }
        per_pair.push(json!({ "pair": format!("{src}->{tgt}"), "rmfd": ok_r, "fpfh": ok_f, "trials": args.trials }));
    }
    Ok(GlobalTrials {
        rmfd,
        fpfh,
        trials,
        per_pair,
    })
}

/// Open3D's FPFH + RANSAC + ICP on the same trials.
fn open3d_global(trials: &[Trial]) -> Result<Vec<Outcome>> {
    let mut open3d_global: Vec<Outcome> = Vec::new();
    let tasks: Vec<Value> = trials
        .iter()
        .enumerate()
        .map(|(k, t)| {
            json!({
                "id": k,
                "kind": "open3d_global",
                "source": t.source_file,
                "target": t.target_file,
                "fine_source": t.fine_source_file,
                "fine_target": t.fine_target_file,
                "voxel": t.voxel,
                "ransac_distance": 1.5 * t.voxel,
                "ransac_iterations": 100_000,
                "confidence": 0.999,
                "coarse_icp_distance": 2.0 * t.voxel,
                "fine_icp_distance": 2.0 * t.spacing,
                "spacing": t.spacing,
                "seed": k,
            })
        })
        .collect();
    for (t, line) in trials.iter().zip(run_peers(&tasks)?) {
        if let Some(reason) = line.get("skipped").or(line.get("error")) {
            eprintln!("SKIP Open3D trial {}: {reason}", t.pair);
            continue;
        }
        let Some(found) = matrix_of(&line["transform"]) else {
            continue;
        };
        let e = PoseError::between(&found, &t.truth, centroid(&t.moved));
        let s = &line["seconds"];
        let f = |k: &str| s[k].as_f64().unwrap_or(f64::NAN);
        open3d_global.push(Outcome {
            iterations: f64::NAN,
            ok: e.within(DEGREES, METRES),
            rotation_deg: e.rotation_deg,
            displacement: e.displacement,
            translation: e.translation,
            preprocess: f("preprocess"),
            coarse: f("coarse"),
            icp: f("icp"),
            total: f("total"),
        });
    }
    Ok(open3d_global)
}

/// ICP alone from the same wrong guess (2° and ~3 mm off the truth): ours
/// in three settings, and small_gicp's and Open3D's where installed. One
/// row of outcomes per method.
/// Our ICP from `guess` on the trial's prepared fine clouds (local
/// coordinates: their origins are zero): point-to-plane at a fixed
/// distance, point-to-plane shrinking, point-to-point.
fn our_icp(t: &Trial, guess: &Rigid) -> Result<[Outcome; 3]> {
    // Our ICP on the prepared fine clouds (local coordinates: origins
    // are zero for these clouds).
    let t0 = Instant::now();
    let (estimate, graph) = normals::estimate_with_neighbours(
        &t.fine_target,
        &NormalConfig {
            k: 20,
            radius: Some(3.0 * FINE_TARGET_VOXEL * t.spacing),
        },
        8,
    )?;
    let index = PointIndex::build(&t.fine_target)?;
    let prep = t0.elapsed().as_secs_f64();
    let target = IcpTarget {
        index: &index,
        normals: Some(&estimate.normals),
        neighbours: Some(Neighbours {
            list: &graph,
            stride: 8,
        }),
    };
    let d = 3.0 * t.spacing;
    let mut outcomes: [Outcome; 3] = Default::default();
    for (row, (mode, shrinking)) in [
        (IcpMode::Plane, false),
        (IcpMode::Plane, true),
        (IcpMode::Point, false),
    ]
    .into_iter()
    .enumerate()
    {
        let config = IcpConfig {
            mode,
            max_iterations: ICP_ITERATIONS,
            max_distance: if shrinking { 2.0 * t.voxel } else { d },
            min_distance: if shrinking { 2.0 * t.spacing } else { d },
            rotation_tolerance: ICP_ROTATION_EPS,
            translation_tolerance: ICP_TRANSLATION_EPS,
            ..IcpConfig::default()
        };
        let t0 = Instant::now();
        let found = icp::icp(&t.fine_source, &target, guess, &config);
        let seconds = t0.elapsed().as_secs_f64();
        let outcome = match found {
            Ok(o) => {
                let e = PoseError::between(&o.transform, &t.truth, centroid(&t.moved));
                #[allow(clippy::cast_precision_loss)]
                let iterations = o.iterations as f64;
                Outcome {
                    iterations,
                    ok: e.within(DEGREES, METRES),
                    rotation_deg: e.rotation_deg,
                    displacement: e.displacement,
                    translation: e.translation,
                    preprocess: prep,
                    icp: seconds,
                    total: prep + seconds,
                    ..Outcome::default()
                }
            }
            Err(_) => Outcome {
                iterations: f64::NAN,
                rotation_deg: f64::NAN,
                displacement: f64::NAN,
                preprocess: prep,
                icp: seconds,
                total: prep + seconds,
                ..Outcome::default()
            },
        };
        outcomes[row] = outcome;
    }
    Ok(outcomes)
}

fn icp_comparison(
    trials: &[Trial],
    open3d: bool,
    small_gicp: bool,
) -> Result<Vec<(String, Vec<Outcome>)>> {
    let icp_distance = |t: &Trial| 3.0 * t.spacing;
    let (rotation_eps, translation_eps, iterations) =
        (ICP_ROTATION_EPS, ICP_TRANSLATION_EPS, ICP_ITERATIONS);
    let mut icp_rows: Vec<(String, Vec<Outcome>)> = vec![
        ("mobiscan point-to-plane".into(), Vec::new()),
        ("mobiscan point-to-plane (shrinking)".into(), Vec::new()),
        ("mobiscan point-to-point".into(), Vec::new()),
    ];
    let mut icp_tasks = Vec::new();
    let mut guesses = Vec::new();
    for (k, t) in trials.iter().enumerate() {
        let axis = random_rigid(k as u64 + 77, 0.0).rotation.scaled_axis();
        let n = axis.norm().max(1e-12);
        let angle = 2f64.to_radians();
        let shift = random_rigid(k as u64 + 99, 0.003).translation.vector;
        let off = from_rotation_vector(
            [
                axis[0] / n * angle,
                axis[1] / n * angle,
                axis[2] / n * angle,
            ],
            [shift[0], shift[1], shift[2]],
        );
        // The guess is wrong by 2° about the source centroid and ~3 mm.
        let c = centroid(&t.moved);
        let guess = t.truth * about_center(&off, c);
        guesses.push(guess);
        for (row, outcome) in our_icp(t, &guess)?.into_iter().enumerate() {
            icp_rows[row].1.push(outcome);
        }
        let d = icp_distance(t);
        let init = to_matrix(&guess);
        if small_gicp {
            for kind in ["ICP", "PLANE_ICP", "GICP"] {
                icp_tasks.push((
                    format!("small_gicp {kind}"),
                    k,
                    json!({
                        "id": k, "kind": "small_gicp", "type": kind,
                        "source": t.fine_source_file, "target": t.fine_target_file,
                        "init": init, "max_distance": d, "max_iterations": iterations,
                        "rotation_epsilon": rotation_eps, "translation_epsilon": translation_eps,
                    }),
                ));
            }
        }
        if open3d {
            icp_tasks.push((
                "Open3D point-to-plane".into(),
                k,
                json!({
                    "id": k, "kind": "open3d_icp",
                    "source": t.fine_source_file, "target": t.fine_target_file,
                    "init": init, "max_distance": d, "max_iterations": iterations,
                }),
            ));
        }
    }
    let answers = run_peers(&icp_tasks.iter().map(|t| t.2.clone()).collect::<Vec<_>>())?;
    for ((name, k, _), line) in icp_tasks.iter().zip(answers) {
        if let Some(reason) = line.get("skipped").or(line.get("error")) {
            eprintln!("SKIP {name}: {reason}");
            continue;
        }
        let t = &trials[*k];
        let Some(found) = matrix_of(&line["transform"]) else {
            continue;
        };
        let e = PoseError::between(&found, &t.truth, centroid(&t.moved));
        let s = &line["seconds"];
        let f = |key: &str| s[key].as_f64().unwrap_or(f64::NAN);
        let outcome = Outcome {
            iterations: line["iterations"].as_f64().unwrap_or(f64::NAN),
            ok: e.within(DEGREES, METRES),
            rotation_deg: e.rotation_deg,
            displacement: e.displacement,
            translation: e.translation,
            preprocess: f("preprocess"),
            icp: f("icp"),
            total: f("total"),
            ..Outcome::default()
        };
        match icp_rows.iter_mut().find(|r| r.0 == *name) {
            Some(row) => row.1.push(outcome),
            None => icp_rows.push((name.clone(), vec![outcome])),
        }
    }
    Ok(icp_rows)
}

fn main() -> Result<()> {
    let args = Args::parse();
    std::fs::create_dir_all(&args.cache)
        .with_context(|| format!("cannot create {}", args.cache.display()))?;
    let (open3d, small_gicp) = if args.skip_peers {
        (false, false)
    } else {
        peers_available()
    };
    if !args.skip_peers && !open3d {
        eprintln!("SKIP Open3D: not installed (pip install open3d-cpu)");
    }
    if !args.skip_peers && !small_gicp {
        eprintln!("SKIP small_gicp: not installed (pip install small-gicp)");
    }
    let data = DataDir::locate();
    let Some(conf) = data.require("stanford_bunny_scans/bun.conf") else {
        bail!("the bunny scans are needed (set MOBISCAN_DATA)");
    };
    let bunny = Bunny {
        dir: conf.parent().map(Path::to_path_buf).unwrap_or_default(),
        poses: parse_bun_conf(&std::fs::read_to_string(&conf)?)?,
    };
    let pairs: Vec<(String, String)> = args
        .pairs
        .split(',')
        .filter_map(|p| p.split_once(':'))
        .map(|(a, b)| (a.trim().to_string(), b.trim().to_string()))
        .collect();
    // 1. Global registration.
    let GlobalTrials {
        rmfd: ours_rmfd,
        fpfh: ours_fpfh,
        trials,
        per_pair,
    } = global_trials(&args, &bunny, &pairs)?;
    // Open3D on the same trials.
    let open3d_global = if open3d {
        open3d_global(&trials)?
    } else {
        Vec::new()
    };
    // 2. ICP from the same initial guess.
    let icp_rows = icp_comparison(&trials, open3d, small_gicp)?;
    // 3. Low-feature study.
    let study = if args.skip_study {
        Value::Null
    } else {
        run_study(args.study_pairs)?
    };
    let global = vec![
        summarise("mobiscan rmfd + ICP", &ours_rmfd),
        summarise("mobiscan fpfh + ICP", &ours_fpfh),
        summarise("Open3D FPFH + RANSAC + ICP", &open3d_global),
    ];
    let icp_summary: Vec<Value> = icp_rows
        .iter()
        .filter(|(_, v)| !v.is_empty())
        .map(|(name, v)| summarise(name, v))
        .collect();
    let report = json!({
        "threads": rayon::current_num_threads(),
        "trials_per_pair": args.trials,
        "pairs": per_pair,
        "global": global,
        "icp": icp_summary,
        "icp_settings": { "distance_spacings": 3.0, "iterations": ICP_ITERATIONS, "rotation_epsilon": ICP_ROTATION_EPS, "translation_epsilon": ICP_TRANSLATION_EPS, "initial_error": "2 deg about the centroid, up to 3 mm" },
        "study": study,
    });
    if args.json {
        println!("{report}");
    } else {
        print_tables(&report);
    }
    Ok(())
}

fn run_study(count: usize) -> Result<Value> {
    let mut parts: Vec<(StudyPart, TriangleMesh)> = vec![(StudyPart::Barrel, study_barrel())];
    match DataDir::locate().require("cad_models/jigsaw_blade.stl") {
        Some(path) => {
            let mut mesh = TriangleMesh::read(&path)?;
            mesh.map_vertices(|v| v.map(|c| c * 100.0));
            parts.push((StudyPart::Blade, mesh));
        }
        None => eprintln!("SKIP blade study: jigsaw_blade.stl not found"),
    }
    let mut rows = Vec::new();
    for (part, mesh) in &parts {
        let mut pairs = Vec::new();
        let mut seed = 0;
        while pairs.len() < count && seed < 1000 {
            if let Some(p) = study_pair(*part, mesh, seed, 0.3..=0.6)? {
                pairs.push((seed, p));
            }
            seed += 1;
        }
        let overlap = median(pairs.iter().map(|(_, p)| p.overlap).collect());
        for method in [Method::Rmfd, Method::RmfdPaper, Method::Fpfh] {
            let (mut ok, mut flagged, mut wrong, mut failed) = (0, 0, 0, 0);
            let mut seconds = Vec::new();
            for (seed, pair) in &pairs {
                let config = RegisterConfig {
                    method,
                    seed: *seed,
                    source_viewpoint: Some(pair.source_viewpoint),
                    target_viewpoint: Some(pair.target_viewpoint),
                    ..RegisterConfig::default()
                };
                let r = register(&pair.source, &pair.target, &config)?;
                seconds.push(r.seconds.total);
                let e =
                    PoseError::between(&r.target_from_source, &pair.truth, centroid(&pair.source));
                match (r.status, e.within(0.5, 0.01)) {
                    (Status::Failed, _) => failed += 1,
                    (_, true) => ok += 1,
                    (Status::Degenerate, false) => flagged += 1,
                    (Status::Ok, false) => wrong += 1,
                }
            }
            rows.push(json!({
                "part": part, "method": method.to_string(), "pairs": pairs.len(),
                "median_overlap": overlap, "registered": ok, "flagged_degenerate": flagged,
                "confident_wrong": wrong, "refused": failed, "median_seconds": median(seconds),
            }));
        }
    }
    Ok(Value::Array(rows))
}

fn count(v: &Value) -> u64 {
    v.as_u64().unwrap_or(0)
}

fn print_tables(report: &Value) {
    let threads = report["threads"].as_u64().unwrap_or(0);
    println!(
        "\nGlobal registration, Stanford bunny, {} trials per pair from random poses, {threads} threads",
        report["trials_per_pair"]
    );
    println!(
        "{:<30} {:>9} {:>7} {:>8} {:>15} {:>10} {:>9} {:>7} {:>11} {:>8}",
        "method",
        "success",
        "rot °",
        "disp mm",
        "|Δt| mm med/max",
        "preproc s",
        "coarse s",
        "ICP s",
        "coarse+ICP",
        "total s"
    );
    let f = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
    for row in report["global"].as_array().into_iter().flatten() {
        if row["trials"].as_u64() == Some(0) {
            continue;
        }
        println!(
            "{:<30} {:>4}/{:<4} {:>7.3} {:>8.3} {:>7.2}/{:<7.2} {:>10.3} {:>9.3} {:>7.3} {:>11.3} {:>8.3}",
            row["method"].as_str().unwrap_or(""),
            count(&row["success"]),
            count(&row["trials"]),
            f(&row["rotation_deg_median_ok"]),
            f(&row["displacement_mm_median_ok"]),
            f(&row["translation_mm_median_ok"]),
            f(&row["translation_mm_max_ok"]),
            f(&row["preprocess_s"]),
            f(&row["coarse_s"]),
            f(&row["icp_s"]),
            f(&row["coarse_plus_icp_s"]),
            f(&row["total_s"]),
        );
    }
    for p in report["pairs"].as_array().into_iter().flatten() {
        println!(
            "  {}: rmfd {}/{t}, fpfh {}/{t}",
            p["pair"].as_str().unwrap_or(""),
            count(&p["rmfd"]),
            count(&p["fpfh"]),
            t = count(&p["trials"])
        );
    }
    println!(
        "\nICP from the same initial guess (2°, 3 mm), same fine clouds, distance 3 spacings, ≤ 40 iterations"
    );
    println!(
        "{:<38} {:>9} {:>9} {:>9} {:>12} {:>9} {:>11}",
        "method", "success", "rot °", "disp mm", "prepare s", "ICP s", "iterations"
    );
    for row in report["icp"].as_array().into_iter().flatten() {
        println!(
            "{:<38} {:>4}/{:<4} {:>9.3} {:>9.3} {:>12.4} {:>9.4} {:>11.1}",
            row["method"].as_str().unwrap_or(""),
            count(&row["success"]),
            count(&row["trials"]),
            f(&row["rotation_deg_median_ok"]),
            f(&row["displacement_mm_median_ok"]),
            f(&row["preprocess_s"]),
            f(&row["icp_s"]),
            f(&row["iterations"]),
        );
    }
    if let Some(rows) = report["study"].as_array() {
        println!(
            "\nLow-feature study: two views, 30-60 % overlap, 0.3 mm noise; success within 0.5° and 10 mm"
        );
        println!(
            "{:<8} {:<11} {:>6} {:>8} {:>11} {:>9} {:>15} {:>8} {:>9}",
            "part",
            "method",
            "pairs",
            "overlap",
            "registered",
            "flagged",
            "confident wrong",
            "refused",
            "median s"
        );
        for r in rows {
            println!(
                "{:<8} {:<11} {:>6} {:>8.2} {:>11} {:>9} {:>15} {:>8} {:>9.3}",
                r["part"].as_str().unwrap_or(""),
                r["method"].as_str().unwrap_or(""),
                count(&r["pairs"]),
                r["median_overlap"].as_f64().unwrap_or(f64::NAN),
                count(&r["registered"]),
                count(&r["flagged_degenerate"]),
                count(&r["confident_wrong"]),
                count(&r["refused"]),
                r["median_seconds"].as_f64().unwrap_or(f64::NAN),
            );
        }
    }
}
