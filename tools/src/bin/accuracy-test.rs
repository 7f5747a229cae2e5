//! `accuracy-test`: the scanner chain's accuracy self-test in the spirit of
//! VDI/VDE 2634 parts 2 and 3, on simulated artefacts (a sphere, a ball
//! bar in seven directions, a plate) with known noise.
//!
//! ```text
//! accuracy-test [--sigma-um 10] [--points 40000] [--sphere-positions 3] [--outliers] [--json]
//! ```
//!
//! Prints a markdown table of P_F, P_S, SD and F next to the simulated noise
//! and what that noise alone gives (P_F and F ≈ 5.9 σ after trimming 0.3 %
//! of the points; P_S and SD ≈ 0), or with `--json` one JSON object.

use anyhow::{Context, Result};
use clap::Parser;

use mobiscan_algorithms::inspect::artefacts::{
    AccuracyConfig, AccuracyReport, ArtefactFigure, run_accuracy_test,
};

#[derive(Parser, Debug)]
#[command(about = "Accuracy self-test on simulated artefacts (VDI/VDE 2634-2/3 style)")]
struct Args {
    /// Range noise σ of the simulated scanner, micrometres.
    #[arg(long, default_value_t = 10.0)]
    sigma_um: f64,
    /// About how many surface points per artefact scan.
    #[arg(long, default_value_t = 40_000)]
    points: usize,
    /// Positions of the probing sphere.
    #[arg(long, default_value_t = 3)]
    sphere_positions: usize,
    /// Sphere diameter, mm.
    #[arg(long, default_value_t = 25.0)]
    sphere_diameter_mm: f64,
    /// Ball-bar centre distance, mm.
    #[arg(long, default_value_t = 300.0)]
    ball_bar_mm: f64,
    /// Add the scanner's outliers and remove them with the automatic SOR.
    #[arg(long)]
    outliers: bool,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,
}

fn main() -> Result<()> {
    let args = Args::parse();
    let config = AccuracyConfig {
        noise_sigma: args.sigma_um * 1e-6,
        sphere_diameter: args.sphere_diameter_mm * 1e-3,
        ball_bar_length: args.ball_bar_mm * 1e-3,
        points: args.points,
        sphere_positions: args.sphere_positions,
        outliers: args.outliers,
        seed: args.seed,
        ..AccuracyConfig::default()
    };
    let started = std::time::Instant::now();
    let report = run_accuracy_test(&config).context("accuracy self-test failed")?;
    let seconds = started.elapsed().as_secs_f64();
    if args.json {
        let mut value = serde_json::to_value(&report).context("cannot encode the report")?;
        if let Some(object) = value.as_object_mut() {
            object.insert("seconds".into(), seconds.into());
            object.insert(
                "worst_mm".into(),
                serde_json::json!({
                    "probing_form": AccuracyReport::worst(&report.probing_form),
                    "probing_size": AccuracyReport::worst(&report.probing_size),
                    "sphere_spacing": AccuracyReport::worst(&report.sphere_spacing),
                    "flatness": AccuracyReport::worst(&report.flatness),
                }),
            );
        }
        println!("{value}");
        return Ok(());
    }
    let sigma = report.noise_sigma_mm;
    println!(
        "Simulated range noise σ = {:.4} mm; {}; {:.0} points per scan; trimmed {:.1} %.\n",
        sigma,
        if args.outliers {
            format!(
                "outliers on ({} injected, {} removed by the automatic SOR)",
                report.outliers_injected, report.outliers_removed
            )
        } else {
            "no outliers".to_string()
        },
        args.points as f64,
        100.0 * config.trim_share
    );
    println!("| figure | artefact, position | value (mm) | value / σ | noise alone gives |");
    println!("| --- | --- | ---: | ---: | ---: |");
    let rows = |name: &str, figures: &[ArtefactFigure], expected: &str| {
        for f in figures {
            println!(
                "| {name} | {} | {:+.5} | {:+.2} | {expected} |",
                f.label,
                f.value_mm,
                f.value_mm / sigma
            );
        }
    };
    let form = format!("{:.5} (5.94 σ)", report.expected_form_mm);
    rows("P_F", &report.probing_form, &form);
    rows("P_S", &report.probing_size, "≈ 0");
    rows("SD", &report.sphere_spacing, "≈ 0");
    rows("F", &report.flatness, &form);
    println!(
        "\nWorst: P_F {:.5} mm, |P_S| {:.5} mm, |SD| {:.5} mm, F {:.5} mm ({seconds:.1} s)",
        AccuracyReport::worst(&report.probing_form),
        AccuracyReport::worst(&report.probing_size),
        AccuracyReport::worst(&report.sphere_spacing),
        AccuracyReport::worst(&report.flatness)
    );
    Ok(())
}
