//! The checks behind the fuzz targets in `tests/fuzz/` (one function per
//! target), shared with `tests/fuzz_regressions.rs`, which runs every seed
//! and every input the fuzzer ever crashed on through the same function, so
//! `cargo test` guards them without the fuzzer.
//!
//! Each check feeds arbitrary bytes to a real library entry point. The
//! contract is the brief's: bad input is an error, never a panic, and no
//! reader allocates more than the input can hold. Where a codec has an
//! encoder, what decodes must re-encode to something that decodes to the
//! same value (a bug mirrored on both ends of a wire would otherwise hide).
//! The checks `assert!` those properties; an assertion failing is a finding.
//!
//! ```
//! use mobiscan_tests::fuzz::{TARGETS, check};
//! assert!(TARGETS.iter().any(|t| t.name == "pcd"));
//! // Garbage is refused, not a crash.
//! check("pcd", b"not a cloud").unwrap();
//! ```

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::Path;

use mobiscan_algorithms::io::{ReadOptions, read_cloud_bytes};
use mobiscan_algorithms::mesh::{read_obj_bytes, read_stl_bytes};
use mobiscan_rt_control::sdo::{MAX_DATA, SdoClient, SdoJob, SdoStep};
use mobiscan_shared::arm_protocol::{
    Frame, FrameDecoder, MAX_PACKET_LEN, MAX_WIRE_LEN, decode_packet, encode_frame,
};
use mobiscan_shared::canopen::{
    CanFrame, Emcy, LINUX_FRAME_LEN, SdoRequest, SdoResponse, classify, cob, parse_nmt,
};
use mobiscan_shared::cobs;
use mobiscan_shared::config::RobotConfig;
use mobiscan_shared::lidar::LidarScan;
use mobiscan_shared::mission::{Mission, SurveyLog};
use mobiscan_shared::plan::Plan;
use mobiscan_shared::record::{
    LogReader, decode_event, decode_frame_header, decode_lidar, decode_points, decode_pose_stamped,
    decode_robot_state,
};
use mobiscan_shared::sensors::{
    ProfilePoint, ProfileView, TRACKER_LEN, TrackerPacket, encode_profile,
};

/// Largest single allocation the fuzz binaries allow. Inputs are at most
/// 16 KiB and the readers' own buffers are 1 MiB, so anything near this is
/// an allocation sized by a count in the input instead of by its bytes.
pub const ALLOCATION_CAP: usize = 128 << 20;

/// The fuzz binaries' global allocator: the system allocator, but any
/// single allocation above [`ALLOCATION_CAP`] fails. A reader that uses
/// `try_reserve` turns that into an error; an infallible allocation aborts
/// the process, which libFuzzer reports as a crash with the input saved.
/// (AddressSanitizer's `-malloc_limit_mb` does the same, but only in the
/// slower sanitizer build.)
#[derive(Debug, Clone, Copy)]
pub struct CappedAlloc;

// SAFETY: every call either fails (null, as the trait allows) or is passed
// unchanged to the system allocator, whose contract is the caller's.
unsafe impl GlobalAlloc for CappedAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if layout.size() > ALLOCATION_CAP {
            return std::ptr::null_mut();
        }
        // SAFETY: the caller's contract (non-zero size) is forwarded.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if layout.size() > ALLOCATION_CAP {
            return std::ptr::null_mut();
        }
        // SAFETY: as `alloc`.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from this allocator, i.e. from `System`.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if new_size > ALLOCATION_CAP {
            return std::ptr::null_mut();
        }
        // SAFETY: `ptr` came from `System`; the caller's contract holds.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// One fuzz target: its name (as in `tests/fuzz/Cargo.toml` and the corpus
/// folders) and its check.
#[derive(Debug, Clone, Copy)]
pub struct Target {
    /// The target's name.
    pub name: &'static str,
    /// What it feeds the bytes to.
    pub what: &'static str,
    /// The check; panics on a finding.
    pub check: fn(&[u8]),
}

/// Every fuzz target.
pub const TARGETS: [Target; 16] = [
    Target {
        name: "ply",
        what: "PLY clouds",
        check: ply,
    },
    Target {
        name: "pcd",
        what: "PCD clouds (incl. LZF)",
        check: pcd,
    },
    Target {
        name: "xyz",
        what: "XYZ/XYZN clouds",
        check: xyz,
    },
    Target {
        name: "stl",
        what: "STL meshes",
        check: stl,
    },
    Target {
        name: "obj",
        what: "OBJ meshes",
        check: obj,
    },
    Target {
        name: "robot_yaml",
        what: "robot YAML",
        check: robot_yaml,
    },
    Target {
        name: "mission_yaml",
        what: "mission YAML, survey log",
        check: mission_yaml,
    },
    Target {
        name: "plan_yaml",
        what: "PLAN.yaml",
        check: plan_yaml,
    },
    Target {
        name: "mcap",
        what: "MCAP frame-log reader",
        check: mcap,
    },
    Target {
        name: "cdr",
        what: "ROS 2 CDR messages of the log",
        check: cdr,
    },
    Target {
        name: "arm_serial",
        what: "arm serial frames (COBS, CRC)",
        check: arm_serial,
    },
    Target {
        name: "can_frames",
        what: "CAN frames, NMT/EMCY/SDO codecs, candump",
        check: can_frames,
    },
    Target {
        name: "sdo_client",
        what: "SDO transfers (rt-control client)",
        check: sdo_client,
    },
    Target {
        name: "tracker_udp",
        what: "tracker UDP packets",
        check: tracker_udp,
    },
    Target {
        name: "profile_udp",
        what: "scanner profile UDP packets",
        check: profile_udp,
    },
    Target {
        name: "lidar_udp",
        what: "LiDAR UDP packets",
        check: lidar_udp,
    },
];

/// Runs target `name`'s check on `data`.
///
/// # Errors
/// The name of no target.
pub fn check(name: &str, data: &[u8]) -> Result<(), String> {
    let target = TARGETS
        .iter()
        .find(|t| t.name == name)
        .ok_or_else(|| format!("no fuzz target {name:?}"))?;
    (target.check)(data);
    Ok(())
}

/// PLY (ascii, binary little and big endian): a cloud never holds more
/// points than the bytes allow (each takes at least one byte).
pub fn ply(data: &[u8]) {
    let options = ReadOptions { keep_f64: true };
    if let Ok(loaded) = read_cloud_bytes("fuzz.ply", data, &options) {
        assert!(loaded.cloud.len() <= data.len());
    }
}

/// PCD (ascii, binary, binary_compressed with LZF).
pub fn pcd(data: &[u8]) {
    let options = ReadOptions { keep_f64: true };
    if let Ok(loaded) = read_cloud_bytes("fuzz.pcd", data, &options) {
        // LZF expands at most ~100x; the header alone takes bytes too.
        assert!(loaded.cloud.len() <= 128 * data.len());
    }
}

/// XYZ and XYZN text; the first byte picks the flavour and `keep_f64`.
pub fn xyz(data: &[u8]) {
    let Some((&flavour, body)) = data.split_first() else {
        return;
    };
    let name = if flavour & 1 == 0 {
        "fuzz.xyz"
    } else {
        "fuzz.xyzn"
    };
    let options = ReadOptions {
        keep_f64: flavour & 2 != 0,
    };
    if let Ok(loaded) = read_cloud_bytes(name, body, &options) {
        // The shortest point line is "0 0 0" and a line end.
        assert!(loaded.cloud.len() <= body.len() / 5 + 1);
    }
}

/// STL (ascii and binary): a mesh that loads is usable.
pub fn stl(data: &[u8]) {
    if let Ok(mesh) = read_stl_bytes(Path::new("fuzz.stl"), data) {
        assert!(!mesh.triangles().is_empty());
        assert!(mesh.triangles().len() <= data.len() / 50 + 1);
        let _ = (mesh.area(), mesh.bounds());
    }
}

/// OBJ: every face index of a mesh that loads is in range.
pub fn obj(data: &[u8]) {
    if let Ok(mesh) = read_obj_bytes(Path::new("fuzz.obj"), data) {
        let n = mesh.vertices().len();
        assert!(mesh.triangles().iter().flatten().all(|&v| (v as usize) < n));
        let _ = mesh.area();
    }
}

/// The robot configuration: one that validates gives a usable model.
pub fn robot_yaml(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(config) = RobotConfig::from_yaml_str(text, "fuzz.yaml") {
        let _ = config.arm_model();
        let _ = config.base_kinematics();
    }
}

/// A mission (first byte even) or a survey scan log (odd).
pub fn mission_yaml(data: &[u8]) {
    let Some((&which, body)) = data.split_first() else {
        return;
    };
    let Ok(text) = std::str::from_utf8(body) else {
        return;
    };
    if which & 1 == 0 {
        let _ = Mission::from_yaml_str(text, "fuzz.yaml", Path::new("."));
    } else {
        let _ = SurveyLog::from_yaml_str(text, "fuzz.yaml");
    }
}

/// PLAN.yaml: a plan that loads converts to steps and survives a round
/// trip through its own YAML writer.
pub fn plan_yaml(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(plan) = Plan::from_yaml_str(text, "fuzz.yaml") else {
        return;
    };
    let _ = plan.to_steps();
    if let Ok(again) = plan.to_yaml() {
        let reloaded = Plan::from_yaml_str(&again, "again.yaml");
        assert!(
            reloaded.as_ref().is_ok_and(|r| *r == plan),
            "a valid plan did not reload to itself: {reloaded:?}\n{again}"
        );
    }
}

/// The crash-tolerant MCAP reader on arbitrary files.
pub fn mcap(data: &[u8]) {
    let Ok(mut reader) = LogReader::from_bytes("fuzz.mcap", data.to_vec()) else {
        return;
    };
    let mut items = 0usize;
    while reader.next_item().is_some() {
        items += 1;
    }
    // Every item comes from a record of at least 9 bytes.
    assert!(items <= data.len() / 9 + 1);
    assert!(reader.stats().problems.len() <= 32);
}

/// The log's CDR decoders, one per message type (the first byte picks it).
pub fn cdr(data: &[u8]) {
    let Some((&which, body)) = data.split_first() else {
        return;
    };
    match which % 6 {
        0 => drop(decode_frame_header(body)),
        1 => {
            let mut points = Vec::new();
            if decode_points(body, &mut points).is_ok() {
                assert!(points.len() <= body.len() / 16);
            }
        }
        2 => drop(decode_pose_stamped(body)),
        3 => drop(decode_lidar(body)),
        4 => drop(decode_event(body)),
        _ => drop(decode_robot_state(body)),
    }
}

fn arm_round_trip(frame: &Frame) {
    let mut wire = [0u8; MAX_WIRE_LEN];
    let encoded = encode_frame(frame, &mut wire);
    assert!(encoded.is_ok(), "a decoded frame did not encode: {frame:?}");
    let n = encoded.unwrap_or(0);
    let mut decoder = FrameDecoder::new();
    let mut got = None;
    decoder.push_bytes(&wire[..n], |r| got = Some(r));
    assert_eq!(got, Some(Ok(*frame)));
}

/// The arm's serial framing: the stream decoder over the whole input, the
/// packet decoder on the raw bytes, and COBS alone.
pub fn arm_serial(data: &[u8]) {
    let mut decoder = FrameDecoder::new();
    decoder.push_bytes(data, |r| {
        if let Ok(frame) = r {
            arm_round_trip(&frame);
        }
    });
    let stats = decoder.stats();
    assert!(stats.frames + stats.crc_errors + stats.framing_errors <= data.len() as u64);
    if let Ok(frame) = decode_packet(data) {
        arm_round_trip(&frame);
    }
    let mut out = [0u8; 4 * MAX_PACKET_LEN];
    let chunk = &data[..data.len().min(2 * MAX_PACKET_LEN)];
    if let Ok(n) = cobs::decode(chunk, &mut out) {
        let mut enc = [0u8; 8 * MAX_PACKET_LEN];
        let m = cobs::encode(&out[..n], &mut enc);
        assert!(m.is_ok(), "decoded COBS did not re-encode");
        let m = m.unwrap_or(0);
        assert!(m <= cobs::max_encoded_len(n));
        let mut back = [0u8; 4 * MAX_PACKET_LEN];
        assert_eq!(cobs::decode(&enc[..m], &mut back).ok(), Some(n));
        assert_eq!(&back[..n], &out[..n]);
    }
}

fn can_codecs(f: &CanFrame) {
    let _ = classify(f.id);
    let _ = parse_nmt(f);
    let node = (f.id & 0x7F) as u8;
    if let Some(e) = Emcy::parse(f) {
        assert_eq!(Emcy::parse(&e.to_frame(node)), Some(e));
    }
    if let Some(r) = SdoRequest::parse(f) {
        assert_eq!(SdoRequest::parse(&r.to_frame(node)), Some(r));
    }
    if let Some(r) = SdoResponse::parse(f) {
        assert_eq!(SdoResponse::parse(&r.to_frame(node)), Some(r));
    }
}

/// CAN: Linux `can_frame`s, every 8 bytes as a payload, candump lines.
pub fn can_frames(data: &[u8]) {
    for raw in data.chunks(LINUX_FRAME_LEN) {
        if let Ok(f) = CanFrame::from_linux_bytes(raw) {
            assert_eq!(CanFrame::from_linux_bytes(&f.to_linux_bytes()), Ok(f));
            can_codecs(&f);
        }
    }
    for (i, payload) in data.chunks(8).enumerate() {
        let id = (i as u32).wrapping_mul(0x81) & 0x7FF;
        if let Ok(f) = CanFrame::try_new(id, payload) {
            can_codecs(&f);
        }
    }
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    for line in text.lines() {
        if let Ok((t_us, f)) = CanFrame::parse_candump_line(line) {
            let mut out = [0u8; 30];
            let n = f.write_candump(&mut out);
            assert!(n.is_some(), "a parsed frame did not format: {f:?}");
            let body = String::from_utf8_lossy(&out[..n.unwrap_or(0)]);
            let again = format!("({}.{:06}) can0 {body}", t_us / 1_000_000, t_us % 1_000_000);
            assert_eq!(
                CanFrame::parse_candump_line(&again),
                Ok((t_us, f)),
                "{line:?}"
            );
            can_codecs(&f);
        }
    }
}

const SDO_NODE: u8 = 5;
const SDO_TIMEOUT_NS: u64 = 1_000;
const SDO_RETRIES: u8 = 2;

fn sdo_job(b: &[u8; 8]) -> SdoJob {
    let index = u16::from_le_bytes([b[1], b[2]]);
    let sub = b[3];
    match b[0] % 3 {
        0 => SdoJob::Write {
            index,
            sub,
            data: [b[4], b[5], b[6], b[7]],
            len: 1 + b[4] % 4,
        },
        1 => {
            let mut data = heapless::Vec::<u8, MAX_DATA>::new();
            for i in 0..usize::from(b[5]) % (MAX_DATA + 1) {
                let _ = data.push(i as u8 ^ b[6]);
            }
            SdoJob::WriteSegmented { index, sub, data }
        }
        _ => SdoJob::Read { index, sub },
    }
}

fn sdo_sent(f: &CanFrame) {
    assert_eq!(f.id, u32::from(cob::SDO_RX + u16::from(SDO_NODE)));
    assert_eq!(f.len, 8);
}

/// rt-control's SDO client driven by bytes: 8 bytes pick a transfer, then
/// 9-byte events follow (first byte's bit 7 set: time passes by the low
/// bits x 100 ns; else the next 8 bytes are the server's response). The
/// client never sends for another node, never retries past its budget, and
/// always accepts a new job once idle.
pub fn sdo_client(data: &[u8]) {
    let Some((head, events)) = data.split_first_chunk::<8>() else {
        return;
    };
    let mut client = SdoClient::new(SDO_NODE, SDO_TIMEOUT_NS, SDO_RETRIES);
    let mut now = 0u64;
    let first = client.start(sdo_job(head), now);
    assert!(first.is_ok(), "an idle client refused a job");
    if let Ok(f) = first {
        sdo_sent(&f);
    }
    let mut silent_timeouts = 0u32;
    for ev in events.chunks(9) {
        let step = if ev[0] & 0x80 != 0 || ev.len() < 9 {
            now += u64::from(ev[0] & 0x7F) * 100;
            let step = client.poll(now);
            if matches!(step, SdoStep::Send(_)) {
                silent_timeouts += 1;
            }
            step
        } else {
            let mut bytes = [0u8; 8];
            bytes.copy_from_slice(&ev[1..9]);
            let frame = CanFrame::new(cob::SDO_TX + u16::from(SDO_NODE), bytes, 8);
            now += 10;
            silent_timeouts = 0;
            match SdoResponse::parse(&frame) {
                Some(resp) => client.on_response(&resp, now),
                None => continue,
            }
        };
        if let SdoStep::Send(f) | SdoStep::AbortAndDone(f, _) = step {
            sdo_sent(&f);
        }
        assert!(
            silent_timeouts <= u32::from(SDO_RETRIES),
            "retried past its budget"
        );
        if !client.busy() {
            let mut next = [0u8; 8];
            for (i, slot) in next.iter_mut().enumerate() {
                *slot = ev[i % ev.len()];
            }
            let started = client.start(sdo_job(&next), now);
            assert!(started.is_ok(), "an idle client refused a job");
            if let Ok(f) = started {
                sdo_sent(&f);
            }
            silent_timeouts = 0;
        }
    }
}

/// Tracker datagrams: what decodes re-encodes to the same bytes.
pub fn tracker_udp(data: &[u8]) {
    if let Ok(p) = TrackerPacket::decode(data) {
        let mut out = [0u8; TRACKER_LEN];
        p.encode(&mut out);
        assert_eq!(&out[..], data);
    }
}

/// Scanner profiles: a view reads every point in place and re-encodes to
/// the same bytes.
pub fn profile_udp(data: &[u8]) {
    if let Ok(view) = ProfileView::parse(data) {
        let points: Vec<ProfilePoint> = view.points().collect();
        assert_eq!(points.len(), usize::from(view.header.count));
        let mut out = vec![0u8; data.len()];
        let n = encode_profile(&view.header, &points, &mut out);
        assert_eq!(n.ok(), Some(data.len()));
        assert_eq!(out, data);
    }
}

/// LiDAR datagrams: what decodes re-encodes to a datagram of the same
/// length that decodes to the same scan.
pub fn lidar_udp(data: &[u8]) {
    if let Ok(scan) = LidarScan::decode(data) {
        let mut out = vec![0u8; data.len()];
        let n = scan.encode(&mut out);
        assert_eq!(n.ok(), Some(data.len()));
        assert_eq!(LidarScan::decode(&out), Ok(scan));
    }
}
