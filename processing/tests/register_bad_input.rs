//! Registration on bad input: a clear error or a result flagged failed or
//! degenerate, never a panic or a silent identity.

#[cfg(test)]
mod tests {
    use std::process::Command;

    use mobiscan_algorithms::cloud::PointCloud;
    use mobiscan_algorithms::io::{WriteOptions, write_cloud};
    use mobiscan_algorithms::register::eval::{about_center, centroid, random_rigid, transformed};
    use mobiscan_algorithms::register::multi::{MultiConfig, register_multi};
    use mobiscan_algorithms::register::{RegisterConfig, RegisterError, Status, register};

    fn bumpy(n: usize, offset: f32) -> PointCloud {
        PointCloud::from_positions(
            (0..n * n)
                .map(|i| {
                    let (x, y) = ((i % n) as f32 / n as f32, (i / n) as f32 / n as f32);
                    let z = 0.05 * (7.0 * x).sin() * (5.0 * y).cos() + 0.03 * (13.0 * x * y).sin();
                    [x + offset, y, z]
                })
                .collect(),
        )
    }

    #[test]
    fn empty_single_point_collinear_and_nan_clouds_are_errors() {
        let good = bumpy(60, 0.0);
        let config = RegisterConfig::default();
        let empty = PointCloud::new();
        assert_eq!(
            register(&empty, &good, &config).unwrap_err(),
            RegisterError::Empty("source")
        );
        assert_eq!(
            register(&good, &empty, &config).unwrap_err(),
            RegisterError::Empty("target")
        );
        let one = PointCloud::from_positions(vec![[1.0, 2.0, 3.0]]);
        assert!(matches!(
            register(&one, &good, &config).unwrap_err(),
            RegisterError::TooFewPoints {
                which: "source",
                points: 1
            }
        ));
        let line =
            PointCloud::from_positions((0..500).map(|i| [i as f32 * 0.01, 0.0, 0.0]).collect());
        assert_eq!(
            register(&line, &good, &config).unwrap_err(),
            RegisterError::Collinear("source")
        );
        let same = PointCloud::from_positions(vec![[1.0; 3]; 100]);
        assert_eq!(
            register(&good, &same, &config).unwrap_err(),
            RegisterError::Collinear("target")
        );
        let mut nan = good.positions().to_vec();
        nan[17][1] = f32::NAN;
        assert_eq!(
            register(&PointCloud::from_positions(nan), &good, &config).unwrap_err(),
            RegisterError::NonFinite {
                which: "source",
                index: 17
            }
        );
        let mut bad_init = config;
        bad_init.initial = Some(nalgebra::Isometry3::translation(f64::NAN, 0.0, 0.0));
        assert!(matches!(
            register(&good, &good, &bad_init).unwrap_err(),
            RegisterError::NonFiniteInput(_)
        ));
    }

    #[test]
    fn a_plane_is_refused_or_flagged_degenerate_never_silently_registered() {
        let plane = |shift: f32| {
            PointCloud::from_positions(
                (0..10_000)
                    .map(|i| {
                        [
                            (i % 100) as f32 * 0.01 + shift,
                            (i / 100) as f32 * 0.01,
                            0.0,
                        ]
                    })
                    .collect(),
            )
        };
        let result = register(&plane(0.3), &plane(0.0), &RegisterConfig::default()).unwrap();
        match result.status {
            Status::Failed => assert!(result.failure.is_some()),
            Status::Degenerate => {
                let d = result.degeneracy.unwrap();
                // Two in-plane slides and the spin about the normal.
                assert_eq!(d.weak.len(), 3, "{d:?}");
            }
            Status::Ok => panic!("a plane registered as well constrained: {result:?}"),
        }
        // From an initial guess ICP runs, and must say the plane leaves
        // three directions free.
        let config = RegisterConfig {
            initial: Some(nalgebra::Isometry3::translation(-0.29, 0.01, 0.001)),
            ..RegisterConfig::default()
        };
        let result = register(&plane(0.3), &plane(0.0), &config).unwrap();
        assert_eq!(result.status, Status::Degenerate);
        assert_eq!(result.degeneracy.unwrap().weak.len(), 3);
    }

    #[test]
    fn clouds_that_do_not_overlap_fail() {
        // Two different surfaces.
        let a = bumpy(70, 0.0);
        let b = PointCloud::from_positions(
            (0..4900)
                .map(|i| {
                    let (u, v) = ((i % 70) as f32 / 70.0 * 6.0, (i / 70) as f32 / 70.0);
                    [u.cos(), u.sin(), v * 3.0]
                })
                .collect(),
        );
        let result = register(&a, &b, &RegisterConfig::default()).unwrap();
        assert_eq!(result.status, Status::Failed, "{result:?}");
        // And from an initial guess that puts them a metre apart.
        let config = RegisterConfig {
            initial: Some(nalgebra::Isometry3::translation(10.0, 0.0, 0.0)),
            ..RegisterConfig::default()
        };
        let result = register(&a, &a, &config).unwrap();
        assert_eq!(result.status, Status::Failed);
        assert!(result.failure.unwrap().contains("ICP"));
    }

    #[test]
    fn a_bumpy_sheet_registers_from_any_rotation() {
        let target = bumpy(150, 0.0);
        let moved_by = about_center(&random_rigid(4, 0.5), centroid(&target));
        let source = transformed(&target, &moved_by);
        let result = register(&source, &target, &RegisterConfig::default()).unwrap();
        assert_eq!(result.status, Status::Ok);
        let e = mobiscan_algorithms::register::eval::PoseError::between(
            &result.target_from_source,
            &moved_by.inverse(),
            centroid(&source),
        );
        assert!(e.within(0.05, 1e-3), "{e:?}");
    }

    #[test]
    fn multi_view_bad_input() {
        let one = vec![bumpy(20, 0.0)];
        assert!(register_multi(&one, &MultiConfig::default()).is_err());
        let with_empty = vec![bumpy(20, 0.0), PointCloud::new()];
        assert!(register_multi(&with_empty, &MultiConfig::default()).is_err());
        let config = MultiConfig {
            reference: 5,
            ..MultiConfig::default()
        };
        assert!(register_multi(&[bumpy(20, 0.0), bumpy(20, 0.1)], &config).is_err());
    }

    fn processing(args: &[&std::ffi::OsStr]) -> std::process::Output {
        Command::new(env!("CARGO_BIN_EXE_processing"))
            .args(args)
            .output()
            .unwrap()
    }

    #[test]
    fn command_line_errors_name_the_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a.ply");
        let b = dir.path().join("b.ply");
        write_cloud(&a, &bumpy(60, 0.0), &WriteOptions::default()).unwrap();
        write_cloud(&b, &bumpy(60, 0.0), &WriteOptions::default()).unwrap();
        let run = |extra: &[&std::ffi::OsStr]| {
            let mut args: Vec<&std::ffi::OsStr> =
                vec!["register".as_ref(), a.as_os_str(), b.as_os_str()];
            args.extend_from_slice(extra);
            processing(&args)
        };
        let cases: [(&str, &str, &str); 5] = [
            (
                "1 0 0 0\n0 1 0 0\n0 0 x 0\n0 0 0 1\n",
                "line 3",
                "not a number",
            ),
            (
                "1 0 0 0\n0 1 0 0\n0 0 1\n0 0 0 1\n",
                "line 3",
                "expected 4 numbers",
            ),
            ("1 0 0 0\n0 1 0 0\n", "", "found 2 rows"),
            ("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "", "not a rotation"),
            ("1 0 0 0\n0 1 0 0\n0 0 1 0\n1 0 0 1\n", "line 4", "last row"),
        ];
        for (k, (text, line, what)) in cases.iter().enumerate() {
            let init = dir.path().join(format!("init{k}.txt"));
            std::fs::write(&init, text).unwrap();
            let out = run(&["--init".as_ref(), init.as_os_str()]);
            let stderr = String::from_utf8_lossy(&out.stderr);
            assert_eq!(out.status.code(), Some(1), "{stderr}");
            assert!(stderr.contains(&format!("init{k}.txt")), "{stderr}");
            assert!(stderr.contains(line) && stderr.contains(what), "{stderr}");
            assert_eq!(stderr.lines().count(), 1, "{stderr}");
        }
        let missing = dir.path().join("missing.txt");
        let out = run(&["--init".as_ref(), missing.as_os_str()]);
        assert_eq!(out.status.code(), Some(1));
        assert!(String::from_utf8_lossy(&out.stderr).contains("missing.txt"));
        // An empty cloud file: the message names it.
        let empty = dir.path().join("empty.xyz");
        std::fs::write(&empty, "").unwrap();
        let out = processing(&["register".as_ref(), empty.as_os_str(), b.as_os_str()]);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{stderr}");
        assert!(
            stderr.contains("empty.xyz") && stderr.contains("no points"),
            "{stderr}"
        );
        // A failed registration exits 2 and writes no transform.
        let plane = dir.path().join("plane.xyz");
        let text: String = (0..2000)
            .map(|i| format!("{} {} 0\n", i % 50, i / 50))
            .collect();
        std::fs::write(&plane, text).unwrap();
        let t_out = dir.path().join("t.txt");
        let out = processing(&[
            "register".as_ref(),
            a.as_os_str(),
            plane.as_os_str(),
            "--transform-out".as_ref(),
            t_out.as_os_str(),
            "--json".as_ref(),
        ]);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{stderr}");
        assert!(stderr.contains("registration failed"), "{stderr}");
        assert!(!t_out.exists());
        let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(json["status"], "failed");
    }
}
