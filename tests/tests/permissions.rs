//! Least privilege, checked after a real mission (sim + rt-control
//! `--record` + processing serve):
//!
//! - Policy: nothing either process leaves is world-writable, and nothing
//!   holding scan data is world-readable: the recorder creates its MCAP log
//!   0640 whatever the umask (`mobiscan_shared::record::LOG_MODE`),
//!   processing's outputs follow the umask and the systemd units set
//!   `UMask=0027` (so serve runs under umask 027 here, as there), and
//!   iceoryx2 makes its segments and registry owner-only (0600 files, 0750
//!   directories). The one file iceoryx2 0.10 makes world-read-writable on
//!   purpose (`enable_global_access`) is its global node counter,
//!   `/dev/shm/iox2_*_node.*.global_mgmt`: 16 bytes, no data; it is allowed
//!   by name and size, so any other world-accessible file fails.
//! - The processes open no network listener but the configured ones:
//!   rt-control binds exactly its LiDAR, tracker and scanner UDP ports on
//!   the configured (loopback) address and no TCP socket; serve no network
//!   socket at all (`/proc/net/{tcp,tcp6,udp,udp6}` against the sockets in
//!   `/proc/PID/fd`).
//! - As an unprivileged user: only where a user may be created (root with
//!   `CI=true`), otherwise skipped with a message.
//!
//! Needs `cargo build --release --workspace --bins`.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

#[path = "../src/faults.rs"]
mod faults;

use faults::{MISSION_LIMIT, NetSocket, files_with_modes, n, net_sockets, socket_inodes};
use mobiscan_tests::harness::{Proc, Rig, SimOptions, one_at_a_time, wait_until};
use std::collections::HashSet;
use std::net::SocketAddr;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant, SystemTime};

fn with_umask(cmd: &mut Command, mask: u32) {
    // SAFETY: umask is async-signal-safe; called between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            libc::umask(mask);
            Ok(())
        });
    }
}

fn is_global_mgmt(p: &Path, len: u64) -> bool {
    let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
    p.starts_with("/dev/shm")
        && name.starts_with("iox2_")
        && name.contains("_node.")
        && name.ends_with(".global_mgmt")
        && len <= 64
}

/// The iceoryx2 files (segments in `/dev/shm`, registry in
/// `/tmp/iceoryx2`) changed since `since`, with their modes.
fn iceoryx2_files(since: SystemTime) -> Vec<(PathBuf, u32)> {
    let recent = |p: &Path| {
        std::fs::symlink_metadata(p)
            .and_then(|m| m.modified())
            .is_ok_and(|t| t >= since)
    };
    let mut v = files_with_modes(Path::new("/dev/shm"), &|p| {
        p.file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.starts_with("iox2_"))
            && recent(p)
    });
    v.extend(files_with_modes(&mobiscan_shared::ipc::root_dir(), &|p| {
        recent(p)
    }));
    v
}

/// The network sockets `pid` holds and the iceoryx2 files that exist,
/// sampled until it exits (the receiver threads bind their sockets after
/// start-up; iceoryx2 removes its files when the processes end).
fn sample_while_running(p: &mut Proc, since: SystemTime) -> (Vec<NetSocket>, Vec<(PathBuf, u32)>) {
    let mut seen: Vec<NetSocket> = Vec::new();
    let mut files: std::collections::BTreeMap<PathBuf, u32> = Default::default();
    let t0 = Instant::now();
    while p.running() && t0.elapsed() < MISSION_LIMIT {
        for s in net_sockets(&socket_inodes(p.id())) {
            if !seen.contains(&s) {
                seen.push(s);
            }
        }
        for (f, m) in iceoryx2_files(since) {
            // The widest mode a file was seen with.
            *files.entry(f).or_insert(0) |= m;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    (seen, files.into_iter().collect())
}

#[test]
fn files_are_not_world_accessible_and_only_configured_ports_listen() {
    let _one = one_at_a_time();
    let started = SystemTime::now() - Duration::from_secs(1);
    let mut rig = Rig::start("perm", &SimOptions::sensors().args(&["--points", "2000"])).unwrap();
    let out = rig.path("fused");
    let mut serve_cmd = rig.command("processing").unwrap();
    serve_cmd
        .args(["serve", "--config"])
        .arg(rig.config())
        .arg("--out")
        .arg(&out)
        .args(["--exit-on-complete", "--json"]);
    with_umask(&mut serve_cmd, 0o027);
    let serve = rig.spawn("serve", &mut serve_cmd).unwrap();
    let serve_log = rig.path("serve.stderr");
    wait_until("serve to start", Duration::from_secs(10), || {
        std::fs::metadata(&serve_log).is_ok_and(|m| m.len() > 0)
    })
    .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let serve_sockets = net_sockets(&socket_inodes(serve.id()));
    let log = rig.path("log.mcap");
    let mut rt_cmd = rig.rt_command().unwrap();
    rt_cmd
        .args(["--exit-when-done", "--json", "--record"])
        .arg(&log)
        .args([
            "--step",
            "arm-joints:0.3,-0.3,0.5,0.0,0.6,0.0",
            "--step",
            "wait:1",
        ]);
    // rt-control keeps the test's umask (022): the recorder narrows the log itself.
    let mut rt = rig.spawn("rt-control", &mut rt_cmd).unwrap();
    let (rt_sockets, mut iox) = sample_while_running(&mut rt, started);
    let rt_json = rt.json(MISSION_LIMIT).unwrap();
    let fused = serve.json(Duration::from_secs(120)).unwrap();
    let _ = rig.stop_sim();
    assert_eq!(rt_json["phase"], "done", "{}", rt_json["fault_history"]);
    assert!(n(&fused["frames"], "fused") > 100, "{fused}");

    // Network: only the configured device ports, on the configured address.
    let args: Vec<String> = rt_cmd
        .get_args()
        .map(|a| a.to_string_lossy().into_owned())
        .collect();
    let configured: HashSet<SocketAddr> = args
        .windows(2)
        .filter(|w| {
            matches!(
                w[0].as_str(),
                "--lidar-bind" | "--tracker-bind" | "--scanner-bind"
            )
        })
        .map(|w| w[1].parse().unwrap())
        .collect();
    assert_eq!(configured.len(), 3, "{args:?}");
    assert!(
        rt_sockets.iter().all(|s| s.proto == "udp"),
        "rt-control opened TCP: {rt_sockets:?}"
    );
    let udp: HashSet<SocketAddr> = rt_sockets.iter().map(|s| s.local).collect();
    assert_eq!(
        udp, configured,
        "LiDAR, tracker and scanner only, where configured"
    );
    assert!(
        serve_sockets.is_empty(),
        "serve opened network sockets: {serve_sockets:?}"
    );

    // Files: the log, processing's outputs, what rt-control put in the run
    // directory, and every iceoryx2 file created since this test started.
    let mut checked: Vec<(PathBuf, u32)> = Vec::new();
    use std::os::unix::fs::PermissionsExt;
    let log_mode = std::fs::metadata(&log).unwrap().permissions().mode() & 0o777;
    assert_eq!(log_mode & 0o007, 0, "log.mcap is {log_mode:o}");
    checked.push((log, log_mode));
    let outputs = files_with_modes(&out, &|_| true);
    assert!(outputs.len() >= 3, "{outputs:?}");
    for (p, m) in &outputs {
        assert_eq!(m & 0o007, 0, "{} is {m:o}", p.display());
    }
    checked.extend(outputs);
    let rt_files = files_with_modes(rig.dir(), &|p| {
        p.file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.ends_with("-rt.sock") || n == "rt-ctl.sock")
    });
    for (p, m) in &rt_files {
        assert_eq!(m & 0o002, 0, "{} is {m:o}", p.display());
    }
    // Seen during the run, and what is left after it.
    iox.extend(iceoryx2_files(started));
    let shm_segments = iox
        .iter()
        .filter(|(p, _)| p.starts_with("/dev/shm"))
        .count();
    assert!(shm_segments >= 4, "no iceoryx2 segments seen: {iox:?}");
    let mut exceptions = Vec::new();
    for (p, m) in &iox {
        let len = std::fs::metadata(p).map_or(0, |md| md.len());
        if m & 0o006 != 0 && is_global_mgmt(p, len) {
            exceptions.push(p.clone());
            continue;
        }
        assert_eq!(m & 0o006, 0, "{} is {m:o}", p.display());
    }
    checked.extend(iox);
    eprintln!(
        "permissions: {} files checked, rt-control listens on {udp:?}, serve on nothing; \
         iceoryx2's world-accessible node counter allowed: {exceptions:?}",
        checked.len()
    );
}

#[test]
fn runs_as_an_unprivileged_user() {
    // SAFETY: plain syscall.
    let root = unsafe { libc::geteuid() } == 0;
    let ci = std::env::var("CI").is_ok_and(|v| v == "true");
    if !(root && ci) {
        assert!(
            !mobiscan_shared::data::DataDir::locate().is_required(),
            "runs_as_an_unprivileged_user must run under CI: it needs root and CI=true \
             to create a user (root: {root}, CI=true: {ci})"
        );
        eprintln!(
            "SKIP runs_as_an_unprivileged_user: needs root with CI=true to create a user \
             (the systemd units run both processes as user mobiscan)"
        );
        return;
    }
    // Re-run the mission test in this binary as a fresh unprivileged user:
    // every process it starts (sim, rt-control, serve) inherits the user.
    // Not beside this binary's own mission (the guard is per process: the
    // child's mission runs while this one holds it).
    let _one = one_at_a_time();
    let user = "mobiscan-ci";
    let _ = Command::new("useradd")
        .args([
            "--system",
            "--no-create-home",
            "--shell",
            "/usr/sbin/nologin",
            user,
        ])
        .status();
    let id = |flag: &str| -> u32 {
        let o = Command::new("id").args([flag, user]).output().unwrap();
        String::from_utf8_lossy(&o.stdout).trim().parse().unwrap()
    };
    let (uid, gid) = (id("-u"), id("-g"));
    let exe = std::env::current_exe().unwrap();
    let home = tempfile::tempdir().unwrap();
    std::os::unix::fs::chown(home.path(), Some(uid), Some(gid)).unwrap();
    // iceoryx2 lets only its registry's owner use it, and root's earlier
    // tests own /tmp/iceoryx2: the user gets a fresh registry of its own
    // (on the robot the services create theirs as `mobiscan` from the
    // start), and its own service names.
    let registry = home.path().join("iceoryx2");
    let o = Command::new(exe)
        .args([
            "--exact",
            "files_are_not_world_accessible_and_only_configured_ports_listen",
            "--nocapture",
        ])
        .env("TMPDIR", home.path())
        .env("HOME", home.path())
        .env(mobiscan_shared::ipc::ROOT_ENV, &registry)
        .env(
            mobiscan_shared::ipc::PREFIX_ENV,
            format!("as-user-{}", std::process::id()),
        )
        .uid(uid)
        .gid(gid)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "as {user}: {stdout}\n{stderr}");
    // It ran (not filtered out or skipped) and used its own registry.
    assert!(stdout.contains("1 passed"), "as {user}: {stdout}\n{stderr}");
    assert!(
        std::fs::metadata(&registry).is_ok_and(|m| {
            use std::os::unix::fs::MetadataExt;
            m.uid() == uid
        }),
        "as {user}: no registry of its own at {}",
        registry.display()
    );
}
