//! `processing calibrate-hand-eye DATA`: solve A X = X B for the tracker
//! marker on the flange; with `--simulate N`, first write simulated data.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use nalgebra::Isometry3;
use serde_json::{Value, json};

use mobiscan_algorithms::calib::{
    CalibData, SimOptions, SolveOptions, pose_difference, simulate, solve,
};

#[derive(Args, Debug)]
pub(crate) struct CalibrateHandEyeArgs {
    /// Calibration data (text: `pair` lines of base_from_flange and tracker_from_marker).
    data: PathBuf,
    /// First write DATA with this many simulated stations (seeded; truth included).
    #[arg(long)]
    simulate: Option<usize>,
    /// Seed for --simulate.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Tracker translation noise for --simulate, mm (1σ per axis).
    #[arg(long, default_value_t = 0.05)]
    noise_mm: f64,
    /// Tracker rotation noise for --simulate, mrad (1σ per axis).
    #[arg(long, default_value_t = 0.1)]
    noise_mrad: f64,
    /// Closed form only (no nonlinear refinement).
    #[arg(long)]
    closed_form_only: bool,
    /// Print one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

fn pose_json(iso: &Isometry3<f64>) -> Value {
    let t = iso.translation.vector;
    let (r, p, y) = iso.rotation.euler_angles();
    let q = iso.rotation.coords;
    json!({
        "translation_m": [t.x, t.y, t.z],
        "quaternion_xyzw": [q.x, q.y, q.z, q.w],
        "xyz_rpy": [t.x, t.y, t.z, r, p, y],
    })
}

pub(crate) fn run(args: &CalibrateHandEyeArgs) -> Result<()> {
    if let Some(stations) = args.simulate {
        let data = simulate(&SimOptions {
            seed: args.seed,
            stations,
            tracker_noise_m: args.noise_mm * 1e-3,
            tracker_noise_rad: args.noise_mrad * 1e-3,
            ..SimOptions::default()
        })
        .map_err(anyhow::Error::msg)?;
        std::fs::write(&args.data, data.to_text())
            .with_context(|| format!("{}: cannot write", args.data.display()))?;
    }
    let name = args.data.display().to_string();
    let text =
        std::fs::read_to_string(&args.data).with_context(|| format!("{name}: cannot read"))?;
    let data = CalibData::parse(&text, &name)?;
    let options = SolveOptions {
        closed_form_only: args.closed_form_only,
        ..SolveOptions::default()
    };
    let started = std::time::Instant::now();
    let result =
        solve(&data.pairs, &options).with_context(|| format!("{name}: calibration failed"))?;
    let seconds = started.elapsed().as_secs_f64();
    let marker_from_scanner = data
        .flange_from_scanner
        .map(|f| result.flange_from_marker.inverse() * f);
    let error = |estimate: &Isometry3<f64>| {
        data.truth_flange_from_marker.map(|truth| {
            let (rot, trans) = pose_difference(estimate, &truth);
            json!({"rotation_mrad": rot * 1e3, "translation_mm": trans * 1e3})
        })
    };
    let summary = json!({
        "data": args.data,
        "stations": data.pairs.len(),
        "method": if args.closed_form_only { "park-martin" } else { "park-martin + levenberg-marquardt" },
        "flange_from_marker": pose_json(&result.flange_from_marker),
        "marker_from_scanner": marker_from_scanner.as_ref().map(pose_json),
        "base_from_tracker": pose_json(&result.base_from_tracker),
        "closed_form": pose_json(&result.closed_form),
        "rms_translation_mm": result.rms_translation_m * 1e3,
        "rms_rotation_mrad": result.rms_rotation_rad * 1e3,
        "iterations": result.iterations,
        "axis_singular_values": result.axis_singular_values,
        "error_vs_truth": error(&result.flange_from_marker),
        "closed_form_error_vs_truth": error(&result.closed_form),
        "base_from_tracker_error_vs_truth": data.truth_base_from_tracker.map(|truth| {
            let (rot, trans) = pose_difference(&result.base_from_tracker, &truth);
            json!({"rotation_mrad": rot * 1e3, "translation_mm": trans * 1e3})
        }),
        "seconds": seconds,
    });
    if args.json {
        println!("{summary}");
    } else {
        let t = result.flange_from_marker.translation.vector;
        eprintln!(
            "{name}: {} stations; flange_from_marker t = [{:.5}, {:.5}, {:.5}] m; residual rms {:.4} mm / {:.4} mrad{}",
            data.pairs.len(),
            t.x,
            t.y,
            t.z,
            result.rms_translation_m * 1e3,
            result.rms_rotation_rad * 1e3,
            summary["error_vs_truth"]
                .as_object()
                .map(|e| format!(
                    "; error vs truth {:.4} mm / {:.4} mrad",
                    e["translation_mm"].as_f64().unwrap_or(f64::NAN),
                    e["rotation_mrad"].as_f64().unwrap_or(f64::NAN)
                ))
                .unwrap_or_default()
        );
        if let Some(m) = marker_from_scanner {
            let (r, p, y) = m.rotation.euler_angles();
            let t = m.translation.vector;
            eprintln!(
                "sensors.marker_from_scanner: [{:.6}, {:.6}, {:.6}, {:.6}, {:.6}, {:.6}]",
                t.x, t.y, t.z, r, p, y
            );
        }
    }
    Ok(())
}
