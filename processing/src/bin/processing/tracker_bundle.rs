//! `processing tracker-bundle OBSERVATIONS NOMINALS`: tie the tracker
//! stations into one world frame by the reference targets each measured
//! (`mobiscan_algorithms::bundle`); with `--simulate`, first write a
//! simulated cell's two files.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use mobiscan_algorithms::bundle::{
    BundleOptions, MovedTarget, SimOptions, TrackerUncertainty, read_input, simulate, solve,
    write_input, write_solution_json,
};

#[derive(Args, Debug)]
pub(crate) struct TrackerBundleArgs {
    /// Observations, CSV: station,target,x_m,y_m,z_m (each target in that station's tracker frame).
    observations: PathBuf,
    /// Nominal target positions, CSV: target,x_m,y_m,z_m (world).
    nominals: PathBuf,
    /// First write both files for a simulated cell with this many tracker stations.
    #[arg(long)]
    simulate: Option<usize>,
    /// Seed for --simulate.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// With --simulate: move target T by DX,DY,DZ mm after station S (`T:S:DX,DY,DZ`).
    #[arg(long, value_name = "T:S:DX,DY,DZ")]
    move_target: Option<String>,
    /// Tracker 1σ across the beam, µm at 0 m (half the data sheet's k = 2 MPE).
    #[arg(long, default_value_t = 7.5)]
    transverse_um: f64,
    /// Tracker 1σ across the beam, growth, µm per m.
    #[arg(long, default_value_t = 3.0)]
    transverse_um_per_m: f64,
    /// Tracker 1σ along the beam (distance meter), µm at 0 m.
    #[arg(long, default_value_t = 5.0)]
    radial_um: f64,
    /// Tracker 1σ along the beam, growth, µm per m.
    #[arg(long, default_value_t = 0.25)]
    radial_um_per_m: f64,
    /// Leave out a target with a residual above this many σ.
    #[arg(long, default_value_t = 5.0)]
    outlier_sigma: f64,
    /// Write the solution (JSON) here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print the solution as one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

fn parse_move(text: &str) -> Result<MovedTarget> {
    let bad = || anyhow::anyhow!("--move-target `{text}`: expected T:S:DX,DY,DZ (mm)");
    let mut parts = text.splitn(3, ':');
    let target = parts.next().and_then(|v| v.parse().ok()).ok_or_else(bad)?;
    let after_station = parts.next().and_then(|v| v.parse().ok()).ok_or_else(bad)?;
    let offset: Vec<f64> = parts
        .next()
        .ok_or_else(bad)?
        .split(',')
        .map(|v| v.trim().parse::<f64>().map(|mm| mm * 1e-3))
        .collect::<Result<_, _>>()
        .map_err(|_| bad())?;
    let offset_m: [f64; 3] = offset.try_into().map_err(|_| bad())?;
    Ok(MovedTarget {
        target,
        after_station,
        offset_m,
    })
}

pub(crate) fn run(args: &TrackerBundleArgs) -> Result<()> {
    let uncertainty = TrackerUncertainty {
        radial_m: args.radial_um * 1e-6,
        radial_per_m: args.radial_um_per_m * 1e-6,
        transverse_m: args.transverse_um * 1e-6,
        transverse_per_m: args.transverse_um_per_m * 1e-6,
    };
    if let Some(stations) = args.simulate {
        let data = simulate(&SimOptions {
            seed: args.seed,
            stations,
            uncertainty,
            moved_target: args.move_target.as_deref().map(parse_move).transpose()?,
            ..SimOptions::default()
        })?;
        write_input(&data.input, &args.observations, &args.nominals)?;
    }
    let input = read_input(&args.observations, &args.nominals)?;
    let options = BundleOptions {
        uncertainty,
        outlier_sigma: args.outlier_sigma,
        ..BundleOptions::default()
    };
    let solution = solve(&input, &options)
        .with_context(|| format!("{}: the bundle failed", args.observations.display()))?;
    let summary = write_solution_json(&input, &solution);
    if let Some(out) = &args.out {
        std::fs::write(out, format!("{summary:#}\n"))
            .with_context(|| format!("{}: cannot write", out.display()))?;
    }
    if args.json {
        println!("{summary}");
        return Ok(());
    }
    eprintln!(
        "{} tracker stations, {} targets, {} observations; σ₀ {:.2} (redundancy {}); datum fit to nominals {:.2} mm RMS",
        input.stations.len(),
        input.targets.len(),
        input.observations.len(),
        solution.sigma0,
        solution.redundancy,
        solution.datum_rms_m * 1e3
    );
    for (s, name) in input.stations.iter().enumerate() {
        let p = solution.world_from_tracker[s].translation.vector;
        let (sm, sr) = solution.station_sigmas(s);
        eprintln!(
            "  {name}: at [{:.5}, {:.5}, {:.5}] m, 1σ vs {} {:.1} µm / {:.1} µrad",
            p.x,
            p.y,
            p.z,
            input.stations[0],
            sm * 1e6,
            sr * 1e6
        );
    }
    for &t in &solution.rejected_targets {
        eprintln!(
            "  left out: target `{}` (disagrees between stations: moved?)",
            input.targets[t].name
        );
    }
    Ok(())
}
