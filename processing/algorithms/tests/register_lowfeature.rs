//! Large low-feature parts: seeded synthetic scans of a 4 m barrel section
//! and of the turbine blade scaled to 5 m, two views with 30–60 % overlap
//! and 0.3 mm range noise, the second moved arbitrarily. Success is within
//! 0.5° and 10 mm (0.2 % of the part) of the truth.
//!
//! The barrel is the worst case: two patches of a cylinder match anywhere
//! along its axis and around it, so no coarse method can register them and
//! ICP from a good guess leaves the slide and the roll undetermined. The
//! requirement there is honesty: a refusal or a degenerate flag naming
//! those directions, never a confident wrong pose.

#[cfg(test)]
mod tests {
    use mobiscan_algorithms::mesh::TriangleMesh;
    use mobiscan_algorithms::register::eval::{
        PoseError, ScanPair, StudyPart, centroid, study_barrel, study_pair,
    };
    use mobiscan_algorithms::register::icp::MotionKind;
    use mobiscan_algorithms::register::transform::from_rotation_vector;
    use mobiscan_algorithms::register::{Method, RegisterConfig, Status, register};
    use mobiscan_shared::data::DataDir;

    const DEGREES: f64 = 0.5;
    const METRES: f64 = 0.01;

    fn blade() -> Option<TriangleMesh> {
        let path = DataDir::locate().require("cad_models/jigsaw_blade.stl")?;
        let mut mesh = TriangleMesh::read(&path).unwrap();
        // 5 cm model, 5 m part.
        mesh.map_vertices(|v| v.map(|c| c * 100.0));
        Some(mesh)
    }

    fn pairs(part: StudyPart, mesh: &TriangleMesh, count: usize) -> Vec<(u64, ScanPair)> {
        let mut out = Vec::new();
        let mut seed = 0;
        while out.len() < count {
            if let Some(pair) = study_pair(part, mesh, seed, 0.3..=0.6).unwrap() {
                out.push((seed, pair));
            }
            seed += 1;
            assert!(
                seed < 500,
                "could not make {count} pairs with 30-60 % overlap"
            );
        }
        out
    }

    #[derive(Debug, Default)]
    struct Tally {
        ok: usize,
        flagged: usize,
        wrong: usize,
        failed: usize,
    }

    fn run(pairs: &[(u64, ScanPair)], method: Method) -> Tally {
        let mut tally = Tally::default();
        for (seed, pair) in pairs {
            let config = RegisterConfig {
                method,
                seed: *seed,
                source_viewpoint: Some(pair.source_viewpoint),
                target_viewpoint: Some(pair.target_viewpoint),
                ..RegisterConfig::default()
            };
            let r = register(&pair.source, &pair.target, &config).unwrap();
            let e = PoseError::between(&r.target_from_source, &pair.truth, centroid(&pair.source));
            match (r.status, e.within(DEGREES, METRES)) {
                (Status::Failed, _) => tally.failed += 1,
                (_, true) => tally.ok += 1,
                (Status::Degenerate, false) => tally.flagged += 1,
                (Status::Ok, false) => tally.wrong += 1,
            }
        }
        tally
    }

    #[test]
    fn blade_recall_rmfd_against_fpfh_and_the_paper() {
        let Some(mesh) = blade() else {
            return;
        };
        let pairs = pairs(StudyPart::Blade, &mesh, 8);
        let rmfd = run(&pairs, Method::Rmfd);
        let fpfh = run(&pairs, Method::Fpfh);
        let paper = run(&pairs, Method::RmfdPaper);
        eprintln!("blade, 8 pairs: rmfd {rmfd:?}\nfpfh {fpfh:?}\nrmfd-paper {paper:?}");
        // The README's "blade recall rmfd 100 %": these are the same eight
        // pairs (seeds, overlap window, config) that bench-register measured
        // 8/8 on, and RANSAC's draws depend only on the seed, so every one
        // must register.
        assert_eq!(rmfd.ok, pairs.len(), "rmfd {rmfd:?}");
        assert!(rmfd.ok >= fpfh.ok, "rmfd {rmfd:?} fpfh {fpfh:?}");
        assert_eq!(
            paper.ok, 0,
            "the paper's descriptor was not expected to work: {paper:?}"
        );
    }

    #[test]
    fn barrel_pairs_are_refused_or_flagged_never_confidently_wrong() {
        let mesh = study_barrel();
        let pairs = pairs(StudyPart::Barrel, &mesh, 6);
        for method in [Method::Rmfd, Method::Fpfh, Method::RmfdPaper] {
            let tally = run(&pairs, method);
            eprintln!("barrel, 6 pairs, {method}: {tally:?}");
            assert_eq!(tally.wrong, 0, "{method}: {tally:?}");
        }
    }

    /// From a tracker-like guess (1°, 3 cm off) ICP fixes what the surface
    /// constrains and reports the rest: the slide along the barrel's axis
    /// (x) and the roll about it, which it leaves where the guess put them.
    #[test]
    fn barrel_icp_from_a_guess_reports_the_slide_and_the_roll() {
        let mesh = study_barrel();
        let (_, pair) = pairs(StudyPart::Barrel, &mesh, 1).remove(0);
        let off = from_rotation_vector([0.01, -0.012, 0.008], [0.03, -0.02, 0.025]);
        let guess = pair.truth * off;
        let config = RegisterConfig {
            initial: Some(guess),
            ..RegisterConfig::default()
        };
        let r = register(&pair.source, &pair.target, &config).unwrap();
        assert_eq!(r.status, Status::Degenerate, "{r:?}");
        let d = r.degeneracy.unwrap();
        // The slide along the axis (x) and the roll about it are free; the
        // twist about the surface normal may be reported weak too (the
        // gentle curvature constrains it), but only the two are held.
        assert!((2..=3).contains(&d.weak.len()), "{d:?}");
        let held: Vec<_> = d.weak.iter().filter(|w| w.held).collect();
        assert_eq!(held.len(), 2, "{d:?}");
        // They span the slide and the roll, whichever mix the eigenvectors
        // come in (their eigenvalues are nearly equal).
        let c = held
            .iter()
            .find(|w| w.kind == MotionKind::Translation)
            .map_or(held[0].axis_point, |w| w.axis_point);
        let l = d.length_scale;
        let slide = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0];
        // A unit roll about the x axis through the origin, written about c:
        // ω = x, t = ω × c.
        let roll = {
            let v = [l, 0.0, 0.0, 0.0, -c[2], c[1]];
            let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
            v.map(|x| x / n)
        };
        for (name, motion) in [("slide", slide), ("roll", roll)] {
            let inside: f64 = held
                .iter()
                .map(|w| {
                    let dot: f64 = (0..6).map(|k| w.twist[k] * motion[k]).sum();
                    dot * dot
                })
                .sum();
            assert!(
                inside > 0.98,
                "{name} is {inside:.3} inside the held directions: {d:?}"
            );
        }
        // The surfaces fit to the noise...
        assert!(r.inlier_rmse < 0.01, "{}", r.inlier_rmse);
        // ...and the constrained directions are corrected: in the part's
        // (target's) frame the result and the truth differ only by a slide
        // along x and a roll about x.
        let diff = r.target_from_source * pair.truth.inverse();
        let axis = diff.rotation.scaled_axis();
        assert!(axis[1].abs() < 2e-3 && axis[2].abs() < 2e-3, "{axis:?}");
        // Moving a point on the surface by the difference moves it along
        // the surface (slide + roll), not off it.
        let p = nalgebra::Point3::new(2.0, 0.0, 2.0);
        let q = diff * p;
        let radius = (q.y * q.y + q.z * q.z).sqrt();
        assert!((radius - 2.0).abs() < 2e-3, "{radius}");
    }
}
