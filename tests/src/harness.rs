//! Starting mobiscan's binaries as real processes for the cross-process
//! tests: the simulator with its temp directory and free ports
//! ([`Rig`]), rt-control and processing pointed at it, and a guard
//! ([`Proc`]) that kills and reaps its child when dropped, so a failing
//! assertion never leaves processes behind.
//!
//! Two test runs on one machine must not meet: every [`Rig`] takes free
//! UDP ports from the kernel (bind port 0, read it back) and its own
//! iceoryx2 service prefix (`MOBISCAN_IPC_PREFIX`, [`unique_prefix`]),
//! which it sets on every command it builds.
//!
//! ```
//! use mobiscan_tests::harness::{Proc, free_udp_port, unique_prefix};
//! use std::process::{Command, Stdio};
//! use std::time::Duration;
//! let a = unique_prefix("doc");
//! assert_ne!(a, unique_prefix("doc"), "one prefix per call");
//! assert_ne!(free_udp_port().unwrap(), 0);
//! // A child that would outlive the test is killed when its guard drops.
//! let pid = {
//!     let sleeper = Proc::spawn("sleep", Command::new("sleep").arg("60")).unwrap();
//!     sleeper.id()
//! };
//! assert!(!std::path::Path::new(&format!("/proc/{pid}")).exists());
//! // A child that ends is waited for with a deadline.
//! let mut echo = Command::new("echo");
//! echo.arg("{\"ok\": 1}").stdout(Stdio::piped());
//! let out = Proc::spawn("echo", &mut echo)
//!     .unwrap()
//!     .json(Duration::from_secs(10))
//!     .unwrap();
//! assert_eq!(out["ok"], 1);
//! ```

use std::fs::File;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use serde_json::Value;

/// Environment variable both rt-control and processing read their
/// iceoryx2 service prefix from.
pub const PREFIX_ENV: &str = "MOBISCAN_IPC_PREFIX";

/// Why a process could not be started, waited for or read.
#[derive(Debug, thiserror::Error)]
pub enum HarnessError {
    /// A workspace binary is not built.
    #[error("{0} missing: run `cargo build --release --workspace --bins` first")]
    MissingBinary(PathBuf),
    /// A process could not be spawned.
    #[error("cannot start {name}: {source}")]
    Spawn {
        /// What was started.
        name: String,
        /// The cause.
        source: std::io::Error,
    },
    /// Something did not happen in time.
    #[error("timed out after {secs:.0} s waiting for {what}")]
    Timeout {
        /// What was waited for.
        what: String,
        /// The limit.
        secs: f64,
    },
    /// A process exited unsuccessfully.
    #[error("{name} exited with {status}: {stderr}")]
    Failed {
        /// Which process.
        name: String,
        /// Its exit status.
        status: ExitStatus,
        /// Its standard error (or its log's tail).
        stderr: String,
    },
    /// A process's standard output was not the JSON object expected.
    #[error("{name} printed no JSON ({source}): {stderr}")]
    Json {
        /// Which process.
        name: String,
        /// The parse error.
        source: serde_json::Error,
        /// Its standard error.
        stderr: String,
    },
    /// A file or socket operation failed.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The cause.
        source: std::io::Error,
    },
}

fn io_err(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> HarnessError {
    let what = what.into();
    move |source| HarnessError::Io { what, source }
}

/// Path of a workspace binary built in the same profile as the tests
/// (it may not exist; see [`bin`]).
pub fn binary(name: &str) -> PathBuf {
    // tests/ sits beside the other crates; binaries land in the shared
    // target dir, in the profile folder that holds this test executable.
    let mut dir = std::env::current_exe().unwrap_or_default();
    dir.pop();
    if dir.ends_with("deps") {
        dir.pop();
    }
    dir.join(name)
}

/// [`binary`], checked to exist.
///
/// # Errors
/// [`HarnessError::MissingBinary`].
pub fn bin(name: &str) -> Result<PathBuf, HarnessError> {
    let p = binary(name);
    if p.exists() {
        Ok(p)
    } else {
        Err(HarnessError::MissingBinary(p))
    }
}

/// The workspace's robot configuration (`config/robot.yaml`).
pub fn config_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join("config")
        .join("robot.yaml")
}

/// A UDP port on 127.0.0.1 that was free a moment ago (the kernel's pick
/// for port 0; released again for the process under test to bind).
///
/// # Errors
/// [`HarnessError::Io`].
pub fn free_udp_port() -> Result<u16, HarnessError> {
    let s = std::net::UdpSocket::bind("127.0.0.1:0").map_err(io_err("bind UDP port 0"))?;
    Ok(s.local_addr().map_err(io_err("UDP local address"))?.port())
}

/// A TCP port on 127.0.0.1 that was free a moment ago (see [`free_udp_port`]).
///
/// # Errors
/// [`HarnessError::Io`].
pub fn free_tcp_port() -> Result<u16, HarnessError> {
    let s = std::net::TcpListener::bind("127.0.0.1:0").map_err(io_err("bind TCP port 0"))?;
    Ok(s.local_addr().map_err(io_err("TCP local address"))?.port())
}

/// An iceoryx2 service prefix no other test, in this or another process,
/// uses: tag, process id, a counter and the wall clock's nanoseconds.
pub fn unique_prefix(tag: &str) -> String {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let n = NEXT.fetch_add(1, Ordering::Relaxed);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos());
    let tag: String = tag
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
        .collect();
    format!("test-{tag}-{}-{n}-{nanos:x}", std::process::id())
}

/// Serialises the heavy multi-process tests of one test binary: the
/// sensor simulator alone ray-casts ~1 M rays/s, and two rigs at once
/// starve a 2-core machine. Hold the guard for the whole test.
pub fn one_at_a_time() -> MutexGuard<'static, ()> {
    static HEAVY: Mutex<()> = Mutex::new(());
    HEAVY.lock().unwrap_or_else(PoisonError::into_inner)
}

/// Polls `done` every 20 ms until it holds or `limit` passes.
///
/// # Errors
/// [`HarnessError::Timeout`] naming `what`.
pub fn wait_until(
    what: &str,
    limit: Duration,
    mut done: impl FnMut() -> bool,
) -> Result<(), HarnessError> {
    let t0 = Instant::now();
    while !done() {
        if t0.elapsed() > limit {
            return Err(HarnessError::Timeout {
                what: what.to_string(),
                secs: limit.as_secs_f64(),
            });
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(())
}

/// A child process that is killed (SIGKILL) and reaped when dropped,
/// including while a failed assertion unwinds.
#[derive(Debug)]
pub struct Proc {
    name: String,
    pid: u32,
    child: Option<Child>,
    /// Where its standard error goes, when not piped.
    log: Option<PathBuf>,
}

impl Proc {
    /// Spawns `cmd` (its stdio as the caller configured it).
    ///
    /// # Errors
    /// [`HarnessError::Spawn`].
    pub fn spawn(name: &str, cmd: &mut Command) -> Result<Self, HarnessError> {
        let child = cmd.spawn().map_err(|source| HarnessError::Spawn {
            name: name.to_string(),
            source,
        })?;
        Ok(Self {
            name: name.to_string(),
            pid: child.id(),
            child: Some(child),
            log: None,
        })
    }

    /// Spawns `cmd` with stdout piped and stderr written to `log` (a file
    /// cannot fill up and block the child the way an unread pipe can).
    ///
    /// # Errors
    /// [`HarnessError::Spawn`], [`HarnessError::Io`].
    pub fn spawn_logged(name: &str, cmd: &mut Command, log: &Path) -> Result<Self, HarnessError> {
        let file = File::create(log).map_err(io_err(format!("create {}", log.display())))?;
        cmd.stdout(Stdio::piped()).stderr(file);
        let mut p = Self::spawn(name, cmd)?;
        p.log = Some(log.to_path_buf());
        Ok(p)
    }

    /// Process id.
    pub fn id(&self) -> u32 {
        self.pid
    }

    /// Whether it is still running (not yet reaped).
    pub fn running(&mut self) -> bool {
        self.child
            .as_mut()
            .is_some_and(|c| matches!(c.try_wait(), Ok(None)))
    }

    /// Sends `signal` (e.g. `libc::SIGTERM`) without waiting.
    pub fn signal(&self, signal: i32) {
        if self.child.is_some() {
            // SAFETY: plain syscall on our own, not yet reaped child's pid.
            unsafe { libc::kill(self.pid as libc::pid_t, signal) };
        }
    }

    /// `kill -9` and reap: no cleanup of any kind in the child.
    pub fn kill9(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// The tail of its stderr log, if it has one.
    pub fn log_tail(&self) -> String {
        self.log.as_deref().map(log_tail).unwrap_or_default()
    }

    /// Waits up to `limit` for it to exit on its own and collects its
    /// output (stderr from the log file when [`Proc::spawn_logged`]);
    /// killed at the limit.
    ///
    /// # Errors
    /// [`HarnessError::Timeout`], [`HarnessError::Io`].
    pub fn output(mut self, limit: Duration) -> Result<Output, HarnessError> {
        let Some(child) = self.child.take() else {
            return Err(HarnessError::Io {
                what: format!("{} was already reaped", self.name),
                source: std::io::Error::other("no child"),
            });
        };
        // wait_with_output drains the pipes while waiting; a thread gives
        // it a deadline.
        let (tx, rx) = std::sync::mpsc::channel();
        let waiter = std::thread::spawn(move || {
            let _ = tx.send(child.wait_with_output());
        });
        let got = rx.recv_timeout(limit);
        let out = match got {
            Ok(r) => r.map_err(io_err(format!("wait for {}", self.name)))?,
            Err(_) => {
                // SAFETY: our child, not yet reaped (the waiter still waits).
                unsafe { libc::kill(self.pid as libc::pid_t, libc::SIGKILL) };
                let _ = waiter.join();
                return Err(HarnessError::Timeout {
                    what: format!("{} to exit ({})", self.name, self.log_tail()),
                    secs: limit.as_secs_f64(),
                });
            }
        };
        let _ = waiter.join();
        let mut out = out;
        if let Some(log) = &self.log {
            out.stderr = std::fs::read(log).unwrap_or_default();
        }
        Ok(out)
    }

    /// [`Proc::output`] with stdout parsed as JSON whatever the exit
    /// status, which is returned beside it (for commands that print their
    /// summary and then report a partial failure in the status).
    ///
    /// # Errors
    /// [`HarnessError::Json`] and those of [`Proc::output`].
    pub fn json_and_status(self, limit: Duration) -> Result<(Value, ExitStatus), HarnessError> {
        let name = self.name.clone();
        let out = self.output(limit)?;
        let value = serde_json::from_slice(&out.stdout).map_err(|source| HarnessError::Json {
            name,
            source,
            stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
        })?;
        Ok((value, out.status))
    }

    /// [`Proc::output`], checked for success, stdout parsed as JSON.
    ///
    /// # Errors
    /// [`HarnessError::Failed`], [`HarnessError::Json`] and those of [`Proc::output`].
    pub fn json(self, limit: Duration) -> Result<Value, HarnessError> {
        let name = self.name.clone();
        json_of(&name, &self.output(limit)?)
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill9();
    }
}

/// The last 4 KiB of a log file.
pub fn log_tail(path: &Path) -> String {
    let text = std::fs::read(path).unwrap_or_default();
    let from = text.len().saturating_sub(4096);
    String::from_utf8_lossy(&text[from..]).into_owned()
}

/// Checks a finished process's status and parses its stdout as JSON.
///
/// # Errors
/// [`HarnessError::Failed`], [`HarnessError::Json`].
pub fn json_of(name: &str, out: &Output) -> Result<Value, HarnessError> {
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    if !out.status.success() {
        return Err(HarnessError::Failed {
            name: name.to_string(),
            status: out.status,
            stderr,
        });
    }
    serde_json::from_slice(&out.stdout).map_err(|source| HarnessError::Json {
        name: name.to_string(),
        source,
        stderr,
    })
}

/// `config` with the communication watchdogs widened for a simulator
/// sharing a loaded 2-core VM (the floors of
/// [`mobiscan_shared::config::SHARED_MACHINE_FLOORS`]), written into `dir`
/// as `robot-widened.yaml`.
///
/// # Errors
/// [`HarnessError::Io`] reading or writing.
pub fn widened_config(config: &Path, dir: &Path) -> Result<PathBuf, HarnessError> {
    let text =
        std::fs::read_to_string(config).map_err(io_err(format!("read {}", config.display())))?;
    let widened = mobiscan_shared::config::raise_to_floors(
        &text,
        mobiscan_shared::config::SHARED_MACHINE_FLOORS,
    );
    let path = dir.join("robot-widened.yaml");
    std::fs::write(&path, widened).map_err(io_err(format!("write {}", path.display())))?;
    Ok(path)
}

/// The arm's two sweep targets of the free-running scanning tests (they
/// carry the scanner across the default part), as `rt-control run --step`
/// arguments, followed by the `then` steps (`wait:4`, a return to a start
/// pose, ...).
///
/// ```
/// let args = mobiscan_tests::harness::arm_sweep_steps(&["wait:4"]);
/// assert_eq!(args.len(), 6);
/// assert_eq!(args[4..], ["--step", "wait:4"]);
/// ```
pub fn arm_sweep_steps(then: &[&str]) -> Vec<String> {
    const SWEEP: [&str; 2] = [
        "arm-joints:0.3,-0.3,0.5,0.0,0.6,0.0",
        "arm-joints:-0.2,-0.2,0.6,0.1,0.5,0.0",
    ];
    SWEEP
        .iter()
        .chain(then)
        .flat_map(|step| ["--step".to_string(), (*step).to_string()])
        .collect()
}

/// How to start the simulator.
#[derive(Debug, Clone)]
pub struct SimOptions {
    /// Robot configuration for both the simulator and rt-control.
    pub config: PathBuf,
    /// `--lockstep` on both sides (simulated clock).
    pub lockstep: bool,
    /// `--sensors`: tracker and line scanner over UDP, with the truth
    /// written to `truth.jsonl` in the rig's directory.
    pub sensors: bool,
    /// Further `sim run` arguments.
    pub args: Vec<String>,
    /// Run both sides on [`widened_config`] of `config`: free-running tests
    /// whose subject is not a communication timeout use it, so that a
    /// scheduler stall of a loaded 2-core VM is not mistaken for a dead
    /// device (the timeouts themselves are tested in lockstep).
    pub widen_watchdogs: bool,
    /// Let rt-control apply the configuration's real-time placement
    /// (FIFO cycle on its own CPU, locked memory) instead of `--no-rt`: for
    /// tests whose subject is the cycle's timing under load. Where the user
    /// may not use SCHED_FIFO, rt-control warns and runs without it; its
    /// summary's `rt` object says which.
    pub realtime: bool,
}

impl Default for SimOptions {
    fn default() -> Self {
        Self {
            config: config_path(),
            lockstep: false,
            sensors: false,
            args: Vec::new(),
            widen_watchdogs: false,
            realtime: false,
        }
    }
}

impl SimOptions {
    /// Free-running simulator with the tracker and line scanner.
    pub fn sensors() -> Self {
        Self {
            sensors: true,
            ..Self::default()
        }
    }

    /// With [`SimOptions::widen_watchdogs`] set.
    #[must_use]
    pub fn widened(mut self) -> Self {
        self.widen_watchdogs = true;
        self
    }

    /// With [`SimOptions::realtime`] set.
    #[must_use]
    pub fn realtime(mut self) -> Self {
        self.realtime = true;
        self
    }

    /// Adds `sim run` arguments.
    #[must_use]
    pub fn args<S: AsRef<str>>(mut self, args: &[S]) -> Self {
        self.args
            .extend(args.iter().map(|a| a.as_ref().to_string()));
        self
    }
}

/// A running simulator, its temp directory (serial ptys, ready flag,
/// control socket, logs), its free ports and the iceoryx2 prefix of the
/// processes started from it. Dropping it kills the simulator, then
/// removes the directory.
#[derive(Debug)]
pub struct Rig {
    // Drop order: the simulator dies before its directory goes.
    sim: Option<Proc>,
    dir: tempfile::TempDir,
    opts: SimOptions,
    prefix: String,
    lidar: SocketAddr,
    tracker: SocketAddr,
    scanner: SocketAddr,
}

fn local(port: u16) -> SocketAddr {
    SocketAddr::from(([127, 0, 0, 1], port))
}

impl Rig {
    /// Starts `sim run` and waits (up to 30 s) for its ready flag.
    ///
    /// # Errors
    /// [`HarnessError`] for a missing binary, a failed start or no ready flag.
    pub fn start(tag: &str, opts: &SimOptions) -> Result<Self, HarnessError> {
        let dir = tempfile::Builder::new()
            .prefix(&format!("mobiscan-{tag}-"))
            .tempdir()
            .map_err(io_err("create temp dir"))?;
        let lidar = local(free_udp_port()?);
        let tracker = local(free_udp_port()?);
        let scanner = local(free_udp_port()?);
        let mut opts = opts.clone();
        if opts.widen_watchdogs {
            opts.config = widened_config(&opts.config, dir.path())?;
        }
        let mut cmd = Command::new(bin("sim")?);
        cmd.args(["run", "--config"])
            .arg(&opts.config)
            .arg("--dir")
            .arg(dir.path())
            .args(["--lidar-port", &lidar.port().to_string()]);
        if opts.lockstep {
            cmd.arg("--lockstep");
        }
        if opts.sensors {
            cmd.arg("--sensors")
                .args(["--tracker-addr", &tracker.to_string()])
                .args(["--scanner-addr", &scanner.to_string()])
                .arg("--truth-out")
                .arg(dir.path().join("truth.jsonl"));
        }
        cmd.args(&opts.args);
        let sim = Proc::spawn_logged("sim", &mut cmd, &dir.path().join("sim.stderr"))?;
        let mut rig = Self {
            sim: Some(sim),
            dir,
            opts,
            prefix: unique_prefix(tag),
            lidar,
            tracker,
            scanner,
        };
        let ready = rig.path("sim-ready");
        let started = wait_until("sim-ready", Duration::from_secs(30), || {
            ready.exists() || !rig.sim.as_mut().is_some_and(Proc::running)
        });
        if started.is_err() || !ready.exists() {
            return Err(HarnessError::Timeout {
                what: format!(
                    "the simulator to start ({})",
                    log_tail(&rig.path("sim.stderr"))
                ),
                secs: 30.0,
            });
        }
        Ok(rig)
    }

    /// The rig's directory.
    pub fn dir(&self) -> &Path {
        self.dir.path()
    }

    /// `file` inside the rig's directory.
    pub fn path(&self, file: &str) -> PathBuf {
        self.dir.path().join(file)
    }

    /// The iceoryx2 service prefix of this rig's processes.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// The configuration the simulator was started with.
    pub fn config(&self) -> &Path {
        &self.opts.config
    }

    /// The LiDAR address rt-control binds.
    pub fn lidar_addr(&self) -> SocketAddr {
        self.lidar
    }

    /// The simulator process, while it runs.
    pub fn sim(&mut self) -> Option<&mut Proc> {
        self.sim.as_mut()
    }

    /// A command for workspace binary `name` with this rig's iceoryx2
    /// prefix set.
    ///
    /// # Errors
    /// [`HarnessError::MissingBinary`].
    pub fn command(&self, name: &str) -> Result<Command, HarnessError> {
        let mut c = Command::new(bin(name)?);
        c.env(PREFIX_ENV, &self.prefix);
        Ok(c)
    }

    /// `rt-control run` pointed at this simulator (config, sim dir, LiDAR,
    /// lockstep and the sensor ports as the simulator was started), with
    /// `--no-rt` unless [`SimOptions::realtime`]; add the mission.
    ///
    /// # Errors
    /// [`HarnessError::MissingBinary`].
    pub fn rt_command(&self) -> Result<Command, HarnessError> {
        let mut c = self.command("rt-control")?;
        c.args(["run", "--config"])
            .arg(&self.opts.config)
            .arg("--sim-dir")
            .arg(self.dir.path())
            .args(["--lidar-bind", &self.lidar.to_string()]);
        if !self.opts.realtime {
            c.arg("--no-rt");
        }
        if self.opts.lockstep {
            c.arg("--lockstep");
        }
        if self.opts.sensors {
            c.arg("--sensors")
                .args(["--tracker-bind", &self.tracker.to_string()])
                .args(["--scanner-bind", &self.scanner.to_string()]);
        }
        Ok(c)
    }

    /// Runs `cmd` to its end (up to `limit`), its stderr in
    /// `DIR/NAME.stderr`: its JSON summary.
    ///
    /// # Errors
    /// [`HarnessError`] when it fails, times out or prints no JSON.
    pub fn run_json(
        &self,
        name: &str,
        cmd: &mut Command,
        limit: Duration,
    ) -> Result<Value, HarnessError> {
        self.spawn(name, cmd)?.json(limit)
    }

    /// Spawns `cmd` with stdout piped and stderr in `DIR/NAME.stderr`.
    ///
    /// # Errors
    /// [`HarnessError::Spawn`], [`HarnessError::Io`].
    pub fn spawn(&self, name: &str, cmd: &mut Command) -> Result<Proc, HarnessError> {
        Proc::spawn_logged(name, cmd, &self.path(&format!("{name}.stderr")))
    }

    /// Waits until the rig's frames service has at least `count`
    /// subscribers (a `processing serve` or `rt-control listen` that has
    /// subscribed), up to `limit`.
    ///
    /// # Errors
    /// [`HarnessError::Timeout`]; [`HarnessError::Io`] when the service
    /// cannot be opened.
    pub fn wait_for_frame_subscribers(
        &self,
        count: usize,
        limit: Duration,
    ) -> Result<(), HarnessError> {
        use iceoryx2::service::port_factory::PortFactory;
        use mobiscan_shared::frame::service;
        use mobiscan_shared::ipc;
        let open_err = |e: ipc::IpcOpenError| HarnessError::Io {
            what: "open the frames service".into(),
            source: std::io::Error::other(e.to_string()),
        };
        let node = ipc::node(&format!("{}-probe", self.prefix)).map_err(open_err)?;
        let svc = ipc::frames_service(&node, &format!("{}/{}", self.prefix, service::FRAMES))
            .map_err(open_err)?;
        wait_until(
            &format!("{count} subscriber(s) on the frames service"),
            limit,
            || svc.dynamic_config().number_of_subscribers() >= count,
        )
    }

    /// Sends `sim ctl DIR COMMAND` (e.g. `quit`).
    ///
    /// # Errors
    /// [`HarnessError::MissingBinary`], [`HarnessError::Io`].
    pub fn sim_ctl(&self, command: &str) -> Result<(), HarnessError> {
        Command::new(bin("sim")?)
            .arg("ctl")
            .arg(self.dir.path())
            .arg(command)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .map_err(io_err("sim ctl"))?;
        Ok(())
    }

    /// Stops the simulator (a lockstep one ends with rt-control by itself;
    /// a free-running one is asked to quit) and returns its JSON summary.
    ///
    /// # Errors
    /// [`HarnessError`] when it fails, hangs or prints no JSON.
    pub fn stop_sim(&mut self) -> Result<Value, HarnessError> {
        if !self.opts.lockstep {
            self.sim_ctl("quit")?;
        }
        let Some(sim) = self.sim.take() else {
            return Err(HarnessError::Io {
                what: "the simulator was already stopped".into(),
                source: std::io::Error::other("no child"),
            });
        };
        sim.json(Duration::from_secs(60))
    }
}
