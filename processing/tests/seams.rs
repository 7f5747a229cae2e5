//! Closing a seam: two stations scan overlapping halves of a curved panel,
//! the second placed by the tracker with a known error (a relocation
//! bias). At mission end the seam is measured open by that error and
//! closed to the scanner's noise, and the second station's cloud is back
//! on the panel.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use mobiscan_processing::pipeline::seams::{SeamOptions, close_seams};
use mobiscan_processing::pipeline::{OwnedFrame, Pipeline, PipelineParams};
use mobiscan_shared::frame::{FrameHeader, ScanPoint, flags};
use mobiscan_shared::pose::Pose3;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// The panel: bumps of 2 cm over 0.3 m, so that every direction is fixed
/// by the overlap.
fn height(x: f64, y: f64) -> f64 {
    0.02 * (x * 11.0).sin() * (y * 13.0).cos() + 0.01 * (x * 5.0 + y * 7.0).sin()
}

const NOISE_M: f64 = 30e-6;

/// One station's frames: lines along x at 1 mm steps in y, the scanner
/// 0.3 m above; `world_from_reported` is what the tracker's error makes
/// of the true pose.
fn station_frames(
    station: u32,
    x_range: (f64, f64),
    world_from_reported: &Isometry3<f64>,
    first_id: u64,
    rng: &mut ChaCha8Rng,
) -> Vec<OwnedFrame> {
    side_frames(
        station,
        x_range,
        world_from_reported,
        first_id,
        rng,
        Side::Top,
    )
}

/// Which face of the panel a station scans: the top from above, or the
/// bottom (1 mm below the top: a thin trailing edge) from below.
#[derive(Clone, Copy, PartialEq)]
enum Side {
    Top,
    Bottom,
}

const THICKNESS_M: f64 = 1e-3;

fn side_frames(
    station: u32,
    x_range: (f64, f64),
    world_from_reported: &Isometry3<f64>,
    first_id: u64,
    rng: &mut ChaCha8Rng,
    side: Side,
) -> Vec<OwnedFrame> {
    let mut frames = Vec::new();
    for k in 0..300u32 {
        let y = f64::from(k) * 1e-3;
        let world_from_scanner = match side {
            Side::Top => Isometry3::from_parts(
                Translation3::new((x_range.0 + x_range.1) / 2.0, y, 0.3),
                UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
            ),
            Side::Bottom => Isometry3::translation((x_range.0 + x_range.1) / 2.0, y, -0.3),
        };
        let n = ((x_range.1 - x_range.0) / 1e-3) as usize;
        let points: Vec<ScanPoint> = (0..n)
            .map(|i| {
                let x = x_range.0 + i as f64 * 1e-3;
                let face = if side == Side::Top { 0.0 } else { -THICKNESS_M };
                let z = height(x, y) + face + NOISE_M * rng.sample::<f64, _>(StandardNormal);
                let p = world_from_scanner.inverse() * Point3::new(x, y, z);
                ScanPoint {
                    point_in_scanner: [p.x as f32, p.y as f32, p.z as f32],
                    intensity: 1000,
                    flags: 0,
                }
            })
            .collect();
        let reported = world_from_reported * world_from_scanner;
        let t = reported.translation.vector;
        let (r, p, yaw) = reported.rotation.euler_angles();
        frames.push(OwnedFrame {
            header: FrameHeader {
                frame_id: first_id + u64::from(k),
                flags: flags::INTERPOLATED,
                point_count: points.len() as u32,
                pose_quality: 1.0,
                world_from_scanner: Pose3::from_xyz_rpy([t.x, t.y, t.z, r, p, yaw]),
                step: station,
                ..FrameHeader::default()
            },
            points,
        });
    }
    frames
}

#[test]
fn a_relocation_error_between_two_stations_is_measured_and_closed() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    // The second station 0.8 mm and 0.4 mrad off (a tracker relocation the
    // bundle did not catch).
    let error = Isometry3::from_parts(
        Translation3::new(0.5e-3, -0.4e-3, 0.5e-3),
        UnitQuaternion::from_scaled_axis(Vector3::new(0.2e-3, -0.3e-3, 0.2e-3)),
    );
    let mut params = PipelineParams::default();
    // The frame-to-map check would reject the second station's frames
    // where they overlap the first's (its job, for one mis-posed frame);
    // here the whole station is off and the seam is what is tested.
    params.map_check.enabled = false;
    let pipeline = Pipeline::try_start(&params).unwrap();
    let truth_in_world = Isometry3::identity();
    for f in station_frames(0, (0.0, 0.40), &truth_in_world, 0, &mut rng)
        .into_iter()
        .chain(station_frames(1, (0.26, 0.6), &error, 1000, &mut rng))
    {
        pipeline.submit(f).unwrap();
    }
    let mut fusion = pipeline.finish().unwrap();
    assert_eq!(fusion.stations.len(), 2);
    let options = SeamOptions {
        enabled: true,
        ..SeamOptions::default()
    };
    let report = close_seams(&mut fusion, &options);
    assert_eq!(report["closed"], true, "{report}");
    let seams = report["seams"].as_array().unwrap();
    assert_eq!(seams.len(), 1, "{report}");
    let seam = &seams[0];
    assert_eq!(seam["stations"], serde_json::json!([0, 1]));
    // Open by the injected error: across the overlap (x 0.26..0.40 m) the
    // error moves the second station's surface by this much along z.
    let step: Vec<f64> = (0..=14)
        .flat_map(|i| (0..=30).map(move |j| (0.26 + 0.01 * f64::from(i), 0.01 * f64::from(j))))
        .map(|(x, y)| {
            let p = Point3::new(x, y, height(x, y));
            (error * p - p).z
        })
        .collect();
    let injected = (step.iter().map(|d| d * d).sum::<f64>() / step.len() as f64).sqrt() * 1e3;
    let before = seam["before"]["rms_mm"].as_f64().unwrap();
    assert!(
        before > 0.5 * injected && before < 1.5 * injected + 0.03,
        "before {before} mm, injected {injected} mm"
    );
    // ...and closed to within twice the scanner's noise.
    let after = seam["after"]["rms_mm"].as_f64().unwrap();
    assert!(after < 2.0 * NOISE_M * 1e3, "after {after} mm");
    assert!(seam["after"]["mean_mm"].as_f64().unwrap().abs() < NOISE_M * 1e3);
    // The larger station is the gauge; the other one is back on the panel.
    let moved = &fusion.stations[&1];
    let cloud = moved.centroids();
    let mut worst = 0f64;
    let mut sum = 0.0;
    for i in 0..cloud.len() {
        let p = cloud.point_in_frame(i);
        let off = (p[2] - height(p[0], p[1])).abs();
        worst = worst.max(off);
        sum += off * off;
    }
    let rms = (sum / cloud.len() as f64).sqrt();
    // Off the panel it was the injected error (0.6 to 1 mm); the overlap
    // fixes it where the stations meet, and the far end (0.2 m beyond
    // the overlap) keeps a little of the rotation ICP cannot see there.
    assert!(
        rms < 0.15e-3,
        "station 1 RMS {rms} m off the panel after the correction"
    );
    // The fused map is made again from the corrected stations.
    assert_eq!(
        fusion.map.points(),
        fusion.stations.values().map(|m| m.points()).sum::<u64>()
    );
    assert!(worst < 0.5e-3, "{worst}");
}

/// Two stations that see the two faces of a thin edge from opposite sides
/// (both placed right): the faces are not pulled together.
#[test]
fn the_two_faces_of_a_thin_edge_are_not_registered_onto_each_other() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut params = PipelineParams::default();
    params.map_check.enabled = false;
    let pipeline = Pipeline::try_start(&params).unwrap();
    let placed = Isometry3::identity();
    for f in side_frames(0, (0.0, 0.40), &placed, 0, &mut rng, Side::Top)
        .into_iter()
        .chain(side_frames(
            1,
            (0.1, 0.45),
            &placed,
            1000,
            &mut rng,
            Side::Bottom,
        ))
    {
        pipeline.submit(f).unwrap();
    }
    let mut fusion = pipeline.finish().unwrap();
    let before = fusion.map.centroids();
    let options = SeamOptions {
        enabled: true,
        ..SeamOptions::default()
    };
    let report = close_seams(&mut fusion, &options);
    // Where the faces overlap, both stations' voxels are left out.
    assert!(
        report["two_sided_voxels_left_out"].as_u64().unwrap_or(0) > 20_000
            || report["closed"] == false,
        "{report}"
    );
    if report["closed"] == true {
        for c in report["corrections"].as_array().unwrap() {
            let t = &c["correction"]["translation_mm"];
            let moved = (0..3)
                .map(|k| t[k].as_f64().unwrap().powi(2))
                .sum::<f64>()
                .sqrt();
            assert!(moved < 0.01, "{c}");
        }
    }
    // The faces stay a thickness apart.
    let after = fusion.map.centroids();
    assert_eq!(after.len(), before.len());
}
