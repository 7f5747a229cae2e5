//! `demo`: the main job, end to end, on the built-in part, with no files
//! needed.
//!
//! Starts the hardware simulator, `rt-control` and `processing` as separate
//! processes and runs the whole mission on a generated 2 m wind-turbine
//! blade section (NACA profiles, twist, taper):
//!
//! 1. **survey** — rt-control drives the base once around the part while the
//!    simulated LiDAR scans the cell; the scans are recorded (MCAP) and
//!    paired with the base poses (`processing survey`);
//! 2. **plan** — `processing plan` builds the occupancy grid from the survey,
//!    chooses viewpoints covering the design surface, base stations the arm
//!    reaches them from, and an order (`plan.yaml`);
//! 3. **execute** — rt-control runs the plan (`--plan`, `--record`): drives to
//!    each station, sweeps the scanner; every frame is stamped with the
//!    tracker pose and handed over iceoryx2 to `processing serve`, which
//!    fuses them and runs the automatic SOR at the end;
//! 4. **inspect** — `processing inspect` fits the fused cloud to the design
//!    model and writes the report, with the coverage achieved next to the
//!    coverage the plan predicted.
//!
//! The last line printed is the report directory. Every process's log is in
//! `OUT/logs/`.
//!
//! ```text
//! demo [--out out/demo] [--mission config/missions/default-blade.yaml] [--fault-at S:COMMAND]...
//! ```

use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Parser;
use serde_json::{Value, json};

use mobiscan_algorithms::mesh::{TriangleMesh, write_stl};
use mobiscan_algorithms::plan::load_part;
use mobiscan_shared::ipc::PREFIX_ENV;
use mobiscan_shared::mission::{Mission, ModelSource};

#[derive(Parser, Debug)]
#[command(
    about = "Run the whole simulated mission on the built-in part: survey, plan, execute, inspect"
)]
struct Args {
    /// Output directory (emptied first).
    #[arg(long, default_value = "out/demo")]
    out: PathBuf,
    /// The mission (default: the built-in blade mission shipped in config/missions).
    #[arg(long)]
    mission: Option<PathBuf>,
    /// A fault for the simulator, SECONDS:COMMAND in simulated time since
    /// the simulator started (see `sim run --fault-at`), e.g.
    /// `120:tracker-pose-offset 800 3` (a mis-posed sweep the frame-to-map
    /// check must catch). Repeatable.
    #[arg(long = "fault-at")]
    faults: Vec<String>,
    /// Give the simulated tracker this 6-DoF range (m) and a ray-cast line
    /// of sight (the part and the base hide the marker); default: it sees
    /// everywhere. The tracker stays where the robot configuration puts
    /// it: this shows what the planned relocations are for.
    #[arg(long)]
    tracker_range: Option<f64>,
    /// Give up on a phase after this many seconds (wall clock; simulated
    /// time runs slower than real time on a loaded machine).
    #[arg(long, default_value_t = 1800.0)]
    phase_timeout: f64,
}

/// The workspace root, where `config/` lives.
fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map_or_else(|| PathBuf::from("."), Path::to_path_buf)
}

fn main() -> std::process::ExitCode {
    // One line for a failed phase (the logs hold the rest), never a backtrace.
    match run(&Args::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("demo: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// One demo run's setting: the mission, where its files go, the binaries
/// and the part in the world.
struct Demo {
    mission: Mission,
    mission_path: PathBuf,
    /// The output directory (canonical) and its `logs/`.
    out: PathBuf,
    logs: PathBuf,
    bins: Binaries,
    /// The simulation's robot configuration, written into `out`.
    robot_config: PathBuf,
    /// The simulator's run directory (sockets, pty, ready file).
    run_dir: PathBuf,
    /// The part in the world frame, and that mesh as an STL file.
    part_in_world: TriangleMesh,
    part_path: PathBuf,
    timeout: Duration,
}

fn run(args: &Args) -> Result<()> {
    let started = Instant::now();
    let demo = Demo::prepare(args)?;
    let mut processes = Processes::default();
    demo.start_simulator(args, &mut processes)?;
    eprintln!("[demo] 1/4 survey: one loop around the part with the LiDAR");
    let (survey_run, survey, survey_yaml) = demo.survey(&mut processes)?;
    eprintln!("[demo] 2/4 plan: viewpoints, stations, order");
    let (plan, plan_path) = demo.plan(&survey_yaml)?;
    eprintln!("[demo] 3/4 execute: stations and sweeps, frames fused live by processing serve");
    let execute_started = Instant::now();
    let (execute, serve, fused) = demo.execute(&plan_path, &mut processes)?;
    let times = mission_times(&plan, &execute, execute_started.elapsed().as_secs_f64());
    eprintln!(
        "[demo]     {:.0} s of robot time in {:.0} s wall ({:.1}x real time); on the real robot: {:.0} s with {} tracker relocation(s) of {:.0} s each (the plan predicted {:.0} s)",
        times.robot_s,
        times.wall_s,
        times.speed_vs_real_time,
        times.real_robot_s,
        times.tracker_relocations,
        times.relocation_s,
        times.predicted_s
    );
    eprintln!("[demo] 4/4 inspect: best fit to the design model, deviations, coverage, report");
    let (inspection, report_dir) = demo.inspect(&fused)?;

    let predicted = plan["predicted_coverage"].as_f64().unwrap_or(f64::NAN);
    let measured = inspection["coverage_fraction"].as_f64().unwrap_or(f64::NAN);
    let summary = json!({
        "mission": demo.mission.name,
        "survey": { "rt_control": survey_run, "scans": survey },
        "plan": plan,
        "execute": { "rt_control": execute, "serve": serve },
        "inspection": inspection,
        "coverage": { "predicted": predicted, "measured": measured },
        "mission_time": times,
        "seconds": started.elapsed().as_secs_f64(),
    });
    fs::write(
        demo.out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )
    .context("cannot write summary.json")?;
    eprintln!(
        "[demo] coverage: predicted {:.1} %, measured {:.1} %; deviation RMS {:.4} mm; {}; {:.0} s",
        100.0 * predicted,
        100.0 * measured,
        inspection["deviation_mm"]["rms"]
            .as_f64()
            .unwrap_or(f64::NAN),
        if inspection["pass"].as_bool() == Some(true) {
            "PASS"
        } else {
            "FAIL"
        },
        started.elapsed().as_secs_f64()
    );
    eprintln!(
        "[demo] peak memory: serve {:.0} MiB, inspect {:.0} MiB",
        serve["peak_rss_mib"].as_f64().unwrap_or(f64::NAN),
        inspection["peak_rss_mib"].as_f64().unwrap_or(f64::NAN)
    );
    println!("{}", report_dir.display());
    Ok(())
}

impl Demo {
    /// Loads the mission, empties the output directory, writes the
    /// simulation's robot configuration and the part placed in the world.
    fn prepare(args: &Args) -> Result<Self> {
        let root = workspace_root();
        let mission_path = args
            .mission
            .clone()
            .unwrap_or_else(|| root.join("config/missions/default-blade.yaml"));
        let mission = Mission::load(&mission_path)
            .with_context(|| format!("mission {}", mission_path.display()))?;
        let robot_config_source = mission.resolve(&mission.robot.config);
        if args.out.exists() {
            fs::remove_dir_all(&args.out)
                .with_context(|| format!("cannot empty {}", args.out.display()))?;
        }
        let logs = args.out.join("logs");
        fs::create_dir_all(&logs).with_context(|| format!("cannot create {}", logs.display()))?;
        let out = fs::canonicalize(&args.out)?;
        let logs = out.join("logs");
        let bins = Binaries::locate()?;
        let robot_config = out.join("robot.yaml");
        write_simulation_config(&robot_config_source, &robot_config)?;
        let timeout = Duration::from_secs_f64(args.phase_timeout.max(10.0));

        // The part, in the world frame, for the simulator's scanner and the inspection.
        let part_in_world = load_part(&mission, &mission_path.display().to_string())?;
        let part_path = out.join("part.stl");
        write_stl(&part_path, &part_in_world).context("cannot write the part")?;
        let run_dir = out.join("sim");
        fs::create_dir_all(&run_dir)?;
        Ok(Self {
            mission,
            mission_path,
            out,
            logs,
            bins,
            robot_config,
            run_dir,
            part_in_world,
            part_path,
            timeout,
        })
    }

    /// Starts the simulator, which runs through survey and execution like
    /// the real cell, and waits until it is up.
    fn start_simulator(&self, args: &Args, processes: &mut Processes) -> Result<()> {
        let mission = &self.mission;
        let mut sim_args: Vec<String> = vec![
            "run".into(),
            "--config".into(),
            path_arg(&self.robot_config),
            "--dir".into(),
            path_arg(&self.run_dir),
            // Simulated time: the world, its sensors and rt-control advance
            // together, tick by tick, so the result does not depend on how
            // fast or how loaded this machine is.
            "--lockstep".into(),
            "--keep-running".into(),
            "--sensors".into(),
            // 200 profiles/s of 2000 points (0.1 mm along the line, 0.75 mm
            // between profiles at the plan's sweep speed): dense enough for the
            // inspection, and the ray casting leaves the two cores room.
            "--points".into(),
            "2000".into(),
            "--scanner-hz".into(),
            "200".into(),
            "--part".into(),
            path_arg(&self.part_path),
            "--start".into(),
            csv(&mission.cell.start),
            "--max-seconds".into(),
            format!("{}", 4.0 * args.phase_timeout),
        ];
        for f in &args.faults {
            sim_args.push("--fault-at".into());
            sim_args.push(f.clone());
        }
        if let Some(range) = args.tracker_range {
            sim_args.push("--tracker-range".into());
            sim_args.push(format!("{range}"));
        }
        // The hall's walls 2 m outside the mission's cell: the LiDAR sees
        // the walls of the hall the mission was planned for.
        let ([x0, y0], [x1, y1]) = (mission.cell.min, mission.cell.max);
        sim_args.push("--walls".into());
        sim_args.push(csv(&[x0 - 2.0, y0 - 2.0, x1 + 2.0, y1 + 2.0]));
        for o in &mission.cell.obstacles {
            sim_args.push("--obstacle".into());
            sim_args.push(csv(&[o.x, o.y, o.r]));
        }
        for stand in part_stands(&self.part_in_world) {
            sim_args.push("--obstacle".into());
            sim_args.push(csv(&stand));
        }
        eprintln!("[demo] simulator: drives, arm, LiDAR, tracker, line scanner");
        // In lockstep the simulator and rt-control take turns: normal
        // scheduling for both, and `processing serve` gets the other core.
        processes.spawn("sim", &self.bins.sim, &sim_args, &self.logs)?;
        wait_for_file(
            &self.run_dir.join("sim-ready"),
            Duration::from_secs(30),
            processes,
        )
        .context("the simulator did not come up (see logs/sim.log)")
    }

    /// Phase 1, survey: one recorded LiDAR loop around the part, turned into a
    /// survey log. Returns rt-control's summary, the survey's, and its file.
    fn survey(&self, processes: &mut Processes) -> Result<(Value, Value, PathBuf)> {
        let survey_log = self.out.join("survey.mcap");
        let mut survey_args: Vec<String> = vec![
            "run".into(),
            "--config".into(),
            path_arg(&self.robot_config),
            "--sim-dir".into(),
            path_arg(&self.run_dir),
            "--lockstep".into(),
            "--initial-pose".into(),
            csv(&self.mission.cell.start),
            "--record".into(),
            path_arg(&survey_log),
            "--exit-when-done".into(),
            "--json".into(),
        ];
        for waypoint in survey_loop(&self.mission, &self.part_in_world) {
            survey_args.push("--step".into());
            survey_args.push(format!("base:{}", csv(&waypoint)));
        }
        let survey_run = processes.run_to_end(
            "rt-control-survey",
            &self.bins.rt_control,
            &survey_args,
            &self.logs,
            self.timeout,
        )?;
        require_done("survey", &survey_run)?;
        let survey_yaml = self.out.join("survey.yaml");
        let survey = run_json(
            &self.bins.processing,
            &[
                "survey".into(),
                path_arg(&survey_log),
                "--out".into(),
                path_arg(&survey_yaml),
                // 10 Hz scans at walking pace: one a second is plenty for the grid.
                "--every".into(),
                "10".into(),
                "--json".into(),
            ],
            &self.logs.join("processing-survey.log"),
            self.timeout,
        )?;
        Ok((survey_run, survey, survey_yaml))
    }

    /// Phase 2, plan: from a copy of the mission that uses the survey just made.
    fn plan(&self, survey_yaml: &Path) -> Result<(Value, PathBuf)> {
        let mission_copy = self.out.join("mission.yaml");
        write_mission_copy(
            &self.mission,
            &self.mission_path,
            survey_yaml,
            &self.out,
            &mission_copy,
        )?;
        let plan_path = self.out.join("plan.yaml");
        let plan = run_json(
            &self.bins.processing,
            &[
                "plan".into(),
                path_arg(&mission_copy),
                "--out".into(),
                path_arg(&plan_path),
                "--json".into(),
            ],
            &self.logs.join("processing-plan.log"),
            self.timeout,
        )?;
        eprintln!(
            "[demo]     {} views from {} stations, base path {:.1} m, predicted coverage {:.1} %, predicted time {:.0} s",
            plan["views"],
            plan["stations"],
            plan["base_path_length_m"].as_f64().unwrap_or(f64::NAN),
            100.0 * plan["predicted_coverage"].as_f64().unwrap_or(f64::NAN),
            plan["predicted_time_s"].as_f64().unwrap_or(f64::NAN)
        );
        if plan["tracker_stations"].as_u64().unwrap_or(0) > 0 {
            eprintln!(
                "[demo]     tracker: {} stations, {} relocations",
                plan["tracker_stations"], plan["tracker_relocations"]
            );
        }
        Ok((plan, plan_path))
    }

    /// Phase 3, execute: the plan, with `processing serve` fusing the frames live;
    /// then the simulator is told to quit. Returns rt-control's and serve's
    /// summaries and the fused cloud.
    fn execute(
        &self,
        plan_path: &Path,
        processes: &mut Processes,
    ) -> Result<(Value, Value, PathBuf)> {
        let fused_dir = self.out.join("fused");
        processes.spawn(
            "processing-serve",
            &self.bins.processing,
            &[
                "serve".into(),
                "--config".into(),
                path_arg(&self.robot_config),
                "--out".into(),
                path_arg(&fused_dir),
                "--exit-on-complete".into(),
                "--json".into(),
            ],
            &self.logs,
        )?;
        let mission_log = self.out.join("mission.mcap");
        let execute = processes.run_to_end(
            "rt-control-mission",
            &self.bins.rt_control,
            &[
                "run".into(),
                "--config".into(),
                path_arg(&self.robot_config),
                "--sim-dir".into(),
                path_arg(&self.run_dir),
                "--lockstep".into(),
                "--plan".into(),
                path_arg(plan_path),
                "--sensors".into(),
                "--record".into(),
                path_arg(&mission_log),
                "--exit-when-done".into(),
                "--json".into(),
            ],
            &self.logs,
            self.timeout,
        )?;
        require_done("execution", &execute)?;
        let serve = processes.wait_json("processing-serve", &self.logs, self.timeout)?;
        let sim_quit = Command::new(&self.bins.sim)
            .args(["ctl", &path_arg(&self.run_dir), "quit"])
            .status();
        if sim_quit.map(|s| s.success()).unwrap_or(false) {
            // The simulator prints its ground-truth summary and exits.
            let _ = processes.wait_json("sim", &self.logs, Duration::from_secs(20));
        }
        processes.kill_all();
        Ok((execute, serve, fused_dir.join("fused.ply")))
    }

    /// Phase 4, inspect: best fit to the design model, deviations, coverage and
    /// the report. Returns the inspection's summary and the report's folder.
    fn inspect(&self, fused: &Path) -> Result<(Value, PathBuf)> {
        let report_dir = self.out.join("report");
        let tolerance_mm = self.mission.tolerances.surface * 1000.0;
        let inspection = run_json(
            &self.bins.processing,
            &[
                "inspect".into(),
                path_arg(fused),
                path_arg(&self.part_path),
                "--tolerance".into(),
                format!("{tolerance_mm}"),
                "--report".into(),
                path_arg(&report_dir),
                "--json".into(),
            ],
            &self.logs.join("processing-inspect.log"),
            self.timeout,
        )?;
        Ok((inspection, report_dir))
    }
}

/// The robot configuration for the simulated run: the mission's own, as
/// it is. In lockstep every watchdog (arm serial, drive heartbeats, late
/// cycles, feedback extrapolation) keeps the value the robot uses: the
/// simulated world cannot stall behind rt-control's back.
fn write_simulation_config(source: &Path, target: &Path) -> Result<()> {
    let text =
        fs::read_to_string(source).with_context(|| format!("cannot read {}", source.display()))?;
    fs::write(target, text).with_context(|| format!("cannot write {}", target.display()))
}

/// How long the mission took: simulated robot time (rt-control's cycles in
/// lockstep, what the real robot would take for the same motion), the wall
/// time it took here, and the real robot's time with the tracker
/// relocations the plan times but the simulator does not wait for.
fn mission_times(plan: &Value, execute: &Value, wall_s: f64) -> MissionTimes {
    #[allow(clippy::cast_precision_loss)]
    let robot_s = execute["cycles"].as_u64().unwrap_or(0) as f64
        * execute["period_ns"].as_f64().unwrap_or(f64::NAN)
        * 1e-9;
    let tracker_relocations = plan["tracker_relocations"].as_u64().unwrap_or(0);
    let relocation_s = plan["tracker_relocation_s"].as_f64().unwrap_or(0.0);
    #[allow(clippy::cast_precision_loss)]
    let real_robot_s = robot_s + tracker_relocations as f64 * relocation_s;
    MissionTimes {
        robot_s,
        wall_s,
        speed_vs_real_time: robot_s / wall_s,
        real_robot_s,
        tracker_relocations,
        relocation_s,
        predicted_s: plan["predicted_time_s"].as_f64().unwrap_or(f64::NAN),
    }
}

/// [`mission_times`]' figures, s (`summary.json`'s `mission_time`).
#[derive(Debug, serde::Serialize)]
struct MissionTimes {
    robot_s: f64,
    wall_s: f64,
    speed_vs_real_time: f64,
    real_robot_s: f64,
    tracker_relocations: u64,
    relocation_s: f64,
    predicted_s: f64,
}

/// rt-control ends a run with `phase: done` when its mission finished; a
/// latched fault ends it `stopped` (safely, but the phase did not happen).
fn require_done(phase: &str, summary: &Value) -> Result<()> {
    if summary["phase"].as_str() == Some("done") {
        return Ok(());
    }
    bail!(
        "the {phase} did not finish: rt-control ended {} after {} of its steps, faults {} (see logs/)",
        summary["phase"],
        summary["steps_done"],
        summary["faults_latched"]
    )
}

/// The stands under the part, as the LiDAR sees them (the part itself is
/// above the LiDAR's plane): two under a short part at 20 % and 80 % of
/// its length, and on a long one no more than 4 m apart over the same
/// stretch.
fn part_stands(part: &TriangleMesh) -> Vec<[f64; 3]> {
    let (lo, hi) = part.bounds();
    let (cy, length) = (0.5 * (lo[1] + hi[1]), hi[0] - lo[0]);
    let supported = 0.6 * length;
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let gaps = ((supported / 4.0).ceil() as usize).max(1);
    (0..=gaps)
        .map(|i| {
            #[allow(clippy::cast_precision_loss)]
            let f = 0.2 + 0.6 * i as f64 / gaps as f64;
            [lo[0] + f * length, cy, 0.08]
        })
        .collect()
}

/// A loop around the part's footprint, inside the cell, back to the start:
/// the widest margin (1.2 m down to 0.6 m) whose route keeps 0.9 m from
/// every obstacle the mission names, so the LiDAR's protective field stays
/// clear.
fn survey_loop(mission: &Mission, part: &TriangleMesh) -> Vec<[f64; 3]> {
    let clearance = |route: &[[f64; 3]]| {
        let mut worst = f64::INFINITY;
        let mut from = [mission.cell.start[0], mission.cell.start[1]];
        for w in route {
            for o in &mission.cell.obstacles {
                worst = worst.min(segment_distance(from, [w[0], w[1]], [o.x, o.y]) - o.r);
            }
            from = [w[0], w[1]];
        }
        worst
    };
    let mut route = Vec::new();
    for margin in [1.2, 1.1, 1.0, 0.9, 0.8, 0.7, 0.6] {
        route = survey_loop_with(mission, part, margin);
        if clearance(&route) >= 0.9 {
            break;
        }
    }
    route
}

/// Distance from `p` to the segment `a`–`b`.
fn segment_distance(a: [f64; 2], b: [f64; 2], p: [f64; 2]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len2 = dx * dx + dy * dy;
    let t = if len2 > 0.0 {
        (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (a[0] + t * dx - p[0]).hypot(a[1] + t * dy - p[1])
}

fn survey_loop_with(mission: &Mission, part: &TriangleMesh, margin: f64) -> Vec<[f64; 3]> {
    let (lo, hi) = part.bounds();
    let inner = 0.6; // keep clear of the cell walls
    let [cx0, cy0] = mission.cell.min;
    let [cx1, cy1] = mission.cell.max;
    let x0 = (lo[0] - margin).max(cx0 + inner);
    let x1 = (hi[0] + margin).min(cx1 - inner);
    let y0 = (lo[1] - margin).max(cy0 + inner);
    let y1 = (hi[1] + margin).min(cy1 - inner);
    let start = mission.cell.start;
    let corners = [[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]];
    let mut route = Vec::new();
    let mut at = [start[0], start[1]];
    for c in corners.iter().chain(std::iter::once(&[start[0], start[1]])) {
        let (dx, dy) = (c[0] - at[0], c[1] - at[1]);
        if dx.hypot(dy) < 0.05 {
            continue;
        }
        route.push([c[0], c[1], dy.atan2(dx)]);
        at = *c;
    }
    route.push(start);
    route
}

/// The mission with every path absolute and the survey log filled in.
fn write_mission_copy(
    mission: &Mission,
    original: &Path,
    survey: &Path,
    out: &Path,
    copy: &Path,
) -> Result<()> {
    let mut m = mission.clone();
    m.robot.config = path_arg(&fs::canonicalize(mission.resolve(&mission.robot.config))?);
    if let ModelSource::File(file) = &mission.part.model {
        m.part.model = ModelSource::File(path_arg(&fs::canonicalize(mission.resolve(file))?));
    }
    m.survey.scans = Some(path_arg(survey));
    m.outputs.plan = path_arg(&out.join("plan.yaml"));
    m.outputs.dir = path_arg(out);
    let text = serde_saphyr::to_string(&m).context("cannot encode the mission")?;
    let header = format!(
        "# Written by demo from {}: paths made absolute, survey from this run.\n",
        original.display()
    );
    fs::write(copy, header + &text).with_context(|| format!("cannot write {}", copy.display()))
}

fn csv(values: &[f64]) -> String {
    values
        .iter()
        .map(|v| format!("{v}"))
        .collect::<Vec<_>>()
        .join(",")
}

fn path_arg(p: &Path) -> String {
    p.display().to_string()
}

/// The sibling binaries (built on demand: `cargo run -p mobiscan-tools`
/// builds only this package's binaries).
struct Binaries {
    sim: PathBuf,
    rt_control: PathBuf,
    processing: PathBuf,
}

impl Binaries {
    fn locate() -> Result<Self> {
        let me = std::env::current_exe().context("cannot find the demo binary")?;
        let dir = me.parent().map(Path::to_path_buf).unwrap_or_default();
        let found = Self {
            sim: dir.join("sim"),
            rt_control: dir.join("rt-control"),
            processing: dir.join("processing"),
        };
        let missing = [&found.rt_control, &found.processing, &found.sim]
            .iter()
            .any(|p| !p.exists());
        // Rebuild when missing or when this binary is newer (a fresh `cargo run`).
        let stale = [&found.rt_control, &found.processing].iter().any(|p| {
            let mtime = |p: &Path| fs::metadata(p).and_then(|m| m.modified()).ok();
            matches!((mtime(p), mtime(&me)), (Some(a), Some(b)) if a < b)
        });
        if missing || stale {
            let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
            eprintln!("[demo] building rt-control, processing and sim ...");
            let status = Command::new(cargo)
                .current_dir(workspace_root())
                // The README's build command: the same feature set as the
                // tests' build, so nothing is compiled twice.
                .args(["build", "--release", "--workspace", "--bins"])
                .status()
                .context("cannot run cargo to build the other binaries")?;
            if !status.success() {
                bail!("building rt-control and processing failed");
            }
        }
        Ok(found)
    }
}

/// Child processes, killed on drop so a failed phase leaves nothing running.
#[derive(Default)]
struct Processes {
    children: Vec<(String, Child)>,
}

impl Processes {
    fn spawn(&mut self, name: &str, bin: &Path, args: &[String], logs: &Path) -> Result<()> {
        self.spawn_with(name, bin, args, logs, None)
    }

    /// `fifo_priority`: run the child under real-time scheduling at this
    /// priority (SCHED_RR, so its own threads share a core fairly; all its
    /// threads), when permitted.
    fn spawn_with(
        &mut self,
        name: &str,
        bin: &Path,
        args: &[String],
        logs: &Path,
        fifo_priority: Option<i32>,
    ) -> Result<()> {
        use std::os::unix::process::CommandExt;
        let stderr = fs::File::create(logs.join(format!("{name}.log")))?;
        let stdout = fs::File::create(logs.join(format!("{name}.json")))?;
        let mut command = Command::new(bin);
        command
            .env(PREFIX_ENV, ipc_prefix())
            .args(args)
            .stdin(Stdio::null())
            .stdout(stdout)
            .stderr(stderr);
        if let Some(priority) = fifo_priority {
            // SAFETY: between fork and exec the closure only makes one
            // async-signal-safe system call and ignores its result (without
            // the privilege the child simply runs at normal priority).
            unsafe {
                command.pre_exec(move || {
                    let param = libc::sched_param {
                        sched_priority: priority,
                    };
                    libc::sched_setscheduler(0, libc::SCHED_RR, &param);
                    Ok(())
                });
            }
        }
        let child = command
            .spawn()
            .with_context(|| format!("cannot start {}", bin.display()))?;
        self.children.push((name.to_string(), child));
        Ok(())
    }

    /// Starts a process and waits for it; its stdout is one JSON object.
    fn run_to_end(
        &mut self,
        name: &str,
        bin: &Path,
        args: &[String],
        logs: &Path,
        timeout: Duration,
    ) -> Result<Value> {
        self.spawn(name, bin, args, logs)?;
        self.wait_json(name, logs, timeout)
    }

    /// Waits for a started process and reads its JSON output.
    fn wait_json(&mut self, name: &str, logs: &Path, timeout: Duration) -> Result<Value> {
        let index = self
            .children
            .iter()
            .position(|(n, _)| n == name)
            .with_context(|| format!("{name} was not started"))?;
        let status = wait_timeout(&mut self.children[index].1, timeout)?;
        self.children.remove(index);
        let log = logs.join(format!("{name}.log"));
        let Some(status) = status else {
            bail!(
                "{name} did not finish within {timeout:?} (see {})",
                log.display()
            );
        };
        if !status.success() {
            bail!("{name} failed ({status}): {}", last_line(&log));
        }
        let text = fs::read_to_string(logs.join(format!("{name}.json"))).unwrap_or_default();
        Ok(serde_json::from_str(text.trim()).unwrap_or(Value::Null))
    }

    /// Fails if a process ended early (a crash before its phase).
    fn check_alive(&mut self) -> Result<()> {
        for (name, child) in &mut self.children {
            if let Some(status) = child.try_wait()? {
                bail!("{name} exited early ({status})");
            }
        }
        Ok(())
    }

    fn kill_all(&mut self) {
        for (_, child) in &mut self.children {
            let _ = child.kill();
            let _ = child.wait();
        }
        self.children.clear();
    }
}

impl Drop for Processes {
    fn drop(&mut self) {
        self.kill_all();
    }
}

fn wait_timeout(child: &mut Child, timeout: Duration) -> Result<Option<ExitStatus>> {
    let until = Instant::now() + timeout;
    loop {
        if let Some(status) = child.try_wait()? {
            return Ok(Some(status));
        }
        if Instant::now() >= until {
            let _ = child.kill();
            let _ = child.wait();
            return Ok(None);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn wait_for_file(path: &Path, timeout: Duration, processes: &mut Processes) -> Result<()> {
    let until = Instant::now() + timeout;
    while !path.exists() {
        processes.check_alive()?;
        if Instant::now() >= until {
            bail!("{} did not appear within {timeout:?}", path.display());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    Ok(())
}

/// Runs a command to the end; its stdout is one JSON object.
/// The iceoryx2 service prefix of this demo's processes: the caller's
/// [`PREFIX_ENV`] if set, else one of this run's own, so that a run never
/// meets the services another run (or one that was killed) left behind.
fn ipc_prefix() -> &'static str {
    static PREFIX: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    PREFIX.get_or_init(|| match std::env::var(PREFIX_ENV) {
        Ok(p) if !p.is_empty() => p,
        _ => format!("demo-{}", std::process::id()),
    })
}

fn run_json(bin: &Path, args: &[String], log: &Path, timeout: Duration) -> Result<Value> {
    let stderr = fs::File::create(log)?;
    let mut child = Command::new(bin)
        .env(PREFIX_ENV, ipc_prefix())
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(stderr)
        .spawn()
        .with_context(|| format!("cannot start {}", bin.display()))?;
    let mut stdout = child.stdout.take().context("no stdout")?;
    let reader = std::thread::spawn(move || {
        let mut text = String::new();
        let _ = std::io::Read::read_to_string(&mut stdout, &mut text);
        text
    });
    let status = wait_timeout(&mut child, timeout)?;
    let text = reader.join().unwrap_or_default();
    let what = args.first().map_or("", String::as_str);
    match status {
        None => bail!("processing {what} did not finish within {timeout:?}"),
        Some(s) if !s.success() => bail!("processing {what} failed: {}", last_line(log)),
        Some(_) => serde_json::from_str(text.trim())
            .with_context(|| format!("processing {what} printed no JSON object")),
    }
}

fn last_line(log: &Path) -> String {
    fs::read_to_string(log)
        .ok()
        .and_then(|t| {
            t.lines()
                .rev()
                .find(|l| !l.trim().is_empty())
                .map(str::to_string)
        })
        .unwrap_or_else(|| format!("see {}", log.display()))
}
