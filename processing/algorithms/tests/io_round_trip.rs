//! Property tests: whatever cloud is written reads back the same.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use mobiscan_algorithms::cloud::PointCloud;
use mobiscan_algorithms::io::{Encoding, ReadOptions, WriteOptions, read_cloud, write_cloud};
use proptest::prelude::*;

fn cloud_strategy() -> impl Strategy<Value = PointCloud> {
    let coord = prop_oneof![
        -1e3f32..1e3f32,
        Just(0.0f32),
        Just(-0.0f32),
        Just(f32::MIN_POSITIVE),
        Just(1e-30f32),
        Just(3.4e38f32),
    ];
    let origin = prop_oneof![
        Just([0.0f64; 3]),
        (-1e5f64..1e5, -1e5f64..1e5, -1e5f64..1e5).prop_map(|(a, b, c)| [
            a.round(),
            b.round(),
            c.round()
        ])
    ];
    (
        origin,
        prop::collection::vec([coord.clone(), coord.clone(), coord], 0..40),
        any::<bool>(),
        any::<bool>(),
    )
        .prop_map(|(origin, positions, with_normals, with_intensity)| {
            let n = positions.len();
            // Keep points representable after adding the origin.
            let positions: Vec<[f32; 3]> = if origin == [0.0; 3] {
                positions
            } else {
                positions
                    .into_iter()
                    .map(|p| p.map(|c| c.clamp(-1e3, 1e3)))
                    .collect()
            };
            let normals =
                with_normals.then(|| (0..n).map(|i| [i as f32 * 0.5, -1.0, 0.25]).collect());
            let intensities = with_intensity.then(|| (0..n).map(|i| i as f32 * 0.125).collect());
            PointCloud::try_from_parts(origin, positions, normals, intensities).unwrap()
        })
}

/// Binary bodies must round-trip bit for bit. Text must too while values
/// are small; once a text file's first point is large the reader keeps
/// offsets from a local origin (more precise than the f32 the cloud held),
/// so values then agree to f32 resolution of the largest coordinate.
fn equivalent(a: &PointCloud, b: &PointCloud, text: bool) -> bool {
    let scale = (0..a.len())
        .flat_map(|i| a.point_in_frame(i))
        .fold(0.0f64, |m, c| m.max(c.abs()));
    let exact = !text || (a.origin() == [0.0; 3] && scale < 64.0);
    let tolerance = if exact { 0.0 } else { scale * 2e-7 };
    a.len() == b.len()
        && (0..a.len()).all(|i| {
            let (p, q) = (a.point_in_frame(i), b.point_in_frame(i));
            (0..3).all(|k| (p[k] - q[k]).abs() <= tolerance)
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 128, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn written_clouds_read_back_unchanged(cloud in cloud_strategy()) {
        let dir = tempfile::tempdir().unwrap();
        for (ext, encoding) in [
            ("ply", Encoding::Ascii), ("ply", Encoding::Binary), ("ply", Encoding::BinaryBigEndian),
            ("pcd", Encoding::Ascii), ("pcd", Encoding::Binary), ("pcd", Encoding::Compressed),
            ("xyz", Encoding::Ascii), ("xyzn", Encoding::Ascii),
        ] {
            let path = dir.path().join(format!("c.{ext}"));
            write_cloud(&path, &cloud, &WriteOptions { encoding }).unwrap();
            let back = read_cloud(&path, &ReadOptions::default()).unwrap();
            let text = encoding == Encoding::Ascii || ext.starts_with("xyz");
            prop_assert!(equivalent(&cloud, &back.cloud, text), "{} {:?}", ext, encoding);
            if matches!(ext, "ply" | "pcd") {
                prop_assert_eq!(back.cloud.normals(), cloud.normals());
                prop_assert_eq!(back.cloud.intensities(), cloud.intensities());
            }
        }
    }
}

#[test]
fn a_failed_write_leaves_the_old_file_alone() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("keep.ply");
    std::fs::write(&path, b"previous contents").unwrap();
    // A directory of the same name as the temporary makes creation fail.
    let blocker = dir
        .path()
        .join(format!(".keep.ply.tmp-{}", std::process::id()));
    std::fs::create_dir(&blocker).unwrap();
    let cloud = PointCloud::from_positions(vec![[1.0, 2.0, 3.0]]);
    assert!(write_cloud(&path, &cloud, &WriteOptions::default()).is_err());
    assert_eq!(std::fs::read(&path).unwrap(), b"previous contents");
}
