//! Registration of the real Stanford bunny range scans against their
//! published poses (`bun.conf`, convention in the data's SOURCE.md).
//!
//! Each trial moves the source scan by a seeded random rigid transform
//! (rotation uniform over all angles, translation up to 0.3 m, about its
//! centroid) and registers it to the target from scratch. A trial succeeds
//! when the result is within 0.5° and 1 mm of the ground truth, the
//! distance measured where the two transforms put the source's centroid
//! (the registration error itself, independent of where the scan's frame
//! origin happens to lie). The acceptance is ≥ 95 % of trials per pair.

mod common;

#[cfg(test)]
mod tests {
    use std::path::{Path, PathBuf};

    use crate::common::{self, processing};

    use mobiscan_algorithms::cloud::PointCloud;
    use mobiscan_algorithms::io::{ReadOptions, read_cloud};
    use mobiscan_algorithms::register::eval::{
        PoseError, about_center, centroid, parse_bun_conf, random_rigid, transformed,
    };
    use mobiscan_algorithms::register::transform::{Rigid, parse_matrix, to_matrix};
    use mobiscan_algorithms::register::{Method, RegisterConfig, Status, register};
    use mobiscan_shared::data::DataDir;

    const DEGREES: f64 = 0.5;
    const METRES: f64 = 0.001;

    struct Bunny {
        dir: PathBuf,
        poses: Vec<(String, Rigid)>,
    }

    impl Bunny {
        fn locate() -> Option<Self> {
            let dir = DataDir::locate().require("stanford_bunny_scans/bun.conf")?;
            let dir = dir.parent().unwrap().to_path_buf();
            let text = std::fs::read_to_string(dir.join("bun.conf")).unwrap();
            let poses = parse_bun_conf(&text).unwrap();
            Some(Self { dir, poses })
        }

        fn cloud(&self, name: &str) -> PointCloud {
            read_cloud(
                self.dir.join(format!("{name}.ply")),
                &ReadOptions::default(),
            )
            .unwrap()
            .cloud
        }

        fn path(&self, name: &str) -> PathBuf {
            self.dir.join(format!("{name}.ply"))
        }

        fn world_from(&self, name: &str) -> Rigid {
            let file = format!("{name}.ply");
            self.poses.iter().find(|(f, _)| *f == file).unwrap().1
        }

        /// Ground truth `tgt_from_src` = T_tgt⁻¹ T_src.
        fn truth(&self, src: &str, tgt: &str) -> Rigid {
            self.world_from(tgt).inverse() * self.world_from(src)
        }
    }

    /// Runs `trials` seeded trials of `src → tgt`; returns the successes
    /// and a line per failure.
    fn trials(
        bunny: &Bunny,
        src: &str,
        tgt: &str,
        trials: u64,
        method: Method,
    ) -> (usize, Vec<String>) {
        let source = bunny.cloud(src);
        let target = bunny.cloud(tgt);
        let truth = bunny.truth(src, tgt);
        let c = centroid(&source);
        let mut ok = 0;
        let mut failures = Vec::new();
        for trial in 0..trials {
            let seed = 1 + trial * 7919 + u64::from(src.as_bytes()[3]) * 131;
            let moved_by = about_center(&random_rigid(seed, 0.3), c);
            let moved = transformed(&source, &moved_by);
            let want = truth * moved_by.inverse();
            let config = RegisterConfig {
                method,
                seed: trial,
                ..RegisterConfig::default()
            };
            let result = register(&moved, &target, &config).unwrap();
            let error = PoseError::between(&result.target_from_source, &want, centroid(&moved));
            if result.status != Status::Failed && error.within(DEGREES, METRES) {
                ok += 1;
            } else {
                failures.push(format!(
                    "{src}->{tgt} trial {trial}: {:?} {:.3}° {:.3} mm ({:?})",
                    result.status,
                    error.rotation_deg,
                    error.displacement * 1e3,
                    result.failure
                ));
            }
        }
        (ok, failures)
    }

    fn check(pairs: &[(&str, &str)], count: u64, method: Method) {
        let Some(bunny) = Bunny::locate() else {
            return;
        };
        let mut report = Vec::new();
        for (src, tgt) in pairs {
            let (ok, failures) = trials(&bunny, src, tgt, count, method);
            #[allow(clippy::cast_precision_loss)]
            let share = ok as f64 / count as f64;
            report.push(format!("{src}->{tgt}: {ok}/{count}"));
            assert!(
                share >= 0.95,
                "{src}->{tgt}: {ok}/{count} within {DEGREES}° and {METRES} m\n{}",
                failures.join("\n")
            );
        }
        eprintln!("{method}: {}", report.join(", "));
    }

    /// The four pairs the issue names, 20 trials each (≥ 19 must succeed).
    #[test]
    fn named_pairs_recover_the_published_poses_with_rmfd() {
        check(
            &[
                ("bun000", "bun045"),
                ("bun045", "bun090"),
                ("bun270", "bun315"),
                ("bun315", "bun000"),
            ],
            20,
            Method::Rmfd,
        );
    }

    /// Further pairs with 35–90 % overlap, including the off-axis scans.
    #[test]
    fn other_pairs_recover_the_published_poses_with_rmfd() {
        check(
            &[
                ("bun090", "bun180"),
                ("bun180", "bun270"),
                ("chin", "bun000"),
                ("ear_back", "bun180"),
                ("top3", "bun045"),
                ("top2", "bun180"),
            ],
            10,
            Method::Rmfd,
        );
    }

    #[test]
    fn fpfh_baseline_recovers_the_named_pairs() {
        check(
            &[
                ("bun000", "bun045"),
                ("bun045", "bun090"),
                ("bun270", "bun315"),
                ("bun315", "bun000"),
            ],
            10,
            Method::Fpfh,
        );
    }

    /// The paper's descriptor, as written, does not register the bunny:
    /// it fails, visibly, rather than returning a wrong pose.
    #[test]
    fn the_papers_descriptor_fails_visibly() {
        let Some(bunny) = Bunny::locate() else {
            return;
        };
        let (ok, failures) = trials(&bunny, "bun000", "bun045", 5, Method::RmfdPaper);
        assert!(ok <= 1, "rmfd-paper unexpectedly registered {ok}/5");
        assert!(
            failures.iter().all(|f| f.contains("Failed")),
            "{failures:?}"
        );
    }

    /// A pair with 6 % overlap is refused, not registered wrongly.
    #[test]
    fn too_little_overlap_is_a_failure_not_a_pose() {
        let Some(bunny) = Bunny::locate() else {
            return;
        };
        let result = register(
            &bunny.cloud("top2"),
            &bunny.cloud("bun000"),
            &RegisterConfig::default(),
        )
        .unwrap();
        assert_eq!(result.status, Status::Failed, "{result:?}");
        assert!(result.failure.unwrap().contains("coarse registration"));
    }

    fn temp() -> tempfile::TempDir {
        tempfile::tempdir().unwrap()
    }

    fn read_transform(path: &Path) -> Rigid {
        parse_matrix(&std::fs::read_to_string(path).unwrap()).unwrap()
    }

    #[test]
    fn command_line_register_writes_the_transform_and_the_aligned_cloud() {
        let Some(bunny) = Bunny::locate() else {
            return;
        };
        let dir = temp();
        let t_out = dir.path().join("t.txt");
        let aligned = dir.path().join("aligned.ply");
        let json: serde_json::Value = common::json(
            processing()
                .args(["register"])
                .arg(bunny.path("bun000"))
                .arg(bunny.path("bun045"))
                .args(["--json", "--transform-out"])
                .arg(&t_out)
                .arg("--aligned-out")
                .arg(&aligned),
        );
        for key in [
            "transform",
            "fitness",
            "inlier_rmse",
            "iterations",
            "degenerate",
            "weak_directions",
            "seconds",
        ] {
            assert!(json.get(key).is_some(), "missing {key} in {json}");
        }
        assert_eq!(json["status"], "ok");
        assert_eq!(json["degenerate"], false);
        let truth = bunny.truth("bun000", "bun045");
        let written = read_transform(&t_out);
        let c = centroid(&bunny.cloud("bun000"));
        assert!(PoseError::between(&written, &truth, c).within(DEGREES, METRES));
        // The JSON transform is the file's, row-major.
        let m = to_matrix(&written);
        for r in 0..4 {
            for k in 0..4 {
                let v = json["transform"][r][k].as_f64().unwrap();
                assert!((v - m[r][k]).abs() < 1e-12);
            }
        }
        let moved = read_cloud(&aligned, &ReadOptions::default()).unwrap().cloud;
        assert_eq!(moved.len(), bunny.cloud("bun000").len());
        // --init from the written transform: ICP only, same answer.
        let json: serde_json::Value = common::json(
            processing()
                .args(["register"])
                .arg(bunny.path("bun000"))
                .arg(bunny.path("bun045"))
                .args(["--json", "--icp", "point", "--init"])
                .arg(&t_out),
        );
        assert!(json["coarse"].is_null());
        let m: Vec<Vec<f64>> = serde_json::from_value(json["transform"].clone()).unwrap();
        let rows: [[f64; 4]; 4] = std::array::from_fn(|r| std::array::from_fn(|k| m[r][k]));
        let t = mobiscan_algorithms::register::transform::from_matrix(&rows).unwrap();
        assert!(PoseError::between(&t, &truth, c).within(DEGREES, METRES));
    }

    /// A longer sweep: 50 trials per pair and method (run with
    /// `--ignored --nocapture`; prints the table `docs/registration.md`
    /// quotes). It checks the README's figures: rmfd and fpfh 50/50 on every
    /// pair, rmfd-paper 0/50 with every trial refused, never a wrong pose.
    /// Every pair and method is run and printed before the check, so one
    /// shortfall does not hide the rest of the table.
    #[test]
    #[ignore = "long: about 45 minutes on 2 cores"]
    fn sweep_all_methods() {
        let Some(bunny) = Bunny::locate() else {
            return;
        };
        let pairs = [
            ("bun000", "bun045"),
            ("bun045", "bun090"),
            ("bun270", "bun315"),
            ("bun315", "bun000"),
            ("bun090", "bun180"),
            ("bun180", "bun270"),
            ("chin", "bun000"),
            ("ear_back", "bun180"),
            ("top3", "bun045"),
            ("top2", "bun180"),
        ];
        let mut short = Vec::new();
        for method in [Method::Rmfd, Method::Fpfh, Method::RmfdPaper] {
            for (src, tgt) in pairs {
                let (ok, failures) = trials(&bunny, src, tgt, 50, method);
                println!("{method} {src}->{tgt}: {ok}/50");
                for f in failures.iter().take(3) {
                    println!("    {f}");
                }
                let as_claimed = if method == Method::RmfdPaper {
                    ok == 0 && failures.iter().all(|f| f.contains("Failed"))
                } else {
                    ok == 50
                };
                if !as_claimed {
                    short.push(format!("{method} {src}->{tgt}: {ok}/50"));
                }
            }
        }
        assert!(
            short.is_empty(),
            "not as the README states (rmfd, fpfh 50/50; rmfd-paper 0/50, all refused): {}",
            short.join(", ")
        );
    }
}
