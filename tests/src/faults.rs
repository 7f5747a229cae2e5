//! Support for the fault-injection, soak, ceiling and permission tests
//! (`tests/tests/{faults,soak,permissions,rt_sim}.rs`), on top of [`harness`]:
//! what a recorded log holds against what rt-control reports, fusable
//! frames against the simulator's truth, resource limits set in the child
//! before `exec` (file size, address space, open files), and what a process
//! holds according to `/proc` (memory, descriptors, network sockets).
//!
//! The test files include this module with `#[path]` (it is not part of
//! the library: nothing outside these tests needs it).
//!
//! [`harness`]: mobiscan_tests::harness

#![allow(dead_code, clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use mobiscan_shared::frame::FrameHeader;
use mobiscan_shared::record::{LogItem, LogReader};
use mobiscan_tests::harness::{Rig, bin};
use serde_json::Value;
use std::collections::{HashMap, HashSet};
use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

/// Generous limit for a short mission of real processes on a loaded VM.
pub const MISSION_LIMIT: Duration = Duration::from_secs(180);

/// The faults rt-control latched, in order (`fault_history` of its summary).
pub fn fault_names(rt: &Value) -> Vec<String> {
    rt["fault_history"]
        .as_array()
        .unwrap_or_else(|| panic!("no fault_history in {rt}"))
        .iter()
        .map(|f| f["fault"].as_str().unwrap().to_string())
        .collect()
}

/// `v` as f64 (panics showing the value when it is not a number).
pub fn number(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// `rt-control log-stats LOG --json`: what a (possibly cut-off) log holds.
pub fn log_stats(log: &Path) -> Value {
    let out = Command::new(bin("rt-control").unwrap())
        .arg("log-stats")
        .arg(log)
        .arg("--json")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "log-stats {}: {}",
        log.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// `v[k]` as u64 (panics naming the key when missing).
pub fn n(v: &Value, k: &str) -> u64 {
    v[k].as_u64()
        .unwrap_or_else(|| panic!("{k} missing in {v}"))
}

/// No lost recorded data: the log opens without a damaged chunk, and holds
/// every frame rt-control reports as recorded (`frames_durable`; all of
/// `frames` when the recording did not fail, and then with its footer).
/// Returns the log's statistics.
pub fn assert_recorded(rt: &Value, log: &Path) -> Value {
    let st = &rt["recording"]["stats"];
    let l = log_stats(log);
    assert_eq!(n(&l, "chunks_bad"), 0, "{l}");
    assert_eq!(n(&l, "messages_bad"), 0, "{l}");
    assert!(
        n(&l, "frames") >= n(st, "frames_durable"),
        "the log lost frames rt-control reported as recorded: {l} vs {st}"
    );
    if st["failed"] == false {
        assert_eq!(n(&l, "frames"), n(st, "frames"), "{l} vs {st}");
        assert_eq!(n(st, "frames_durable"), n(st, "frames"), "{st}");
        assert!(l["has_footer"].as_bool().unwrap(), "{l}");
        // Every frame that was stamped went to the recorder.
        assert_eq!(n(st, "frames"), n(&rt["sensors"], "frames"), "{st}");
        assert_eq!(n(&rt["sensors"], "record_dropped"), 0, "{}", rt["sensors"]);
    }
    assert_eq!(n(&l, "frames_incomplete"), 0, "{l}");
    l
}

/// The frame headers of a log, in file order.
pub fn frame_headers(log: &Path) -> Vec<FrameHeader> {
    let mut r = LogReader::open(log).unwrap();
    let mut out = Vec::new();
    while let Some(item) = r.next_item() {
        if let LogItem::Frame(f) = item {
            out.push(f.header);
        }
    }
    out
}

/// One profile's ground truth from the simulator's `truth.jsonl`.
#[derive(Debug, Clone, Copy)]
pub struct Truth {
    /// True exposure time, host clock, ns.
    pub host_time_ns: i64,
    /// True scanner position in the world, m.
    pub position: [f64; 3],
}

/// The simulator's per-profile truth, by scanner sequence number.
pub fn truth(rig: &Rig) -> HashMap<u32, Truth> {
    let text = std::fs::read_to_string(rig.path("truth.jsonl")).unwrap();
    text.lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .map(|t| {
            let p = &t["world_from_scanner"]["translation"];
            (
                t["seq"].as_u64().unwrap() as u32,
                Truth {
                    host_time_ns: t["host_time_ns"].as_i64().unwrap(),
                    position: [0, 1, 2].map(|i| p[i].as_f64().unwrap()),
                },
            )
        })
        .collect()
}

/// Every fusable frame carries the pose and time the simulator's truth
/// says (within 1 mm and 2 ms: tracker noise, interpolation, a moving arm),
/// whatever faults hit the tracker or the clocks. Returns how many fusable
/// frames were checked.
pub fn assert_fusable_frames_match_truth(
    headers: &[FrameHeader],
    truth: &HashMap<u32, Truth>,
) -> usize {
    let mut checked = 0;
    for h in headers.iter().filter(|h| h.fusable()) {
        let t = truth
            .get(&h.scanner_seq)
            .unwrap_or_else(|| panic!("no truth for scanner seq {}", h.scanner_seq));
        let p = h.world_from_scanner.translation;
        let e = (0..3)
            .map(|i| (p[i] - t.position[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(
            e < 1e-3,
            "fusable frame {} (seq {}) is {e} m off the truth (flags {:#x})",
            h.frame_id,
            h.scanner_seq,
            h.flags
        );
        let dt = (h.host_time_ns as i64 - t.host_time_ns).abs();
        assert!(
            dt < 2_000_000,
            "fusable frame {} stamped {dt} ns off its exposure",
            h.frame_id
        );
        checked += 1;
    }
    checked
}

/// Frame ids of a log go up by one; no scanner profile appears twice.
pub fn assert_frames_unique_and_in_order(headers: &[FrameHeader]) {
    for w in headers.windows(2) {
        assert_eq!(w[1].frame_id, w[0].frame_id + 1, "frame ids not contiguous");
    }
    let seqs: HashSet<u32> = headers.iter().map(|h| h.scanner_seq).collect();
    assert_eq!(seqs.len(), headers.len(), "a profile was recorded twice");
}

/// Resource limits applied in the child between `fork` and `exec`.
#[derive(Debug, Clone, Copy, Default)]
pub struct Limits {
    /// `RLIMIT_FSIZE`, bytes: writes past it fail with `EFBIG` (with
    /// `SIGXFSZ` ignored), as on a full disk.
    pub file_size: Option<u64>,
    /// `RLIMIT_AS`, bytes: the address-space ceiling.
    pub address_space: Option<u64>,
    /// `RLIMIT_NOFILE`: the open-file ceiling.
    pub open_files: Option<u64>,
}

/// Applies `limits` to `cmd`'s child (what `prlimit --fsize/--as/--nofile`
/// would do, without depending on util-linux being installed).
pub fn limit(cmd: &mut Command, limits: Limits) {
    // SAFETY: the closure only calls async-signal-safe functions
    // (setrlimit, signal) on plain data, between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            let set = |res, v: u64| {
                let l = libc::rlimit {
                    rlim_cur: v,
                    rlim_max: v,
                };
                if libc::setrlimit(res, &l) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            };
            if let Some(v) = limits.file_size {
                // A full disk returns ENOSPC; past RLIMIT_FSIZE the kernel
                // would kill the process with SIGXFSZ unless it is ignored,
                // and then returns EFBIG: the same failed write.
                libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
                set(libc::RLIMIT_FSIZE, v)?;
            }
            if let Some(v) = limits.address_space {
                set(libc::RLIMIT_AS, v)?;
            }
            if let Some(v) = limits.open_files {
                set(libc::RLIMIT_NOFILE, v)?;
            }
            Ok(())
        });
    }
}

/// What a process holds, from `/proc/PID`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Usage {
    /// Resident set, KiB (`VmRSS`).
    pub rss_kb: u64,
    /// Peak resident set, KiB (`VmHWM`).
    pub hwm_kb: u64,
    /// Open file descriptors.
    pub fds: u64,
}

/// The usage of `pid`, `None` once it is gone.
pub fn usage(pid: u32) -> Option<Usage> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let kb = |key: &str| {
        status
            .lines()
            .find_map(|l| l.strip_prefix(key))
            .and_then(|v| v.split_whitespace().next())
            .and_then(|v| v.parse::<u64>().ok())
    };
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd")).ok()?.count() as u64;
    Some(Usage {
        rss_kb: kb("VmRSS:")?,
        hwm_kb: kb("VmHWM:")?,
        fds,
    })
}

/// Inodes of the sockets `pid` holds open (`/proc/PID/fd` → `socket:[N]`).
pub fn socket_inodes(pid: u32) -> HashSet<u64> {
    let Ok(dir) = std::fs::read_dir(format!("/proc/{pid}/fd")) else {
        return HashSet::new();
    };
    dir.filter_map(|e| std::fs::read_link(e.ok()?.path()).ok())
        .filter_map(|t| {
            let s = t.to_str()?;
            s.strip_prefix("socket:[")?.strip_suffix(']')?.parse().ok()
        })
        .collect()
}

/// A network socket found in `/proc/net/{tcp,tcp6,udp,udp6}`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NetSocket {
    /// `tcp` or `udp`.
    pub proto: &'static str,
    /// Local address and port.
    pub local: SocketAddr,
    /// TCP in state LISTEN (`0A`); every bound UDP socket receives from
    /// anyone, so it counts as listening.
    pub listening: bool,
    /// The socket's inode.
    pub inode: u64,
}

fn parse_addr(hex: &str) -> Option<SocketAddr> {
    let (ip, port) = hex.split_once(':')?;
    let port = u16::from_str_radix(port, 16).ok()?;
    let ip = match ip.len() {
        8 => IpAddr::V4(Ipv4Addr::from(
            u32::from_str_radix(ip, 16).ok()?.swap_bytes(),
        )),
        32 => {
            // Four host-order (little-endian) 32-bit words.
            let mut b = [0u8; 16];
            for w in 0..4 {
                let v = u32::from_str_radix(&ip[8 * w..8 * w + 8], 16).ok()?;
                b[4 * w..4 * w + 4].copy_from_slice(&v.to_le_bytes());
            }
            IpAddr::V6(Ipv6Addr::from(b))
        }
        _ => return None,
    };
    Some(SocketAddr::new(ip, port))
}

/// The network sockets among `inodes` (Unix sockets are not listed).
pub fn net_sockets(inodes: &HashSet<u64>) -> Vec<NetSocket> {
    let mut out = Vec::new();
    for (file, proto) in [
        ("/proc/net/tcp", "tcp"),
        ("/proc/net/tcp6", "tcp"),
        ("/proc/net/udp", "udp"),
        ("/proc/net/udp6", "udp"),
    ] {
        let Ok(text) = std::fs::read_to_string(file) else {
            continue;
        };
        for line in text.lines().skip(1) {
            let f: Vec<&str> = line.split_whitespace().collect();
            if f.len() < 10 {
                continue;
            }
            let Ok(inode) = f[9].parse::<u64>() else {
                continue;
            };
            if !inodes.contains(&inode) {
                continue;
            }
            let Some(local) = parse_addr(f[1]) else {
                continue;
            };
            out.push(NetSocket {
                proto,
                local,
                listening: proto == "udp" || f[3] == "0A",
                inode,
            });
        }
    }
    out
}

/// Files under `dir` (recursively) whose names pass `keep`: path, mode.
pub fn files_with_modes(dir: &Path, keep: &dyn Fn(&Path) -> bool) -> Vec<(PathBuf, u32)> {
    use std::os::unix::fs::PermissionsExt;
    let mut out = Vec::new();
    let Ok(rd) = std::fs::read_dir(dir) else {
        return out;
    };
    for e in rd.flatten() {
        let p = e.path();
        let Ok(md) = std::fs::symlink_metadata(&p) else {
            continue;
        };
        if md.file_type().is_symlink() {
            continue;
        }
        if md.is_dir() {
            if keep(&p) {
                out.push((p.clone(), md.permissions().mode() & 0o7777));
            }
            out.extend(files_with_modes(&p, keep));
        } else if keep(&p) {
            out.push((p, md.permissions().mode() & 0o7777));
        }
    }
    out
}

/// The mission events of a log, in file order: (kind, value).
pub fn log_events(log: &Path) -> Vec<(u32, u32)> {
    let mut r = LogReader::open(log).unwrap();
    let mut out = Vec::new();
    while let Some(item) = r.next_item() {
        if let LogItem::Event(e) = item {
            out.push((e.kind, e.value));
        }
    }
    out
}

/// The iceoryx2 files in `/dev/shm` that `pid` maps or holds open.
pub fn shm_held(pid: u32) -> HashSet<PathBuf> {
    let mut out = HashSet::new();
    if let Ok(maps) = std::fs::read_to_string(format!("/proc/{pid}/maps")) {
        for l in maps.lines() {
            if let Some(i) = l.find("/dev/shm/iox2_") {
                out.insert(PathBuf::from(l[i..].trim_end_matches(" (deleted)")));
            }
        }
    }
    if let Ok(dir) = std::fs::read_dir(format!("/proc/{pid}/fd")) {
        for e in dir.flatten() {
            if let Ok(t) = std::fs::read_link(e.path())
                && t.starts_with("/dev/shm/iox2_")
            {
                out.insert(t);
            }
        }
    }
    out
}

/// Mean of the first and of the last third of `v` (at least one each).
pub fn thirds(v: &[f64]) -> (f64, f64) {
    let k = (v.len() / 3).max(1);
    let mean = |s: &[f64]| s.iter().sum::<f64>() / s.len().max(1) as f64;
    (
        mean(&v[..k.min(v.len())]),
        mean(&v[v.len().saturating_sub(k)..]),
    )
}
