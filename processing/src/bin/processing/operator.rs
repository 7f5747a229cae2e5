//! `processing operator --report DIR [--bind ADDR] [--token T]`: the
//! operator page on its own, for a finished report (and the live mission
//! status from rt-control when `--commands` is given); and the live view of
//! `processing serve` ([`LiveArgs`], [`LiveView`]): the same page, fed by
//! the running pipeline, and the Foxglove stream.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use clap::Args;

use mobiscan_algorithms::io::{ReadOptions, read_cloud};
use mobiscan_algorithms::mesh::TriangleMesh;
use mobiscan_algorithms::plan::load_part;
use mobiscan_processing::foxglove::{FoxgloveStream, Scene};
use mobiscan_processing::operator::live::{LiveFeed, LiveOptions};
use mobiscan_processing::operator::{LiveState, OperatorServer, StationSpan};
use mobiscan_shared::mission::Mission;
use mobiscan_shared::plan::{Plan, PlanStep};

#[derive(Args, Debug)]
pub(crate) struct OperatorArgs {
    /// Report directory served read-only (report.json, deviation.ply, …).
    #[arg(long)]
    report: PathBuf,
    /// Address to listen on; anything but loopback needs --token.
    #[arg(long, default_value = "127.0.0.1:8080")]
    bind: SocketAddr,
    /// Token every request must carry (at least 16 of [A-Za-z0-9._~-]).
    #[arg(long, conflicts_with = "token_file")]
    token: Option<String>,
    /// Read the token from this file (keeps it out of the process list).
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// Design model shown in the 3D view (.stl or .obj, metres).
    #[arg(long)]
    part: Option<PathBuf>,
    /// Cloud shown in the 3D view (.ply, .pcd, .xyz, metres).
    #[arg(long)]
    cloud: Option<PathBuf>,
    /// Mission name shown on the page.
    #[arg(long, default_value = "mission")]
    mission: String,
    /// A station: NAME:STEPS, in mission order (repeatable).
    #[arg(long = "station")]
    stations: Vec<String>,
    /// Forward pause/resume/abort to rt-control and show its status
    /// (iceoryx2 service mobiscan/operator/command).
    #[arg(long)]
    commands: bool,
}

fn parse_station(s: &str) -> Result<StationSpan> {
    let Some((name, steps)) = s.rsplit_once(':') else {
        bail!("--station {s:?}: expected NAME:STEPS");
    };
    let steps: u32 = steps
        .parse()
        .with_context(|| format!("--station {s:?}: STEPS is not a whole number"))?;
    Ok(StationSpan {
        name: name.to_string(),
        steps,
    })
}

pub(crate) fn run(args: &OperatorArgs) -> Result<()> {
    let spans = args
        .stations
        .iter()
        .map(|s| parse_station(s))
        .collect::<Result<Vec<_>>>()?;
    let token = match &args.token_file {
        Some(f) => Some(
            std::fs::read_to_string(f)
                .with_context(|| format!("cannot read token file {}", f.display()))?
                .trim()
                .to_string(),
        ),
        None => args.token.clone(),
    };
    let server = OperatorServer::builder()
        .bind(args.bind)
        .token(token)
        .report_dir(&args.report)
        .commands(args.commands.then(mobiscan_shared::command::service_name))
        .create()?;
    let state = server.state();
    state.set_stations(spans);
    state.update(|s| s.mission.name.clone_from(&args.mission));
    state.refresh_stations();
    if let Some(part) = &args.part {
        let mesh = TriangleMesh::read(part)?;
        state.set_part(mesh.vertices(), mesh.triangles());
    }
    if let Some(cloud) = &args.cloud {
        let loaded = read_cloud(cloud, &ReadOptions::default())?;
        #[allow(clippy::cast_possible_truncation)]
        let points_in_world: Vec<[f32; 3]> = (0..loaded.cloud.len())
            .map(|i| loaded.cloud.point_in_frame(i).map(|v| v as f32))
            .collect();
        state.set_cloud(&points_in_world);
    }
    eprintln!("operator page at http://{}/", server.local_addr());
    // Serve until killed: there is nothing to save on the way out.
    loop {
        std::thread::park();
    }
}

/// `processing serve`'s live view: the operator page and the Foxglove
/// stream, both off by default.
#[derive(Args, Debug, Default)]
pub(crate) struct LiveArgs {
    /// Serve the operator page on this address while the pipeline runs
    /// (e.g. 127.0.0.1:8080; anything but loopback needs a token).
    #[arg(long, value_name = "ADDR")]
    operator: Option<SocketAddr>,
    /// Token every page request must carry (at least 16 of [A-Za-z0-9._~-]).
    #[arg(long, conflicts_with = "operator_token_file")]
    operator_token: Option<String>,
    /// Read the page's token from this file.
    #[arg(long)]
    operator_token_file: Option<PathBuf>,
    /// Inspection report directory the page serves (default: the output directory).
    #[arg(long)]
    report: Option<PathBuf>,
    /// Publish the live stream for the Foxglove app on this address
    /// (e.g. 127.0.0.1:8765; there is no authentication: loopback unless
    /// you mean otherwise).
    #[arg(long, value_name = "ADDR")]
    foxglove: Option<SocketAddr>,
    /// Design model, world frame, metres (.stl or .obj): shown, and coverage measured on it.
    #[arg(long, conflicts_with = "mission")]
    part: Option<PathBuf>,
    /// Mission file: its part, placed in the world as the mission says.
    #[arg(long)]
    mission: Option<PathBuf>,
    /// Scan plan: stations (progress per station) and the planned path.
    #[arg(long)]
    plan: Option<PathBuf>,
    /// Mission name shown on the page.
    #[arg(long, default_value = "mission")]
    mission_name: String,
    /// A station: NAME:STEPS, in mission order (repeatable; default: the
    /// plan's stations, or the whole mission as one).
    #[arg(long = "station", conflicts_with = "plan")]
    stations: Vec<String>,
}

/// The page server, the live thread and the Foxglove stream of a serve.
#[derive(Debug)]
pub(crate) struct LiveView {
    feed: LiveFeed,
    page: Option<OperatorServer>,
    foxglove: Option<FoxgloveStream>,
}

/// Station spans of a plan: the mission steps each station contributes
/// (rt-control runs every plan step but the scanner switches and station
/// markers as one mission step).
pub(crate) fn plan_spans(plan: &Plan) -> Vec<StationSpan> {
    let mut spans = Vec::new();
    let mut steps = 0u32;
    for s in plan.to_steps() {
        match s {
            PlanStep::StationEnd(id) => {
                spans.push(StationSpan {
                    name: format!("station {id}"),
                    steps: std::mem::take(&mut steps),
                });
            }
            PlanStep::ScannerOn | PlanStep::ScannerOff | PlanStep::StationStart(_) => {}
            _ => steps += 1,
        }
    }
    spans
}

impl LiveView {
    /// Starts what `args` ask for (the live thread always: it is cheap and
    /// keeps the counters for the systemd status line).
    /// `base_from_lidar` is the robot configuration's LiDAR mounting.
    pub(crate) fn start(args: &LiveArgs, out: &Path, base_from_lidar: [f64; 3]) -> Result<Self> {
        let part = match (&args.part, &args.mission) {
            (Some(p), _) => Some(Arc::new(TriangleMesh::read(p)?)),
            (None, Some(m)) => {
                let mission = Mission::load(m)?;
                Some(Arc::new(load_part(&mission, &m.display().to_string())?))
            }
            (None, None) => None,
        };
        let plan = args.plan.as_ref().map(Plan::load).transpose()?;
        let report_dir = args.report.clone().unwrap_or_else(|| out.to_path_buf());
        let state = LiveState::new();
        state.update(|s| s.mission.name.clone_from(&args.mission_name));
        let spans = match &plan {
            Some(plan) => plan_spans(plan),
            None => args
                .stations
                .iter()
                .map(|s| parse_station(s))
                .collect::<Result<Vec<_>>>()?,
        };
        state.set_stations(spans);
        state.refresh_stations();
        let page = match args.operator {
            Some(bind) => {
                let token = match &args.operator_token_file {
                    Some(f) => Some(
                        std::fs::read_to_string(f)
                            .with_context(|| format!("cannot read token file {}", f.display()))?
                            .trim()
                            .to_string(),
                    ),
                    None => args.operator_token.clone(),
                };
                std::fs::create_dir_all(&report_dir).with_context(|| {
                    format!("cannot create report directory {}", report_dir.display())
                })?;
                Some(
                    OperatorServer::builder()
                        .bind(bind)
                        .token(token)
                        .report_dir(&report_dir)
                        .commands(Some(mobiscan_shared::command::service_name()))
                        .state(state.clone())
                        .create()?,
                )
            }
            None => None,
        };
        let foxglove = match args.foxglove {
            Some(addr) => Some(FoxgloveStream::start(
                addr,
                Scene {
                    plan,
                    part: part.clone(),
                    report_dir: Some(report_dir),
                },
            )?),
            None => None,
        };
        let sinks = foxglove.iter().map(FoxgloveStream::sink).collect();
        let feed = LiveFeed::spawn(
            state,
            LiveOptions {
                part,
                // Nobody looks: no need for the robot's services.
                subscribe_robot: page.is_some() || foxglove.is_some(),
                base_from_lidar,
                ..LiveOptions::default()
            },
            sinks,
        )
        .context("operator live view")?;
        if let Some(p) = &page {
            eprintln!("operator page at http://{}/", p.local_addr());
        }
        if let Some(f) = &foxglove {
            eprintln!(
                "foxglove stream at ws://{}:{}",
                args.foxglove
                    .map_or_else(String::new, |a| a.ip().to_string()),
                f.port()
            );
        }
        Ok(Self {
            feed,
            page,
            foxglove,
        })
    }

    /// The live feed (frames, the running pipeline's counters).
    pub(crate) fn feed(&self) -> &LiveFeed {
        &self.feed
    }

    /// What is served, for the systemd status line.
    pub(crate) fn describe(&self) -> String {
        let mut parts = Vec::new();
        if let Some(p) = &self.page {
            parts.push(format!("page http://{}/", p.local_addr()));
        }
        if let Some(f) = &self.foxglove {
            parts.push(format!("foxglove port {}", f.port()));
        }
        parts.join(", ")
    }
}
