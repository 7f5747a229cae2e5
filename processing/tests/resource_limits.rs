//! Resource limits (issue 8 item 2): every reader bounds what it allocates
//! by what the input can hold, and `processing` lives within its documented
//! ceilings (`config/systemd/mobiscan-processing.service`: `MemoryMax=16G`,
//! `LimitNOFILE=4096`).
//!
//! The first test measures the peak heap of each reader on a small file
//! whose header claims 2^40 points (or the like) with a counting allocator;
//! the others run the real binary under `prlimit` with the ceilings.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::path::Path;
use std::process::Command;

use mobiscan_algorithms::io::{ReadOptions, read_cloud_bytes};
use mobiscan_algorithms::mesh::{read_obj_bytes, read_stl_bytes};
use mobiscan_shared::data::DataDir;
use mobiscan_shared::record::{LogReader, decode_points};

/// Counts the live heap bytes of the calling thread and their peak, so
/// that tests running beside this one do not disturb the figure.
struct PeakAlloc;

thread_local! {
    static LIVE: Cell<usize> = const { Cell::new(0) };
    static PEAK: Cell<usize> = const { Cell::new(0) };
}

fn note(delta: isize) {
    // `try_with`: allocations while the thread's locals are torn down.
    let _ = LIVE.try_with(|live| {
        let now = live.get().saturating_add_signed(delta);
        live.set(now);
        let _ = PEAK.try_with(|peak| peak.set(peak.get().max(now)));
    });
}

// SAFETY: defers to the system allocator; the bookkeeping allocates nothing.
unsafe impl GlobalAlloc for PeakAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: same contract as the caller's.
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            note(layout.size() as isize);
        }
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        note(-(layout.size() as isize));
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // SAFETY: same contract as the caller's.
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if !p.is_null() {
            note(new_size as isize - layout.size() as isize);
        }
        p
    }
}

#[global_allocator]
static ALLOC: PeakAlloc = PeakAlloc;

/// Peak heap growth of the calling thread while `f` runs.
fn peak_during<T>(f: impl FnOnce() -> T) -> (T, usize) {
    let base = LIVE.with(Cell::get);
    PEAK.with(|p| p.set(base));
    let out = f();
    (out, PEAK.with(Cell::get) - base)
}

/// What a reader may use on a small file whatever it claims: its 1 MiB
/// read buffer and 1 MiB record chunk, and change.
const SMALL_FILE_BUDGET: usize = 8 << 20;

const TERA: u64 = 1 << 40;

fn ply_header(format: &str, count: u64) -> String {
    format!(
        "ply\nformat {format} 1.0\nelement vertex {count}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    )
}

fn pcd_header(data: &str, points: u64) -> String {
    format!(
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {points}\nHEIGHT 1\nPOINTS {points}\nDATA {data}\n"
    )
}

#[test]
fn headers_claiming_2_pow_40_points_fail_clearly_without_allocating_for_them() {
    let mut cases: Vec<(&str, Vec<u8>)> = Vec::new();
    let mut ply_binary = ply_header("binary_little_endian", TERA).into_bytes();
    ply_binary.extend_from_slice(&[0u8; 36]);
    cases.push(("claims.ply", ply_binary));
    let mut ply_ascii = ply_header("ascii", TERA).into_bytes();
    ply_ascii.extend_from_slice(b"0 0 0\n1 1 1\n");
    cases.push(("claims.ply", ply_ascii));
    let mut pcd_binary = pcd_header("binary", TERA).into_bytes();
    pcd_binary.extend_from_slice(&[0u8; 36]);
    cases.push(("claims.pcd", pcd_binary));
    let mut pcd_ascii = pcd_header("ascii", TERA).into_bytes();
    pcd_ascii.extend_from_slice(b"0 0 0\n1 1 1\n");
    cases.push(("claims.pcd", pcd_ascii));
    // binary_compressed: 2^40 points, then sizes claiming 4 GiB of raw data
    // from 16 compressed bytes, then the same with a consistent point count.
    let mut pcd_lzf = pcd_header("binary_compressed", TERA).into_bytes();
    pcd_lzf.extend_from_slice(&16u32.to_le_bytes());
    pcd_lzf.extend_from_slice(&u32::MAX.to_le_bytes());
    pcd_lzf.extend_from_slice(&[0u8; 16]);
    cases.push(("claims.pcd", pcd_lzf));
    let points = u64::from(u32::MAX / 12);
    let mut pcd_lzf = pcd_header("binary_compressed", points).into_bytes();
    pcd_lzf.extend_from_slice(&16u32.to_le_bytes());
    pcd_lzf.extend_from_slice(&((points * 12) as u32).to_le_bytes());
    pcd_lzf.extend_from_slice(&[0u8; 16]);
    cases.push(("claims.pcd", pcd_lzf));
    for (name, bytes) in &cases {
        let (result, peak) =
            peak_during(|| read_cloud_bytes(name, bytes, &ReadOptions { keep_f64: true }));
        let err = result.expect_err("a file claiming 2^40 points must not load");
        let message = err.to_string();
        assert!(message.starts_with(name), "{message}");
        assert_eq!(message.lines().count(), 1, "{message}");
        assert!(
            peak < SMALL_FILE_BUDGET,
            "{name}: {peak} bytes allocated for a {}-byte file ({message})",
            bytes.len()
        );
    }

    // STL: 2^32 - 1 triangles declared in an 84 + 50-byte file.
    let mut stl = vec![0u8; 80];
    stl.extend_from_slice(&u32::MAX.to_le_bytes());
    stl.extend_from_slice(&[0u8; 50]);
    let (result, peak) = peak_during(|| read_stl_bytes(Path::new("claims.stl"), &stl));
    let message = result.unwrap_err().to_string();
    assert!(message.contains("4294967295 triangles"), "{message}");
    assert!(peak < SMALL_FILE_BUDGET, "STL: {peak} bytes");

    // OBJ: a face naming vertex 2^40 of a file that has three.
    let obj = format!("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 {TERA}\n");
    let (result, peak) = peak_during(|| read_obj_bytes(Path::new("claims.obj"), obj.as_bytes()));
    assert!(result.unwrap_err().to_string().contains("line 4"));
    assert!(peak < SMALL_FILE_BUDGET, "OBJ: {peak} bytes");

    // MCAP: a record claiming 2^40 bytes after a valid magic.
    let mut mcap = b"\x89MCAP0\r\n".to_vec();
    mcap.push(0x06);
    mcap.extend_from_slice(&TERA.to_le_bytes());
    mcap.extend_from_slice(&[0u8; 64]);
    let (stats, peak) = peak_during(|| {
        let mut reader = LogReader::from_bytes("claims.mcap", mcap.clone()).unwrap();
        while reader.next_item().is_some() {}
        reader.stats().clone()
    });
    assert!(stats.truncated_tail, "{stats:?}");
    assert!(
        stats.problems[0].contains("claims.mcap: byte 8"),
        "{stats:?}"
    );
    assert!(peak < SMALL_FILE_BUDGET, "MCAP: {peak} bytes");

    // A PointCloud2 message claiming 2^31 points of 16 bytes.
    let mut cdr = vec![0x00, 0x01, 0x00, 0x00];
    cdr.extend_from_slice(&0i32.to_le_bytes()); // stamp s
    cdr.extend_from_slice(&0u32.to_le_bytes()); // stamp ns
    cdr.extend_from_slice(&1u32.to_le_bytes()); // frame id "": length 1
    cdr.extend_from_slice(&[0, 0, 0, 0]); // the NUL, padding
    cdr.extend_from_slice(&1u32.to_le_bytes()); // height
    cdr.extend_from_slice(&(1u32 << 31).to_le_bytes()); // width
    let mut points = Vec::new();
    let (result, peak) = peak_during(|| decode_points(&cdr, &mut points));
    assert!(result.is_err());
    assert!(peak < SMALL_FILE_BUDGET, "CDR: {peak} bytes");
}

/// `processing` runs under `prlimit` with the unit's ceilings.
const MEMORY_CEILING: &str = "17179869184"; // MemoryMax=16G, as address space
const FD_CEILING: &str = "4096"; // LimitNOFILE=4096

fn under_ceilings() -> Option<Command> {
    if Command::new("prlimit").arg("--version").output().is_err() {
        DataDir::locate().skip_without("prlimit", "apt-get install util-linux");
        return None;
    }
    let mut c = Command::new("prlimit");
    c.arg(format!("--as={MEMORY_CEILING}"))
        .arg(format!("--nofile={FD_CEILING}"))
        .arg("--")
        .arg(env!("CARGO_BIN_EXE_processing"));
    Some(c)
}

#[test]
fn the_unit_files_state_the_ceilings_this_test_uses() {
    let unit = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/systemd/mobiscan-processing.service"),
    )
    .unwrap();
    assert!(unit.lines().any(|l| l.trim() == "MemoryMax=16G"), "{unit}");
    assert!(
        unit.lines()
            .any(|l| l.trim() == format!("LimitNOFILE={FD_CEILING}")),
        "{unit}"
    );
    assert_eq!(MEMORY_CEILING.parse::<u64>().unwrap(), 16 << 30);
}

#[test]
fn denoise_of_a_real_scan_succeeds_within_the_ceilings() {
    let Some(mut cmd) = under_ceilings() else {
        return;
    };
    let data = DataDir::locate();
    let Some(scan) = data.require("pcl_scenes/table_scene_lms400_downsampled.pcd") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("clean.ply");
    let summary: serde_json::Value = common::json(
        cmd.arg("denoise")
            .arg(&scan)
            .arg(&out)
            .arg("--auto")
            .arg("--json"),
    );
    assert!(summary.is_object(), "{summary}");
    assert!(out.exists());
}

#[test]
fn a_cloud_too_large_for_the_memory_ceiling_is_refused_with_a_clear_error() {
    let Some(mut cmd) = under_ceilings() else {
        return;
    };
    // A binary PLY of 2^31 points (24 GiB of coordinates, more than the
    // 16 GiB ceiling) as a sparse file: it takes no disk space, and every
    // byte the header promises is there, so only memory can refuse it.
    let dir = tempfile::tempdir().unwrap();
    let big = dir.path().join("big.ply");
    let points: u64 = 1 << 31;
    let header = ply_header("binary_little_endian", points);
    std::fs::write(&big, &header).unwrap();
    let file = std::fs::OpenOptions::new().write(true).open(&big).unwrap();
    file.set_len(header.len() as u64 + 12 * points).unwrap();
    drop(file);
    let out = dir.path().join("out.ply");
    let run = cmd.arg("denoise").arg(&big).arg(&out).output().unwrap();
    assert!(!run.status.success());
    let stderr = String::from_utf8_lossy(&run.stderr);
    let line = stderr
        .lines()
        .find(|l| l.contains("big.ply"))
        .unwrap_or_else(|| panic!("no line names the file: {stderr}"));
    assert!(line.contains("too large"), "{stderr}");
    assert!(line.contains(&points.to_string()), "{stderr}");
    assert!(!out.exists());
}
