//! `processing inspect CLOUD CAD --tolerance MM --report DIR`: compare a
//! measured cloud with its design model and write the inspection report.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;

use mobiscan_algorithms::inspect::report::write_report;
use mobiscan_algorithms::inspect::{InspectConfig, LengthUnit, inspect};
use mobiscan_algorithms::io::{ReadOptions, read_cloud};
use mobiscan_algorithms::mesh::TriangleMesh;

#[derive(Args, Debug)]
pub(crate) struct InspectArgs {
    /// Measured cloud (.ply, .pcd, .xyz).
    cloud: PathBuf,
    /// Design model (.stl or .obj).
    cad: PathBuf,
    /// Tolerance, ± millimetres.
    #[arg(long, allow_negative_numbers = true)]
    tolerance: f64,
    /// Length unit of both files.
    #[arg(long, default_value = "m", value_parser = ["m", "mm"])]
    units: String,
    /// Report directory (report.html, report.json, deviation.ply, figures).
    #[arg(long)]
    report: PathBuf,
    /// Share of points that must be within tolerance, overall and per section.
    #[arg(long, default_value_t = 0.997)]
    pass_fraction: f64,
    /// Sections along the part's longest axis.
    #[arg(long, default_value_t = 10)]
    sections: usize,
    /// Trust the cloud's pose (skip the global search over principal axes).
    #[arg(long)]
    local_fit: bool,
    /// Print report.json on stdout.
    #[arg(long)]
    json: bool,
}

pub(crate) fn run(args: &InspectArgs) -> Result<()> {
    let started = Instant::now();
    let unit: LengthUnit = args.units.parse().map_err(anyhow::Error::msg)?;
    let mut config = InspectConfig::with_tolerance_mm(args.tolerance);
    config.unit = unit;
    config.pass_fraction = args.pass_fraction;
    config.sections = args.sections;
    config.fit.global = !args.local_fit;
    let loaded = read_cloud(&args.cloud, &ReadOptions::default())?;
    let design = TriangleMesh::read(&args.cad)?;
    let inspection = inspect(&loaded.cloud, &design, &config).with_context(|| {
        format!(
            "cannot inspect {} against {}",
            args.cloud.display(),
            args.cad.display()
        )
    })?;
    let title = format!(
        "Inspection of {} against {}",
        args.cloud.file_name().map_or_else(
            || args.cloud.display().to_string(),
            |n| n.to_string_lossy().into_owned()
        ),
        args.cad.file_name().map_or_else(
            || args.cad.display().to_string(),
            |n| n.to_string_lossy().into_owned()
        )
    );
    write_report(&args.report, &inspection, &title)?;
    let r = &inspection.report;
    if args.json {
        let text = std::fs::read_to_string(args.report.join("report.json"))
            .context("cannot read back report.json")?;
        let mut value: serde_json::Value =
            serde_json::from_str(&text).context("cannot read back report.json")?;
        if let Some(o) = value.as_object_mut() {
            o.insert(
                "peak_rss_mib".into(),
                serde_json::json!(mobiscan_processing::memory::peak_rss_mib()),
            );
        }
        println!("{value}");
    }
    eprintln!(
        "{}: {} — coverage {:.1} %, deviation mean {:+.4} mm, σ {:.4} mm, RMS {:.4} mm, {:.2} % within ±{} mm ({:.1} s)",
        args.report.display(),
        if r.pass { "PASS" } else { "FAIL" },
        100.0 * r.coverage_fraction,
        r.deviation_mm.mean,
        r.deviation_mm.stddev,
        r.deviation_mm.rms,
        100.0 * r.within_tolerance_fraction,
        r.tolerance_mm,
        started.elapsed().as_secs_f64()
    );
    for w in &r.design_model.warnings {
        eprintln!("warning: {w}");
    }
    Ok(())
}
