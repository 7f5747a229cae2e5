//! Every seed in `tests/fuzz/corpus/<target>/` and every input the fuzzer
//! crashed on, kept in `tests/fuzz/regressions/<target>/`, through its
//! target's check (`mobiscan_tests::fuzz`), so `cargo test` guards them
//! without the fuzzer. Also checks that the seeds, written by an
//! independent generator (`tests/fuzz/make_corpus.py`), are read as the
//! formats say, so that the corpus starts the fuzzer from deep inside
//! each format rather than at its first error.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::{Path, PathBuf};

use mobiscan_algorithms::io::{ReadOptions, read_cloud_bytes};
use mobiscan_algorithms::mesh::{read_obj_bytes, read_stl_bytes};
use mobiscan_shared::record::{LogItem, LogReader};
use mobiscan_tests::fuzz::{CappedAlloc, TARGETS};

// As in the fuzz binaries: an allocation sized by a count in the input
// aborts this test instead of passing unnoticed.
#[global_allocator]
static ALLOC: CappedAlloc = CappedAlloc;

fn fuzz_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz")
}

fn files(dir: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut out: Vec<PathBuf> = entries
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file())
        .collect();
    out.sort();
    out
}

#[test]
fn every_seed_and_saved_crash_passes_its_check() {
    let mut failures = Vec::new();
    let mut regressions = 0;
    for target in TARGETS {
        let seeds = files(&fuzz_dir().join("corpus").join(target.name));
        assert!(!seeds.is_empty(), "target {} has no seeds", target.name);
        let saved = files(&fuzz_dir().join("regressions").join(target.name));
        regressions += saved.len();
        for path in seeds.iter().chain(&saved) {
            let data = std::fs::read(path).unwrap();
            let check = target.check;
            if let Err(cause) = std::panic::catch_unwind(move || check(&data)) {
                let message = cause
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| cause.downcast_ref::<&str>().map(|s| (*s).to_string()))
                    .unwrap_or_default();
                failures.push(format!("{}: {message}", path.display()));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    eprintln!("{} saved crash inputs re-checked", regressions);
}

#[test]
fn every_target_has_a_fuzz_binary() {
    let manifest = std::fs::read_to_string(fuzz_dir().join("Cargo.toml")).unwrap();
    for target in TARGETS {
        let bin = format!("name = \"{}\"", target.name);
        assert!(manifest.contains(&bin), "no [[bin]] for {}", target.name);
        let source = fuzz_dir()
            .join("fuzz_targets")
            .join(format!("{}.rs", target.name));
        let text = std::fs::read_to_string(&source).unwrap();
        assert!(
            text.contains(&format!("mobiscan_tests::fuzz::{}(data)", target.name)),
            "{} does not call its check",
            source.display()
        );
    }
}

fn seed(target: &str, name: &str) -> Vec<u8> {
    std::fs::read(fuzz_dir().join("corpus").join(target).join(name)).unwrap()
}

#[test]
fn cloud_seeds_read_as_written() {
    let options = ReadOptions::default();
    for (name, points) in [
        ("ascii.ply", 4),
        ("ascii_normals.ply", 4),
        ("binary_little_endian.ply", 4),
        ("binary_big_endian.ply", 4),
        ("double_origin.ply", 4),
    ] {
        let loaded = read_cloud_bytes("s.ply", &seed("ply", name), &options)
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(loaded.cloud.len(), points, "{name}");
    }
    let big_endian = read_cloud_bytes("s.ply", &seed("ply", "binary_big_endian.ply"), &options)
        .unwrap()
        .cloud;
    assert_eq!(big_endian.positions()[1], [1.0, 0.5, -0.25]);
    for (name, points) in [
        ("ascii.pcd", 4),
        ("ascii_rgb_nan.pcd", 3),
        ("binary.pcd", 4),
        ("binary_double_normals.pcd", 4),
        ("compressed_literal.pcd", 4),
        ("compressed_two.pcd", 2),
        ("compressed_backref.pcd", 2),
    ] {
        let loaded = read_cloud_bytes("s.pcd", &seed("pcd", name), &options)
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(loaded.cloud.len(), points, "{name}");
    }
    let backref = read_cloud_bytes("s.pcd", &seed("pcd", "compressed_backref.pcd"), &options)
        .unwrap()
        .cloud;
    // Columns x = y = z = [1, 2]: the back reference repeats the x column.
    assert_eq!(backref.positions()[1], [2.0, 2.0, 2.0]);
    let err = read_cloud_bytes("s.ply", &seed("ply", "claims_too_many.ply"), &options).unwrap_err();
    assert!(err.to_string().contains("truncated"), "{err}");
    let err = read_cloud_bytes("s.pcd", &seed("pcd", "claims_too_many.pcd"), &options).unwrap_err();
    assert!(err.to_string().contains("truncated"), "{err}");
    let xyz = seed("xyz", "plain.xyz");
    assert_eq!(
        read_cloud_bytes("s.xyz", &xyz[1..], &options)
            .unwrap()
            .cloud
            .len(),
        4
    );
}

#[test]
fn mesh_and_log_seeds_read_as_written() {
    for name in ["ascii.stl", "binary.stl", "binary_solid_header.stl"] {
        let mesh = read_stl_bytes(Path::new(name), &seed("stl", name))
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!((mesh.vertices().len(), mesh.triangles().len()), (4, 2));
    }
    let quad = read_obj_bytes(Path::new("quad.obj"), &seed("obj", "quad.obj")).unwrap();
    assert_eq!(quad.triangles().len(), 2);

    for (name, frames, others) in [("chunked.mcap", 1, 4), ("unchunked.mcap", 1, 4)] {
        let mut reader = LogReader::from_bytes(name, seed("mcap", name)).unwrap();
        let (mut f, mut o) = (0, 0);
        while let Some(item) = reader.next_item() {
            match item {
                LogItem::Frame(frame) => {
                    assert_eq!(frame.points.len(), 2);
                    f += 1;
                }
                _ => o += 1,
            }
        }
        assert_eq!((f, o), (frames, others), "{name}: {:?}", reader.stats());
        assert!(reader.stats().has_footer, "{name}");
        assert!(
            reader.stats().problems.is_empty(),
            "{name}: {:?}",
            reader.stats()
        );
    }
    let mut bad = LogReader::from_bytes("bad_crc.mcap", seed("mcap", "bad_crc.mcap")).unwrap();
    while bad.next_item().is_some() {}
    assert_eq!(bad.stats().chunks_bad, 1, "{:?}", bad.stats());
    let mut cut = LogReader::from_bytes("cut_off.mcap", seed("mcap", "cut_off.mcap")).unwrap();
    while cut.next_item().is_some() {}
    assert!(cut.stats().truncated_tail);
}
