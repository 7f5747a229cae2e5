//! `sim`: mobiscan's hardware simulator (a separate process).
//!
//! ```text
//! sim run --config config/robot.yaml --dir DIR [--lockstep [--keep-running]] [--lidar-port P]
//!         [--fault-at SECONDS:COMMAND]... [--obstacle X,Y,R]... [--start X,Y,THETA]
//!         [--arm-start Q1,..,Q6] [--max-seconds S] [--candump FILE]
//!         [--sensors [--tracker-addr A] [--scanner-addr A] [--points N] [--scanner-hz HZ]
//!          [--occlusion-rate R] [--dust-rate R] [--truth-out FILE]
//!          [--part FILE.stl [--part-pose X,Y,Z,R,P,Y]]]
//! sim ctl DIR COMMAND     (drive-fault N | heartbeat-loss N | heartbeat-restore N | serial-unplug |
//!                          serial-replug | serial-garbage | obstacle X Y R | estop-press |
//!                          estop-release | tracker-occlude MS | tracker-silent MS |
//!                          tracker-clock-jump MS | scanner-clock-jump MS | udp-duplicate N |
//!                          udp-truncate N | can-error N | can-bus-off MS | scanner-drop N |
//!                          scanner-reorder N | scanner-duplicate N | quit)
//! ```
//! At exit the ground-truth summary is printed as one JSON object on
//! stdout and written to DIR/sim-summary.json.

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use mobiscan_shared::config::RobotConfig;
use mobiscan_shared::mobile::Pose2;
use mobiscan_sim::world::Obstacle;
use mobiscan_sim::{FaultCommand, Sim, SimOptions, parse_fault_at};
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "sim",
    about = "mobiscan hardware simulator: CiA 402 drives, arm controller, LiDAR cell, faults"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

// Parsed once at start-up; boxing the big variant would buy nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand, Debug)]
enum Cmd {
    /// Run the simulator.
    Run {
        /// Robot configuration (node ids, wheels, arm limits, LiDAR mount).
        #[arg(long)]
        config: PathBuf,
        /// Run directory for sockets, the pty link and the summary.
        #[arg(long)]
        dir: PathBuf,
        /// Advance only on rt-control's lockstep ticks.
        #[arg(long)]
        lockstep: bool,
        /// In lockstep, serve one rt-control run after another (a
        /// controller's quit ends its run, not the simulator; `sim ctl DIR
        /// quit` does).
        #[arg(long, requires = "lockstep")]
        keep_running: bool,
        /// UDP port for LiDAR scans (default: the config's lidar.udp_bind port).
        #[arg(long)]
        lidar_port: Option<u16>,
        /// Scheduled fault: SECONDS:COMMAND (sim time).
        #[arg(long = "fault-at")]
        faults: Vec<String>,
        /// Obstacle X,Y,R present from the start.
        #[arg(long = "obstacle", allow_hyphen_values = true)]
        obstacles: Vec<String>,
        /// The tracker's 6-DoF range, m: beyond it, and wherever the part or
        /// the robot's base stands between the tracker and the marker (ray
        /// cast), the tracker reports "not visible" (default: it sees
        /// everywhere but for --occlusion-rate).
        #[arg(long)]
        tracker_range: Option<f64>,
        /// The hall's walls X0,Y0,X1,Y1 (default: a 24 m x 14 m hall with a
        /// part outline at (8, 3)).
        #[arg(long, allow_hyphen_values = true)]
        walls: Option<String>,
        /// Initial base pose X,Y,THETA.
        #[arg(long, allow_hyphen_values = true)]
        start: Option<String>,
        /// Initial arm joints.
        #[arg(long, allow_hyphen_values = true)]
        arm_start: Option<String>,
        /// End after this much sim time.
        #[arg(long)]
        max_seconds: Option<f64>,
        /// Log the bus in candump -L format.
        #[arg(long)]
        candump: Option<PathBuf>,
        /// Noise seed.
        #[arg(long, default_value_t = 7)]
        seed: u64,
        /// Simulate the optical tracker and the line scanner (free-running only).
        #[arg(long)]
        sensors: bool,
        /// Tracker datagrams to this address (default: sensors.tracker.udp_bind).
        #[arg(long)]
        tracker_addr: Option<String>,
        /// Profile datagrams to this address (default: sensors.scanner.udp_bind).
        #[arg(long)]
        scanner_addr: Option<String>,
        /// Points per profile.
        #[arg(long, default_value_t = 4000)]
        points: usize,
        /// Profiles per second.
        #[arg(long, default_value_t = 300.0)]
        scanner_hz: f64,
        /// Random tracker occlusions per second.
        #[arg(long, default_value_t = 0.0)]
        occlusion_rate: f64,
        /// Dust outliers per point.
        #[arg(long, default_value_t = 0.002)]
        dust_rate: f64,
        /// Write per-profile ground truth (JSON lines: seq, host time, pose, dust indices).
        #[arg(long)]
        truth_out: Option<PathBuf>,
        /// The scanned part: an STL file (binary or ASCII, metres); default a
        /// wavy panel facing the scanner's start pose.
        #[arg(long)]
        part: Option<PathBuf>,
        /// Where the STL part sits: world_from_part X,Y,Z,ROLL,PITCH,YAW (m, rad).
        #[arg(long, allow_hyphen_values = true, default_value = "0,0,0,0,0,0")]
        part_pose: String,
    },
    /// Write the robot configuration with its communication watchdogs
    /// widened for a simulator on a shared, loaded machine
    /// (`mobiscan_shared::config::SHARED_MACHINE_FLOORS`).
    WidenConfig {
        /// The robot configuration.
        input: PathBuf,
        /// Where to write the widened one.
        output: PathBuf,
    },
    /// Send a command to a running simulator.
    Ctl {
        /// Its run directory.
        dir: PathBuf,
        /// The command words.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        command: Vec<String>,
    },
}

fn floats(s: &str, n: usize, what: &str) -> Result<Vec<f64>> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("{what} {s:?}"))?;
    if v.len() != n || v.iter().any(|x| !x.is_finite()) {
        bail!("{what} {s:?}: expected {n} finite numbers");
    }
    Ok(v)
}

fn main() {
    if let Err(e) = real_main() {
        eprintln!("sim: {e:#}");
        std::process::exit(1);
    }
}

fn real_main() -> Result<()> {
    match Cli::parse().cmd {
        Cmd::WidenConfig { input, output } => {
            let text = std::fs::read_to_string(&input)
                .with_context(|| format!("cannot read {}", input.display()))?;
            let widened = mobiscan_shared::config::raise_to_floors(
                &text,
                mobiscan_shared::config::SHARED_MACHINE_FLOORS,
            );
            // Checked as rt-control will read it.
            RobotConfig::from_yaml_str(&widened, &output.display().to_string())?;
            std::fs::write(&output, widened)
                .with_context(|| format!("cannot write {}", output.display()))
        }
        Cmd::Ctl { dir, command } => {
            let text = command.join(" ");
            FaultCommand::parse(&text)?;
            let s = std::os::unix::net::UnixDatagram::unbound()?;
            s.send_to(text.as_bytes(), dir.join("sim-ctl.sock"))
                .with_context(|| format!("no simulator in {}", dir.display()))?;
            Ok(())
        }
        Cmd::Run {
            config,
            dir,
            lockstep,
            keep_running,
            lidar_port,
            faults,
            obstacles,
            walls,
            tracker_range,
            start,
            arm_start,
            max_seconds,
            candump,
            seed,
            sensors,
            tracker_addr,
            scanner_addr,
            points,
            scanner_hz,
            occlusion_rate,
            dust_rate,
            truth_out,
            part,
            part_pose,
        } => {
            let cfg = RobotConfig::load(&config)?;
            let part_spec = match part {
                Some(p) => {
                    let v = floats(&part_pose, 6, "--part-pose")?;
                    Some((p, [v[0], v[1], v[2], v[3], v[4], v[5]]))
                }
                None => None,
            };
            let port = match lidar_port {
                Some(p) => p,
                None => cfg
                    .lidar
                    .udp_bind
                    .parse::<std::net::SocketAddr>()
                    .map(|a| a.port())
                    .context("lidar.udp_bind")?,
            };
            let faults = faults
                .iter()
                .map(|f| parse_fault_at(f))
                .collect::<Result<Vec<_>>>()?;
            let obstacles = obstacles
                .iter()
                .map(|o| {
                    floats(o, 3, "--obstacle").map(|v| Obstacle {
                        x: v[0],
                        y: v[1],
                        r: v[2].abs(),
                    })
                })
                .collect::<Result<Vec<_>>>()?;
            let walls = match walls {
                Some(w) => {
                    let v = floats(&w, 4, "--walls")?;
                    if !(v[0] < v[2] && v[1] < v[3]) {
                        bail!("--walls {w}: give X0,Y0,X1,Y1 with X0 < X1 and Y0 < Y1");
                    }
                    Some([v[0], v[1], v[2], v[3]])
                }
                None => None,
            };
            let start = match start {
                Some(s) => {
                    let v = floats(&s, 3, "--start")?;
                    Pose2 {
                        x: v[0],
                        y: v[1],
                        theta: v[2],
                    }
                }
                None => Pose2::default(),
            };
            let arm_start = match arm_start {
                Some(s) => {
                    let v = floats(&s, 6, "--arm-start")?;
                    [v[0], v[1], v[2], v[3], v[4], v[5]]
                }
                None => [0.0, -0.3, 0.5, 0.0, 0.6, 0.0],
            };
            let opts = SimOptions {
                dir: dir.clone(),
                lockstep,
                keep_running,
                lidar_port: port,
                faults,
                obstacles,
                walls,
                start,
                arm_start,
                max_seconds,
                candump,
                lidar_period_ns: 100_000_000,
                seed,
                sensors: sensors.then(|| mobiscan_sim::sensors::SensorOptions {
                    tracker_addr: tracker_addr
                        .unwrap_or_else(|| cfg.sensors.tracker.udp_bind.clone()),
                    scanner_addr: scanner_addr
                        .unwrap_or_else(|| cfg.sensors.scanner.udp_bind.clone()),
                    scanner_hz: scanner_hz.clamp(1.0, 2000.0),
                    points: points.clamp(2, mobiscan_shared::sensors::PROFILE_MAX_POINTS),
                    tracker_latency_ns: (cfg.sensors.tracker.latency_ms * 1e6) as u64,
                    scanner_latency_ns: (cfg.sensors.scanner.latency_ms * 1e6) as u64,
                    occlusion_rate,
                    dust_rate,
                    truth_out,
                    seed: seed ^ 0x5EED,
                    part: part_spec.clone(),
                    tracker_sight: tracker_range.map(|range_m| {
                        mobiscan_sim::sensors::TrackerSight {
                            range_m,
                            footprint_m: (cfg.base.footprint.length, cfg.base.footprint.width),
                            base_height_m: cfg.sensors.base_from_arm[2],
                        }
                    }),
                    ..Default::default()
                }),
            };
            let mut sim = Sim::create(cfg, opts)?;
            let summary = sim.run()?;
            let text = summary.to_string();
            std::fs::write(dir.join("sim-summary.json"), &text)?;
            println!("{text}");
            Ok(())
        }
    }
}
