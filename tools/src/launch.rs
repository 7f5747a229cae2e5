//! Starting the simulator and rt-control as processes for the benchmarks
//! (`bench-control`, `bench-pipeline`): sibling binaries, free ports, a
//! private directory and iceoryx2 prefix per run, children killed and
//! reaped on drop, so a failed run leaves nothing behind.
//!
//! Output goes to files in the run's directory (`NAME.json` for stdout,
//! `NAME.log` for stderr): a child can never block on a full pipe.
//!
//! ```
//! use mobiscan_tools::launch::{Running, free_udp_port};
//! use std::process::Command;
//! use std::time::Duration;
//! assert_ne!(free_udp_port().unwrap(), 0);
//! let dir = std::env::temp_dir().join(format!("launch-doc-{}", std::process::id()));
//! std::fs::create_dir_all(&dir).unwrap();
//! let mut echo = Command::new("echo");
//! echo.arg("{\"frames\": 3}");
//! let out = Running::spawn("echo", &mut echo, &dir)
//!     .unwrap()
//!     .wait_json(Duration::from_secs(10))
//!     .unwrap();
//! assert_eq!(out["frames"], 3);
//! // A child still running when its guard drops is killed.
//! let pid = Running::spawn("sleep", Command::new("sleep").arg("60"), &dir).unwrap().id();
//! assert!(!std::path::Path::new(&format!("/proc/{pid}")).exists());
//! std::fs::remove_dir_all(&dir).unwrap();
//! ```

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use serde_json::Value;

/// A workspace binary beside the running one (same profile).
///
/// # Errors
/// The binary is not built.
pub fn sibling(name: &str) -> Result<PathBuf> {
    let me = std::env::current_exe()?;
    let p = me.parent().context("no exe dir")?.join(name);
    if !p.exists() {
        bail!(
            "{} not found (build the workspace binaries: cargo build --release --workspace --bins)",
            p.display()
        );
    }
    Ok(p)
}

/// A UDP port on 127.0.0.1 that was free a moment ago (the kernel's pick
/// for port 0, released for the child to bind).
///
/// # Errors
/// No socket could be bound.
pub fn free_udp_port() -> Result<u16> {
    Ok(std::net::UdpSocket::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

/// A child process with stdout in `DIR/NAME.json` and stderr in
/// `DIR/NAME.log`; SIGKILLed and reaped on drop.
#[derive(Debug)]
pub struct Running {
    name: String,
    pid: u32,
    child: Option<Child>,
    stdout: PathBuf,
    log: PathBuf,
}

impl Running {
    /// Spawns `cmd` with its output in `dir`.
    ///
    /// # Errors
    /// The files cannot be created or the process not started.
    pub fn spawn(name: &str, cmd: &mut Command, dir: &Path) -> Result<Self> {
        let stdout = dir.join(format!("{name}.json"));
        let log = dir.join(format!("{name}.log"));
        let child = cmd
            .stdin(Stdio::null())
            .stdout(std::fs::File::create(&stdout)?)
            .stderr(std::fs::File::create(&log)?)
            .spawn()
            .with_context(|| format!("cannot start {name}"))?;
        Ok(Self {
            name: name.to_string(),
            pid: child.id(),
            child: Some(child),
            stdout,
            log,
        })
    }

    /// Process id.
    pub fn id(&self) -> u32 {
        self.pid
    }

    /// Its exit status, if it has exited (reaped).
    ///
    /// # Errors
    /// `waitpid` failed.
    pub fn try_wait(&mut self) -> Result<Option<ExitStatus>> {
        match &mut self.child {
            Some(c) => Ok(c.try_wait()?),
            None => bail!("{} was already reaped", self.name),
        }
    }

    /// Sends `signal` (e.g. `libc::SIGTERM`).
    pub fn signal(&self, signal: i32) {
        if self.child.is_some() {
            // SAFETY: plain syscall on our own, not yet reaped child's pid.
            unsafe { libc::kill(self.pid as libc::pid_t, signal) };
        }
    }

    /// The last line of its stderr.
    pub fn last_log_line(&self) -> String {
        std::fs::read_to_string(&self.log)
            .unwrap_or_default()
            .lines()
            .last()
            .unwrap_or("")
            .to_string()
    }

    /// Waits up to `limit` (killed then), checks success and parses its
    /// stdout as one JSON object.
    ///
    /// # Errors
    /// Timed out, failed, or no JSON.
    pub fn wait_json(mut self, limit: Duration) -> Result<Value> {
        let t0 = Instant::now();
        let status = loop {
            if let Some(s) = self.try_wait()? {
                break s;
            }
            if t0.elapsed() > limit {
                bail!(
                    "{} did not finish within {limit:?}: {}",
                    self.name,
                    self.last_log_line()
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        self.child = None;
        if !status.success() {
            bail!("{} failed ({status}): {}", self.name, self.last_log_line());
        }
        let text = std::fs::read_to_string(&self.stdout)?;
        serde_json::from_str(text.trim())
            .with_context(|| format!("{} JSON: {}", self.name, self.last_log_line()))
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// How to start the simulator.
#[derive(Debug, Clone)]
pub struct SimLaunch {
    /// Robot configuration (the simulator's and rt-control's).
    pub config: PathBuf,
    /// `--sensors`: the tracker and line scanner over UDP.
    pub sensors: bool,
    /// Further `sim run` arguments.
    pub args: Vec<String>,
    /// Run the simulator at SCHED_FIFO at this priority (it stands in for
    /// hardware with its own CPUs), when permitted.
    pub fifo_priority: Option<i32>,
}

/// A running simulator in its own directory, with the ports and the
/// iceoryx2 prefix for the rt-control (and processing) started beside it.
/// Dropping it kills the simulator and removes the directory.
#[derive(Debug)]
pub struct SimRig {
    sim: Option<Running>,
    dir: PathBuf,
    launch: SimLaunch,
    prefix: String,
    lidar: SocketAddr,
    tracker: SocketAddr,
    scanner: SocketAddr,
    /// Why the requested priority could not be set, if it could not.
    pub priority_warning: Option<String>,
}

fn local(port: u16) -> SocketAddr {
    SocketAddr::from(([127, 0, 0, 1], port))
}

impl SimRig {
    /// Starts `sim run` in a fresh `$TMPDIR/TAG-PID` directory and waits
    /// (up to 30 s) for its ready flag.
    ///
    /// # Errors
    /// The binary is missing, or the simulator did not start.
    pub fn start(tag: &str, launch: &SimLaunch) -> Result<Self> {
        let dir = std::env::temp_dir().join(format!("{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir)?;
        let (lidar, tracker, scanner) = (
            local(free_udp_port()?),
            local(free_udp_port()?),
            local(free_udp_port()?),
        );
        let mut cmd = Command::new(sibling("sim")?);
        cmd.args(["run", "--config"])
            .arg(&launch.config)
            .arg("--dir")
            .arg(&dir)
            .args(["--lidar-port", &lidar.port().to_string()]);
        if launch.sensors {
            cmd.arg("--sensors")
                .args(["--tracker-addr", &tracker.to_string()])
                .args(["--scanner-addr", &scanner.to_string()]);
        }
        cmd.args(&launch.args);
        let sim = Running::spawn("sim", &mut cmd, &dir)?;
        let priority_warning = launch.fifo_priority.and_then(|priority| {
            let param = libc::sched_param {
                sched_priority: priority,
            };
            // SAFETY: plain syscall on our child's pid.
            let rc = unsafe {
                libc::sched_setscheduler(sim.id() as libc::pid_t, libc::SCHED_FIFO, &param)
            };
            (rc != 0).then(|| {
                format!(
                    "cannot raise the simulator's priority ({}); its starvation may cause faults",
                    std::io::Error::last_os_error()
                )
            })
        });
        let mut rig = Self {
            sim: Some(sim),
            dir,
            launch: launch.clone(),
            prefix: format!("{tag}-{}", std::process::id()),
            lidar,
            tracker,
            scanner,
            priority_warning,
        };
        let t0 = Instant::now();
        while !rig.dir.join("sim-ready").exists() {
            if let Some(sim) = &mut rig.sim
                && sim.try_wait()?.is_some()
            {
                bail!("sim exited at start: {}", sim.last_log_line());
            }
            if t0.elapsed() > Duration::from_secs(30) {
                bail!("sim did not start within 30 s");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        Ok(rig)
    }

    /// The run's directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The iceoryx2 prefix (`MOBISCAN_IPC_PREFIX`) of this run.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// A command for a sibling binary with this run's iceoryx2 prefix.
    ///
    /// # Errors
    /// The binary is missing.
    pub fn command(&self, name: &str) -> Result<Command> {
        let mut c = Command::new(sibling(name)?);
        c.env(mobiscan_shared::ipc::PREFIX_ENV, &self.prefix);
        Ok(c)
    }

    /// `rt-control run` pointed at this simulator (config, sim dir, LiDAR,
    /// and the sensor ports when the simulator has sensors); add the
    /// mission and options.
    ///
    /// # Errors
    /// The binary is missing.
    pub fn rt_command(&self) -> Result<Command> {
        let mut c = self.command("rt-control")?;
        c.args(["run", "--config"])
            .arg(&self.launch.config)
            .arg("--sim-dir")
            .arg(&self.dir)
            .args(["--lidar-bind", &self.lidar.to_string()]);
        if self.launch.sensors {
            c.arg("--sensors")
                .args(["--tracker-bind", &self.tracker.to_string()])
                .args(["--scanner-bind", &self.scanner.to_string()]);
        }
        Ok(c)
    }

    /// Asks the simulator to quit and waits for its JSON summary.
    ///
    /// # Errors
    /// It failed or hung.
    pub fn quit(&mut self) -> Result<Value> {
        let _ = Command::new(sibling("sim")?)
            .arg("ctl")
            .arg(&self.dir)
            .arg("quit")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status();
        match self.sim.take() {
            Some(sim) => sim.wait_json(Duration::from_secs(60)),
            None => bail!("the simulator was already stopped"),
        }
    }
}

impl Drop for SimRig {
    fn drop(&mut self) {
        self.sim = None;
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}
