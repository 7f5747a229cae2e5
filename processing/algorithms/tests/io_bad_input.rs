//! Bad input: a one-line error naming the file and the byte or line, no
//! panic, no allocation for counts a file cannot hold.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use mobiscan_algorithms::io::{Position, ReadOptions, read_cloud, read_cloud_bytes};

fn err(name: &str, bytes: &[u8]) -> String {
    match read_cloud_bytes(name, bytes, &ReadOptions::default()) {
        Ok(loaded) => panic!(
            "{name} read {} points, expected an error",
            loaded.cloud.len()
        ),
        Err(e) => {
            let text = e.to_string();
            assert!(!text.contains('\n'), "multi-line error: {text}");
            assert!(
                text.starts_with(name),
                "error does not name the file: {text}"
            );
            text
        }
    }
}

fn ply_header(format: &str, count: &str) -> String {
    format!(
        "ply\nformat {format} 1.0\nelement vertex {count}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    )
}

#[test]
fn ply_claiming_a_trillion_vertices_fails_without_allocating() {
    let mut bytes = ply_header("binary_little_endian", "1000000000000").into_bytes();
    bytes.extend_from_slice(&[0u8; 24]);
    let text = err("huge.ply", &bytes);
    assert!(text.contains("byte"), "{text}");
    assert!(text.contains("1000000000000 vertices"), "{text}");
    // Ascii: the reservation is bounded by the bytes left, and the error
    // names the line where the data runs out.
    let mut ascii = ply_header("ascii", "1000000000000").into_bytes();
    ascii.extend_from_slice(b"0 0 0\n1 1 1\n");
    let text = err("huge_ascii.ply", &ascii);
    assert!(text.contains("line 10"), "{text}");
}

#[test]
fn truncated_binary_ply_names_the_byte() {
    let mut bytes = ply_header("binary_little_endian", "3").into_bytes();
    let header_len = bytes.len();
    bytes.extend_from_slice(&[0u8; 30]); // 2.5 vertices of 12 bytes
    let e = read_cloud_bytes("cut.ply", &bytes, &ReadOptions::default()).unwrap_err();
    assert_eq!(e.position, Position::Byte(header_len as u64));
}

#[test]
fn ply_with_a_bad_number_names_the_line() {
    let mut text = ply_header("ascii", "2");
    text.push_str("0 0 0\n1 one 1\n");
    let e = read_cloud_bytes("bad.ply", text.as_bytes(), &ReadOptions::default()).unwrap_err();
    assert_eq!(e.position, Position::Line(9));
    assert!(e.to_string().contains("\"one\""));
}

#[test]
fn ply_without_coordinates_or_with_unknown_types_is_refused() {
    let text = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float u\nend_header\n0\n";
    assert!(err("nocoords.ply", text.as_bytes()).contains("no x/y/z"));
    let text = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float128 x\nend_header\n0\n";
    assert!(err("type.ply", text.as_bytes()).contains("line 4"));
    let text = "ply\nformat ascii 2.0\n";
    assert!(err("noend.ply", text.as_bytes()).contains("end_header"));
}

#[test]
fn ply_faces_and_extra_properties_are_skipped() {
    let text = "ply\nformat ascii 1.0\ncomment x\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty float intensity\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0 255 0.5\n1 0 0 0 0.25\n0 1 0 0 1\n3 0 1 2\n";
    let loaded = read_cloud_bytes("faces.ply", text.as_bytes(), &ReadOptions::default()).unwrap();
    assert_eq!(loaded.cloud.len(), 3);
    assert_eq!(loaded.cloud.intensities(), Some(&[0.5, 0.25, 1.0][..]));
}

fn pcd(fields: &str, size: &str, ty: &str, points: u64, data: &str) -> String {
    format!(
        "# .PCD v0.7\nVERSION 0.7\nFIELDS {fields}\nSIZE {size}\nTYPE {ty}\nCOUNT {}\nWIDTH {points}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\nDATA {data}\n",
        fields.split(' ').map(|_| "1").collect::<Vec<_>>().join(" ")
    )
}

#[test]
fn pcd_header_that_lies_about_the_count_fails_at_once() {
    let mut bytes = pcd("x y z", "4 4 4", "F F F", 5_000_000_000, "binary").into_bytes();
    bytes.extend_from_slice(&[0u8; 120]);
    let text = err("lies.pcd", &bytes);
    assert!(text.contains("5000000000 points"), "{text}");
}

#[test]
fn pcd_with_an_unknown_field_type_names_the_line() {
    let text = pcd("x y z", "4 4 4", "F F Q", 1, "ascii") + "0 0 0\n";
    let e = read_cloud_bytes("type.pcd", text.as_bytes(), &ReadOptions::default()).unwrap_err();
    assert_eq!(e.position, Position::Line(5));
    assert!(e.to_string().contains("TYPE Q"), "{e}");
}

#[test]
fn pcd_ascii_with_missing_values_names_the_line() {
    let text = pcd("x y z", "4 4 4", "F F F", 2, "ascii") + "0 0 0\n1 1\n";
    let e = read_cloud_bytes("short.pcd", text.as_bytes(), &ReadOptions::default()).unwrap_err();
    assert_eq!(e.position, Position::Line(13));
}

#[test]
fn pcd_compressed_with_impossible_sizes_is_refused() {
    let mut bytes = pcd("x y z", "4 4 4", "F F F", 1_000_000, "binary_compressed").into_bytes();
    bytes.extend_from_slice(&10u32.to_le_bytes()); // 10 compressed bytes ...
    bytes.extend_from_slice(&12_000_000u32.to_le_bytes()); // ... claiming 12 MB
    bytes.extend_from_slice(&[0u8; 10]);
    let text = err("bomb.pcd", &bytes);
    assert!(text.contains("cannot hold"), "{text}");
    // Corrupt LZF data of a plausible size.
    let mut bytes = pcd("x y z", "4 4 4", "F F F", 2, "binary_compressed").into_bytes();
    bytes.extend_from_slice(&4u32.to_le_bytes());
    bytes.extend_from_slice(&24u32.to_le_bytes());
    bytes.extend_from_slice(&[0xff, 0xff, 0xff, 0xff]);
    let text = err("corrupt.pcd", &bytes);
    assert!(text.contains("corrupt compressed data"), "{text}");
}

#[test]
fn organized_pcd_with_nans_drops_and_counts_them() {
    let mut text =
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nHEIGHT 2\nDATA ascii\n"
            .to_string();
    text.push_str("0 0 0\nnan nan nan\n1 1 1\n2 inf 2\n");
    let loaded = read_cloud_bytes("org.pcd", text.as_bytes(), &ReadOptions::default()).unwrap();
    assert_eq!(loaded.cloud.len(), 2);
    assert_eq!(loaded.dropped_non_finite, 2);
    assert_eq!(loaded.organized, Some((2, 2)));
}

#[test]
fn garbage_bytes_never_panic() {
    // Deterministic pseudo-random garbage, and garbage after valid headers.
    let mut state = 0x1234_5678_9abc_def0u64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let prefixes: [&[u8]; 5] = [
        b"",
        b"ply\nformat binary_little_endian 1.0\nelement vertex 100\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
        b"ply\nformat ascii 1.0\nelement vertex 5\nproperty double x\nproperty double y\nproperty double z\nelement face 2\nproperty list uchar int v\nend_header\n",
        b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 100\nHEIGHT 1\nDATA binary_compressed\n",
        b"VERSION 0.7\nFIELDS x y z\nSIZE 8 8 8\nTYPE F F F\nWIDTH 10\nHEIGHT 1\nDATA ascii\n",
    ];
    for prefix in prefixes {
        for len in [0usize, 1, 7, 64, 1000] {
            for name in ["g.ply", "g.pcd", "g.xyz"] {
                let mut bytes = prefix.to_vec();
                bytes.extend((0..len).map(|_| next() as u8));
                // Either outcome is fine; what matters is no panic.
                let _ = read_cloud_bytes(name, &bytes, &ReadOptions::default());
            }
        }
    }
}

#[test]
fn xyz_accepts_separators_and_comments_and_names_bad_lines() {
    let text = "# comment\n0,0,0\n1;2;3 extra\n\n4 5 6\n";
    let loaded = read_cloud_bytes("a.xyz", text.as_bytes(), &ReadOptions::default()).unwrap();
    assert_eq!(loaded.cloud.len(), 3);
    let e = read_cloud_bytes("b.xyz", b"0 0 0\n1 2\n", &ReadOptions::default()).unwrap_err();
    assert_eq!(e.position, Position::Line(2));
}

#[test]
fn missing_file_and_unknown_extension_are_named() {
    let e = read_cloud("/nonexistent/scan.ply", &ReadOptions::default()).unwrap_err();
    assert!(e.to_string().starts_with("/nonexistent/scan.ply"));
    let e = read_cloud_bytes("scan.las", b"", &ReadOptions::default()).unwrap_err();
    assert!(e.to_string().contains("unknown cloud format"));
}
