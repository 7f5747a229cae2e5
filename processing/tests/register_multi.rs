//! Multi-view registration of all ten Stanford bunny scans, each moved by a
//! seeded random rigid transform, against the published poses; and the
//! `register-multi` command line.

mod common;

#[cfg(test)]
mod tests {
    use crate::common::{self, processing};

    use mobiscan_algorithms::cloud::PointCloud;
    use mobiscan_algorithms::io::{ReadOptions, read_cloud};
    use mobiscan_algorithms::register::eval::{
        PoseError, about_center, centroid, parse_bun_conf, random_rigid, transformed,
    };
    use mobiscan_algorithms::register::multi::{MultiConfig, register_multi};
    use mobiscan_algorithms::register::transform::{Rigid, parse_matrix};
    use mobiscan_shared::data::DataDir;

    const VIEWS: [&str; 10] = [
        "bun000", "bun045", "bun090", "bun180", "bun270", "bun315", "chin", "ear_back", "top2",
        "top3",
    ];

    #[test]
    fn all_ten_scans_recover_every_published_pose() {
        let Some(conf) = DataDir::locate().require("stanford_bunny_scans/bun.conf") else {
            return;
        };
        let dir = conf.parent().unwrap();
        let poses = parse_bun_conf(&std::fs::read_to_string(&conf).unwrap()).unwrap();
        let world_from = |name: &str| {
            let file = format!("{name}.ply");
            poses.iter().find(|(f, _)| *f == file).unwrap().1
        };
        let mut views: Vec<PointCloud> = Vec::new();
        let mut truths: Vec<Rigid> = Vec::new();
        for (k, name) in VIEWS.iter().enumerate() {
            let cloud = read_cloud(dir.join(format!("{name}.ply")), &ReadOptions::default())
                .unwrap()
                .cloud;
            // Every view but the reference is moved arbitrarily.
            let moved_by = if k == 0 {
                Rigid::identity()
            } else {
                about_center(&random_rigid(k as u64 * 31 + 5, 0.3), centroid(&cloud))
            };
            views.push(transformed(&cloud, &moved_by));
            truths.push(world_from(name) * moved_by.inverse());
        }
        let result = register_multi(&views, &MultiConfig::default()).unwrap();
        let reference = truths[0];
        let mut lines = Vec::new();
        let mut bad = Vec::new();
        for (k, name) in VIEWS.iter().enumerate() {
            let want = reference.inverse() * truths[k];
            let got = result.world_from_view[k].unwrap_or_else(|| panic!("{name} was not placed"));
            let e = PoseError::between(&got, &want, centroid(&views[k]));
            lines.push(format!(
                "{name}: {:.3}° {:.3} mm",
                e.rotation_deg,
                e.displacement * 1e3
            ));
            if !e.within(0.5, 0.001) {
                bad.push(name);
            }
        }
        eprintln!("{}", lines.join("\n"));
        assert!(
            bad.is_empty(),
            "outside 0.5° / 1 mm: {bad:?}\n{}",
            lines.join("\n")
        );
        assert!(result.edges.iter().filter(|e| e.used).count() >= 9);
    }

    /// Views already placed in one frame (as a tracked mission's stations
    /// are), three of them off by a small "tracking error": the in-place
    /// mode finds each view's correction, and leaves well-placed ones
    /// where they are.
    #[test]
    fn in_place_views_get_their_tracking_corrections() {
        let Some(conf) = DataDir::locate().require("stanford_bunny_scans/bun.conf") else {
            return;
        };
        let dir = conf.parent().unwrap();
        let poses = parse_bun_conf(&std::fs::read_to_string(&conf).unwrap()).unwrap();
        let names = ["bun000", "bun045", "bun090", "bun270", "bun315", "chin"];
        let mut views = Vec::new();
        let mut errors = Vec::new();
        for (k, name) in names.iter().enumerate() {
            let file = format!("{name}.ply");
            let world_from_scan = poses.iter().find(|(f, _)| *f == file).unwrap().1;
            let scan = read_cloud(dir.join(&file), &ReadOptions::default())
                .unwrap()
                .cloud;
            let placed = transformed(&scan, &world_from_scan);
            // About 0.3° and 1 mm at the centroid for every other view.
            let error = if k % 2 == 1 {
                let s = k as f64;
                let small = Rigid::from_parts(
                    nalgebra::Translation3::new(0.0006, -0.0005 * s / 3.0, 0.0004),
                    nalgebra::UnitQuaternion::from_euler_angles(0.003, -0.002, 0.001 * s),
                );
                about_center(&small, centroid(&placed))
            } else {
                Rigid::identity()
            };
            views.push(transformed(&placed, &error));
            errors.push(error);
        }
        let config = MultiConfig {
            in_place: true,
            ..MultiConfig::default()
        };
        // The published poses are good to about 0.1°, so the reference is
        // the same registration of the views without the added errors.
        let exact: Vec<PointCloud> = views
            .iter()
            .zip(&errors)
            .map(|(v, e)| transformed(v, &e.inverse()))
            .collect();
        let baseline = register_multi(&exact, &config).unwrap();
        let result = register_multi(&views, &config).unwrap();
        let mut lines = Vec::new();
        for (k, name) in names.iter().enumerate() {
            let got = result.world_from_view[k].unwrap_or_else(|| panic!("{name} was not placed"));
            let base = baseline.world_from_view[k].unwrap();
            // The correction undoes the added error on top of the baseline's.
            let want = base * errors[k].inverse();
            let e = PoseError::between(&got, &want, centroid(&views[k]));
            let added = PoseError::between(&errors[k], &Rigid::identity(), centroid(&views[k]));
            lines.push(format!(
                "{name}: added {:.3}° {:.3} mm, left {:.4}° {:.4} mm",
                added.rotation_deg,
                added.displacement * 1e3,
                e.rotation_deg,
                e.displacement * 1e3
            ));
            assert!(e.within(0.02, 0.00005), "{}", lines.join("\n"));
        }
        eprintln!("{}", lines.join("\n"));
        assert!(result.edges.iter().any(|e| e.used && e.stage == "refine"));
        assert!(result.edges.iter().all(|e| e.stage != "coarse"));
    }

    #[test]
    fn command_line_writes_poses_and_the_merged_cloud() {
        let Some(conf) = DataDir::locate().require("stanford_bunny_scans/bun.conf") else {
            return;
        };
        let dir = conf.parent().unwrap();
        let out = tempfile::tempdir().unwrap();
        let names = ["bun000", "bun045", "bun315"];
        let json: serde_json::Value = common::json(
            processing()
                .arg("register-multi")
                .args(names.iter().map(|n| dir.join(format!("{n}.ply"))))
                .arg("--out")
                .arg(out.path())
                .arg("--json"),
        );
        assert_eq!(json["views"].as_array().unwrap().len(), 3);
        let poses = parse_bun_conf(&std::fs::read_to_string(&conf).unwrap()).unwrap();
        let world_from = |name: &str| {
            let file = format!("{name}.ply");
            poses.iter().find(|(f, _)| *f == file).unwrap().1
        };
        for (k, name) in names.iter().enumerate() {
            let file = out.path().join(format!("{k:02}_{name}.txt"));
            let pose = parse_matrix(&std::fs::read_to_string(&file).unwrap()).unwrap();
            let cloud = read_cloud(dir.join(format!("{name}.ply")), &ReadOptions::default())
                .unwrap()
                .cloud;
            let e = PoseError::between(&pose, &world_from(name), centroid(&cloud));
            assert!(e.within(0.5, 0.001), "{name}: {e:?}");
        }
        let merged = read_cloud(out.path().join("merged.ply"), &ReadOptions::default())
            .unwrap()
            .cloud;
        assert!(merged.len() > 100_000);
        assert!(out.path().join("poses.json").exists());
    }
}
