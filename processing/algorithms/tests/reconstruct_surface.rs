//! Surface reconstruction (issue 6, item 3): marching tetrahedra give a
//! closed, consistently oriented mesh on exact distance fields (a sphere, a
//! box); synthetic scans of a sphere and a turbine blade come back within a
//! voxel of the true surface, closed where the scan is closed; memory grows
//! with the surface area, not the volume; the mesh writes as PLY and STL.

use std::collections::HashMap;

use mobiscan_algorithms::cloud::PointCloud;
use mobiscan_algorithms::inspect::distance::SignedDistance;
use mobiscan_algorithms::io::{Encoding, ReadOptions, read_cloud};
use mobiscan_algorithms::mesh::shapes::{BladeSpec, icosphere, turbine_blade};
use mobiscan_algorithms::mesh::{TriangleMesh, read_stl, write_ply_mesh, write_stl};
use mobiscan_algorithms::reconstruct::extract::{ExtractConfig, components, extract};
use mobiscan_algorithms::reconstruct::tsdf::TsdfVolume;
use mobiscan_algorithms::reconstruct::{
    ReconstructConfig, Reconstruction, Viewpoints, reconstruct,
};
use mobiscan_algorithms::synth::{Label, ScanConfig, ScanPlan, scan_mesh};

/// Every directed edge appears once and its reverse once: closed, manifold
/// and consistently oriented. Returns the Euler characteristic.
fn assert_closed_and_oriented(vertices: usize, triangles: &[[u32; 3]]) -> i64 {
    let mut directed: HashMap<(u32, u32), u32> = HashMap::new();
    for t in triangles {
        for e in 0..3 {
            *directed.entry((t[e], t[(e + 1) % 3])).or_insert(0) += 1;
        }
    }
    for (&(a, b), &count) in &directed {
        assert_eq!(
            count, 1,
            "edge {a}->{b} used {count} times (inconsistent orientation)"
        );
        assert_eq!(
            directed.get(&(b, a)),
            Some(&1),
            "edge {a}->{b} has no twin (a hole)"
        );
    }
    let edges = directed.len() as i64 / 2;
    vertices as i64 - edges + triangles.len() as i64
}

fn signed_volume(vertices: &[[f64; 3]], triangles: &[[u32; 3]]) -> f64 {
    triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|v| vertices[v as usize]);
            (a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
                + a[2] * (b[0] * c[1] - b[1] * c[0]))
                / 6.0
        })
        .sum()
}

#[test]
fn marching_tetrahedra_close_a_sphere_and_a_box() {
    let voxel = 0.05;
    // A sphere of radius 0.8 centred off the lattice.
    let c = [0.013, -0.021, 0.007];
    let sphere = TsdfVolume::from_distance(voxel, 3.0 * voxel, [-1.0; 3], [1.0; 3], |p| {
        ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2)).sqrt() - 0.8
    })
    .unwrap();
    let surface = extract(&sphere, &ExtractConfig { min_weight: 0.5 });
    assert_eq!(
        assert_closed_and_oriented(surface.vertices.len(), &surface.triangles),
        2,
        "a sphere has genus 0"
    );
    let (_, sizes) = components(surface.vertices.len(), &surface.triangles);
    assert_eq!(sizes.len(), 1);
    let volume = signed_volume(&surface.vertices, &surface.triangles);
    let want = 4.0 / 3.0 * std::f64::consts::PI * 0.8f64.powi(3);
    assert!(
        (volume / want - 1.0).abs() < 0.01,
        "volume {volume} vs {want} (outward normals give +)"
    );
    for v in &surface.vertices {
        let r = ((v[0] - c[0]).powi(2) + (v[1] - c[1]).powi(2) + (v[2] - c[2]).powi(2)).sqrt();
        assert!((r - 0.8).abs() < 0.1 * voxel, "vertex at radius {r}");
    }

    // A box with sharp edges and corners (exact box distance).
    let half = [0.6, 0.4, 0.3];
    let boxed = TsdfVolume::from_distance(voxel, 3.0 * voxel, [-1.0; 3], [1.0; 3], |p| {
        let q: Vec<f64> = (0..3).map(|k| p[k].abs() - half[k]).collect();
        let outside = q.iter().map(|x| x.max(0.0).powi(2)).sum::<f64>().sqrt();
        outside + q.iter().copied().fold(f64::MIN, f64::max).min(0.0)
    })
    .unwrap();
    let surface = extract(&boxed, &ExtractConfig { min_weight: 0.5 });
    assert_eq!(
        assert_closed_and_oriented(surface.vertices.len(), &surface.triangles),
        2
    );
    let volume = signed_volume(&surface.vertices, &surface.triangles);
    let want = 8.0 * half[0] * half[1] * half[2];
    assert!(
        (volume / want - 1.0).abs() < 0.02,
        "box volume {volume} vs {want}"
    );
}

/// A synthetic scan with the scanner position of every point: each view is
/// scanned with one more view than the last, and the new points are that
/// view's (the scanner seeds every view and profile on its own, so earlier
/// views come out the same).
#[allow(clippy::unwrap_used)] // a test helper: failing is the point
fn scan_with_viewpoints(
    mesh: &TriangleMesh,
    config: &ScanConfig,
    seed: u64,
) -> (PointCloud, Vec<(usize, [f64; 3])>, f64) {
    let plan = ScanPlan::new(mesh, config);
    let mut runs = Vec::new();
    let mut points = Vec::new();
    let mut sigma = 0.0;
    for (v, view) in plan.views.iter().enumerate() {
        let partial = ScanConfig {
            views_used: Some(v + 1),
            ..config.clone()
        };
        let scan = scan_mesh(mesh, &partial, seed).unwrap();
        assert!(scan.labels.iter().all(|&l| l == Label::Surface));
        assert_eq!(
            &scan.points[..points.len()],
            &points[..],
            "views are independent"
        );
        points = scan.points;
        runs.push((points.len(), view.origin));
        sigma = scan.noise_sigma;
    }
    (PointCloud::from_positions(points), runs, sigma)
}

#[allow(clippy::unwrap_used)] // a test helper
fn surface_distances(truth: &TriangleMesh, mesh: &TriangleMesh) -> (f64, f64) {
    let sdf = SignedDistance::new(truth).unwrap();
    let d: Vec<f64> = sdf
        .query_all(mesh.vertices())
        .iter()
        .map(|s| s.distance.abs())
        .collect();
    let mean = d.iter().sum::<f64>() / d.len() as f64;
    let max = d.iter().copied().fold(0.0, f64::max);
    (mean, max)
}

fn clean_scan(points: usize, noise: Option<f64>) -> ScanConfig {
    ScanConfig {
        target_points: points,
        isolated_rate: 0.0,
        dust_rate: 0.0,
        noise_sigma: noise,
        ..ScanConfig::default()
    }
}

#[test]
fn a_scanned_sphere_comes_back_closed_within_a_voxel() {
    let truth = icosphere([0.3, -0.2, 1.5], 0.25, 5);
    let (cloud, runs, sigma) = scan_with_viewpoints(&truth, &clean_scan(60_000, Some(0.0005)), 3);
    let Reconstruction { mesh, stats } = reconstruct(
        &cloud,
        Viewpoints::Runs(&runs),
        &ReconstructConfig::default(),
    )
    .unwrap();
    eprintln!("sphere (rays): σ {sigma}, {stats:?}");
    let (mean, max) = surface_distances(&truth, &mesh);
    eprintln!(
        "  mean |d| {mean:.6}, max {max:.6}, voxel {:.6}",
        stats.voxel
    );
    assert!(
        mean < 0.25 * stats.voxel,
        "mean |d| {mean} vs voxel {}",
        stats.voxel
    );
    assert!(max < 2.0 * stats.voxel, "max |d| {max}");
    assert_eq!(
        stats.boundary_edges, 0,
        "scanned all round, the sphere must be closed"
    );
    assert_eq!(stats.components, 1);
    assert_eq!(
        assert_closed_and_oriented(mesh.vertices().len(), mesh.triangles()),
        2
    );
    assert!(
        signed_volume(mesh.vertices(), mesh.triangles()) > 0.0,
        "outward normals"
    );

    // The same cloud without viewpoints: normals estimated and oriented.
    let Reconstruction { mesh, stats } =
        reconstruct(&cloud, Viewpoints::None, &ReconstructConfig::default()).unwrap();
    let (mean, _) = surface_distances(&truth, &mesh);
    eprintln!("sphere (normals): mean |d| {mean:.6}, {stats:?}");
    assert!(mean < 0.25 * stats.voxel);
    assert_eq!(stats.boundary_edges, 0);
    assert!(signed_volume(mesh.vertices(), mesh.triangles()) > 0.0);
}

#[test]
fn a_scanned_blade_comes_back_within_a_voxel() {
    let truth = turbine_blade(&BladeSpec::default());
    let config = ScanConfig {
        target_points: 300_000,
        isolated_rate: 0.002,
        dust_rate: 0.002,
        ..ScanConfig::default()
    };
    let scan = scan_mesh(&truth, &config, 11).unwrap();
    let cloud = PointCloud::from_positions(scan.points);
    let Reconstruction { mesh, stats } =
        reconstruct(&cloud, Viewpoints::None, &ReconstructConfig::default()).unwrap();
    let (mean, max) = surface_distances(&truth, &mesh);
    eprintln!("blade: mean |d| {mean:.6}, max {max:.6}, {stats:?}");
    assert!(
        mean < stats.voxel,
        "mean |d| {mean} vs voxel {}",
        stats.voxel
    );
    // The scan's dust and stray returns leave small pieces that are dropped.
    assert_eq!(stats.components, 1, "{stats:?}");
    assert!(stats.components_dropped > 0, "{stats:?}");
    // The mesh covers the blade: its area is within 10 % of the true area.
    assert!(
        (stats.area / truth.area() - 1.0).abs() < 0.1,
        "area {} vs {}",
        stats.area,
        truth.area()
    );
}

#[test]
fn memory_follows_the_surface_not_the_volume() {
    // Doubling a sphere's radius at the same voxel size: 4× the area, 8× the
    // volume. The allocated blocks must follow the area.
    let voxel = 0.01;
    let blocks = |radius: f64| {
        let volume = TsdfVolume::from_distance(
            voxel,
            3.0 * voxel,
            [-radius - 0.1; 3],
            [radius + 0.1; 3],
            |p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() - radius,
        )
        .unwrap();
        volume.block_count()
    };
    let (small, large) = (blocks(0.5), blocks(1.0));
    let ratio = large as f64 / small as f64;
    eprintln!("blocks {small} -> {large} (×{ratio:.2})");
    assert!(
        (3.5..4.6).contains(&ratio),
        "×{ratio:.2}: not proportional to the area"
    );
    // Far fewer than a dense grid over the bounding box would hold.
    let dense = (2.0 / (8.0 * voxel)).powi(3);
    assert!(
        (large as f64) < 0.5 * dense,
        "{large} blocks vs {dense} dense"
    );

    // The same from scans: a scanned sphere twice the size, same voxel.
    let config = ReconstructConfig {
        voxel: Some(0.02),
        ..ReconstructConfig::default()
    };
    let fused = |radius: f64, points: usize| {
        let truth = icosphere([0.0; 3], radius, 4);
        let scan = scan_mesh(&truth, &clean_scan(points, Some(0.001)), 5).unwrap();
        let cloud = PointCloud::from_positions(scan.points);
        reconstruct(&cloud, Viewpoints::None, &config)
            .unwrap()
            .stats
    };
    let (a, b) = (fused(0.3, 30_000), fused(0.6, 120_000));
    let ratio = b.blocks as f64 / a.blocks as f64;
    eprintln!(
        "scanned blocks {} -> {} (×{ratio:.2}), {} bytes",
        a.blocks, b.blocks, b.volume_bytes
    );
    assert!((3.0..5.0).contains(&ratio), "×{ratio:.2}");
}

#[test]
fn meshes_write_as_ply_and_stl() {
    let truth = icosphere([0.0; 3], 0.2, 4);
    let scan = scan_mesh(&truth, &clean_scan(20_000, Some(0.0005)), 9).unwrap();
    let cloud = PointCloud::from_positions(scan.points);
    let mesh = reconstruct(&cloud, Viewpoints::None, &ReconstructConfig::default())
        .unwrap()
        .mesh;
    let dir = tempfile::tempdir().unwrap();
    for encoding in [Encoding::Ascii, Encoding::Binary, Encoding::BinaryBigEndian] {
        let path = dir.path().join(format!("m-{encoding:?}.ply"));
        write_ply_mesh(&path, &mesh, encoding).unwrap();
        // The cloud reader reads the vertices back (it skips faces).
        let back = read_cloud(&path, &ReadOptions::default()).unwrap().cloud;
        assert_eq!(back.len(), mesh.vertices().len());
        for i in [0, back.len() / 2, back.len() - 1] {
            let (p, q) = (back.point_in_frame(i), mesh.vertices()[i]);
            assert!((0..3).all(|k| (p[k] - q[k]).abs() < 1e-6), "{p:?} vs {q:?}");
        }
    }
    let path = dir.path().join("m.stl");
    write_stl(&path, &mesh).unwrap();
    let back = read_stl(&path).unwrap();
    assert_eq!(back.triangles().len(), mesh.triangles().len());
}

#[test]
fn bad_input_is_refused() {
    let empty = PointCloud::new();
    assert!(reconstruct(&empty, Viewpoints::None, &ReconstructConfig::default()).is_err());
    let cloud = PointCloud::from_positions(vec![[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]);
    let bad = ReconstructConfig {
        voxel: Some(-1.0),
        ..ReconstructConfig::default()
    };
    assert!(reconstruct(&cloud, Viewpoints::None, &bad).is_err());
    let runs = [(2, [0.0, 0.0, 1.0])];
    let err = reconstruct(
        &cloud,
        Viewpoints::Runs(&runs),
        &ReconstructConfig::default(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("cover 2 of 3"), "{err}");
}
