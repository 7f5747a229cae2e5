//! `processing operator --report DIR [--bind ADDR] [--token T]`: the
//! operator page on its own, for a finished report (and the live mission
//! status from rt-control when `--commands` is given).

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;

use mobiscan_processing::io::{ReadOptions, read_cloud};
use mobiscan_processing::mesh::{read_obj, read_stl};
use mobiscan_processing::operator::{OperatorServer, StationSpan};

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
        let is_obj = part
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("obj"));
        let mesh = if is_obj {
            read_obj(part)?
        } else {
            read_stl(part)?
        };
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
