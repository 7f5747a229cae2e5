//! `processing plan MISSION.yaml [--out PLAN.yaml] [--json]`: survey →
//! environment model → coverage sweeps → stations → tour → base paths;
//! writes the plan and prints the number of views, path length and
//! predicted coverage.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use serde_json::json;

use mobiscan_algorithms::plan::plan_mission;
use mobiscan_shared::mission::Mission;

#[derive(Args, Debug)]
pub(crate) struct PlanArgs {
    /// Mission file (YAML, see docs/planning.md).
    mission: PathBuf,
    /// Plan file to write (default: the mission's `outputs.plan`, relative to the mission file).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print one JSON object with the figures on stdout.
    #[arg(long)]
    json: bool,
}

pub(crate) fn run(args: &PlanArgs) -> Result<()> {
    let started = Instant::now();
    let file = args.mission.display().to_string();
    let mission = Mission::load(&args.mission)?;
    let outcome = plan_mission(&mission, &file)?;
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| mission.resolve(&mission.outputs.plan));
    let text = outcome.plan.to_yaml().context("serialising the plan")?;
    let header = format!(
        "# mobiscan scan plan for mission {:?} ({}); `rt-control run --plan` executes it.\n# Schema: docs/planning.md. Edited plans are validated on load.\n",
        mission.name, file
    );
    std::fs::write(&out, header + &text)
        .with_context(|| format!("{}: write failed", out.display()))?;
    let r = &outcome.report;
    let s = &outcome.plan.summary;
    if args.json {
        let mut value = serde_json::to_value(r).context("report to JSON")?;
        if let Some(map) = value.as_object_mut() {
            map.insert("plan".into(), json!(out.display().to_string()));
            map.insert("sweep_length_m".into(), json!(s.sweep_length_m));
            map.insert("seconds".into(), json!(started.elapsed().as_secs_f64()));
        }
        println!("{value}");
    } else {
        println!(
            "survey: {} LiDAR scans, grid {} free / {} occupied / {} part / {} unknown cells",
            r.survey_scans, r.grid_cells[0], r.grid_cells[1], r.grid_cells[2], r.grid_cells[3]
        );
        println!(
            "candidates: {} sweeps ({} reachable), {} stations",
            r.candidates, r.reachable_candidates, r.candidate_stations
        );
        println!("views: {}", r.views);
        println!("stations: {}", r.stations);
        println!("path length: {:.2} m", r.base_path_length_m);
        println!(
            "predicted coverage: {:.2} % (target {:.2} %, min overlap {:.0} %)",
            100.0 * r.predicted_coverage,
            100.0 * s.coverage_target,
            100.0 * r.min_view_overlap
        );
        for t in &outcome.plan.tracker_stations {
            println!(
                "tracker station {}: at ({:.2}, {:.2}, {:.2}), {} reference targets, predicted 1 sigma {:.1} um / {:.1} urad",
                t.id,
                t.position[0],
                t.position[1],
                t.position[2],
                t.targets.len(),
                1e6 * t.predicted_sigma_m,
                1e6 * t.predicted_sigma_rad
            );
        }
        if r.tracker_stations > 0 {
            println!(
                "tracker: {} stations, {} relocations",
                r.tracker_stations, r.tracker_relocations
            );
        }
        println!("predicted time: {:.0} s", r.predicted_time_s);
        println!("plan: {}", out.display());
    }
    Ok(())
}
