//! Every real scan in the test data loads, and round-trips through every
//! format and encoding mobiscan writes.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use mobiscan_algorithms::cloud::PointCloud;
use mobiscan_algorithms::io::{Encoding, ReadOptions, WriteOptions, read_cloud, write_cloud};
use mobiscan_shared::data::DataDir;

const FILES: &[(&str, usize, u64)] = &[
    // (file, finite points, non-finite dropped)
    ("pcl_scenes/milk.pcd", 13_704, 0),
    ("pcl_scenes/office1.pcd", 254_456, 307_200 - 254_456),
    ("pcl_scenes/room_scan1.pcd", 112_586, 0),
    ("pcl_scenes/room_scan2.pcd", 112_624, 0),
    ("pcl_scenes/table_scene_lms400_downsampled.pcd", 41_049, 0),
    (
        "pcl_scenes/table_scene_mug_stereo_textured.pcd",
        209_280,
        307_200 - 209_280,
    ),
    ("stanford_bunny_scans/bun000.ply", 40_256, 0),
    ("stanford_bunny_scans/bun045.ply", 40_097, 0),
    ("stanford_bunny_scans/bun090.ply", 30_379, 0),
    ("stanford_bunny_scans/bun180.ply", 40_251, 0),
    ("stanford_bunny_scans/bun270.ply", 31_701, 0),
    ("stanford_bunny_scans/bun315.ply", 35_336, 0),
    ("stanford_bunny_scans/chin.ply", 37_738, 0),
    ("stanford_bunny_scans/ear_back.ply", 32_193, 0),
    ("stanford_bunny_scans/top2.ply", 38_298, 0),
    ("stanford_bunny_scans/top3.ply", 36_023, 0),
    ("stanford_bunny_scans/bun_zipper.ply", 35_947, 0),
    ("stanford_bunny_scans/bun_zipper_res2.ply", 8_171, 0),
];

fn same_points(a: &PointCloud, b: &PointCloud) -> bool {
    a.len() == b.len() && (0..a.len()).all(|i| a.point_in_frame(i) == b.point_in_frame(i))
}

#[test]
fn every_real_scan_loads_with_the_documented_counts() {
    let data = DataDir::locate();
    for &(file, points, dropped) in FILES {
        let Some(path) = data.require(file) else {
            continue;
        };
        let loaded = read_cloud(&path, &ReadOptions::default()).unwrap();
        assert_eq!(loaded.cloud.len(), points, "{file}");
        assert_eq!(loaded.dropped_non_finite, dropped, "{file}");
        assert!(
            loaded
                .cloud
                .positions()
                .iter()
                .flatten()
                .all(|c| c.is_finite())
        );
    }
}

#[test]
fn organized_clouds_report_their_shape() {
    let data = DataDir::locate();
    let Some(path) = data.require("pcl_scenes/office1.pcd") else {
        return;
    };
    let loaded = read_cloud(&path, &ReadOptions::default()).unwrap();
    assert_eq!(loaded.organized, Some((640, 480)));
}

#[test]
fn every_real_scan_round_trips_through_every_format() {
    let data = DataDir::locate();
    let dir = tempfile::tempdir().unwrap();
    let targets = [
        ("ply", Encoding::Ascii),
        ("ply", Encoding::Binary),
        ("ply", Encoding::BinaryBigEndian),
        ("pcd", Encoding::Ascii),
        ("pcd", Encoding::Binary),
        ("pcd", Encoding::Compressed),
        ("xyz", Encoding::Ascii),
    ];
    for &(file, _, _) in FILES {
        let Some(path) = data.require(file) else {
            continue;
        };
        let original = read_cloud(&path, &ReadOptions::default()).unwrap().cloud;
        for (ext, encoding) in targets {
            let out = dir.path().join(format!("round.{ext}"));
            write_cloud(&out, &original, &WriteOptions { encoding }).unwrap();
            let back = read_cloud(&out, &ReadOptions::default()).unwrap();
            assert!(
                same_points(&original, &back.cloud),
                "{file} via {ext} {encoding:?}"
            );
            assert_eq!(back.dropped_non_finite, 0);
            if ext != "xyz" {
                assert_eq!(
                    back.cloud.intensities().is_some(),
                    original.intensities().is_some(),
                    "{file} via {ext}"
                );
                assert_eq!(
                    back.cloud.intensities(),
                    original.intensities(),
                    "{file} via {ext}"
                );
            }
        }
    }
}
