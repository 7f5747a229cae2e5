//! The hardware simulator behind the `sim` binary: CiA 402 drives and the
//! E-stop module on the simulated CAN bus ([`node`]), the arm controller on
//! a pty ([`arm`]), the cell with its LiDAR ([`world`]), fault injection,
//! and the lockstep protocol with rt-control; the tracker and the line
//! scanner ([`sensors`]). It depends on `mobiscan-shared` (it speaks the
//! wire protocols, never rt-control's code) and on `mobiscan-algorithms`
//! for reading parts; Cargo keeps rt-control, the processing service,
//! tokio and foxglove out of its tree (`.ci/run` checks).
//!
//! Files in the run directory: `can-sim.sock` (our bus end; rt-control's is
//! `can-rt.sock`), `arm.pty` (symlink to the pty slave), `lockstep-sim.sock`
//! (peer `lockstep-rt.sock`), `sim-ctl.sock` (fault commands), `sim-ready`
//! (written when everything is up), `sim-summary.json` (at exit).
//!
//! ```
//! use mobiscan_sim::{FaultCommand, parse_fault_at};
//! assert_eq!(parse_fault_at("1.5:drive-fault 2").unwrap(), (1_500_000_000, FaultCommand::DriveFault(2)));
//! assert_eq!(FaultCommand::parse("can-bus-off 300").unwrap(), FaultCommand::CanBusOff(300.0));
//! assert_eq!(FaultCommand::parse("scanner-reorder 4").unwrap(), FaultCommand::ScannerReorder(4));
//! assert_eq!(FaultCommand::parse("tracker-pose-offset 800 3").unwrap(), FaultCommand::TrackerPoseOffset(800.0, 3.0));
//! assert!(FaultCommand::parse("warp 9").is_err());
//! ```

pub mod arm;
pub mod node;
pub mod sensors;
pub mod world;

use anyhow::{Context, Result, bail};
use mobiscan_shared::canopen::{CanFrame, DriveState, LINUX_FRAME_LEN, NmtState};
use mobiscan_shared::clock::monotonic_ns;
use mobiscan_shared::config::RobotConfig;
use mobiscan_shared::lidar::{LidarScan, MAX_BEAMS, MAX_DATAGRAM};
use mobiscan_shared::lockstep::LockstepMsg;
use mobiscan_shared::mobile::{BaseKinematics, Pose2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::io::Write;
use std::net::UdpSocket;
use std::os::fd::RawFd;
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use arm::{ArmParams, SimArm};
use node::{DriveParams, NodeKind, SimDrive};
use world::{Cell, Obstacle};

/// A fault or cell change on demand.
#[derive(Debug, Clone, PartialEq)]
pub enum FaultCommand {
    /// Drive on this node faults (EMCY 0x2310 overcurrent).
    DriveFault(u8),
    /// This node goes silent (cable cut): no heartbeat, no PDO, no SDO.
    HeartbeatLoss(u8),
    /// This node comes back (it reboots and sends boot-up).
    HeartbeatRestore(u8),
    /// The arm stops answering (serial unplugged).
    SerialUnplug,
    /// The arm answers again.
    SerialReplug,
    /// Garbage and a corrupted frame on the serial line.
    SerialGarbage,
    /// An obstacle appears.
    Obstacle(Obstacle),
    /// E-stop pressed.
    EStopPress,
    /// E-stop released.
    EStopRelease,
    /// The tracker loses sight of the marker for this many ms.
    TrackerOcclude(f64),
    /// The tracker sends nothing for this many ms (pose gap).
    TrackerSilent(f64),
    /// The tracker's device clock jumps by this many ms.
    TrackerClockJump(f64),
    /// For this many ms the tracker's poses read this many mm off along the
    /// scanner's optical axis (a mis-posed sweep: the frames land a few
    /// millimetres off the surface their neighbours agree on).
    TrackerPoseOffset(f64, f64),
    /// The scanner's device clock jumps by this many ms.
    ScannerClockJump(f64),
    /// The next N sensor datagrams are sent twice.
    UdpDuplicate(u32),
    /// The next N profile datagrams are cut short.
    UdpTruncate(u32),
    /// N CAN error frames (protocol violation, controller problem) reach
    /// rt-control, as SocketCAN delivers them with error reporting on.
    CanErrorFrames(u32),
    /// The bus goes bus-off for this many ms (sim time): one bus-off error
    /// frame, then no frame in either direction (the drives' RPDO watchdogs
    /// see nothing), then a "restarted" error frame and traffic resumes.
    CanBusOff(f64),
    /// The next N profile datagrams are lost.
    ScannerDrop(u32),
    /// Each of the next N profile datagrams arrives after its successor.
    ScannerReorder(u32),
    /// The next N profile datagrams are sent twice.
    ScannerDuplicate(u32),
    /// End the simulation.
    Quit,
}

impl FaultCommand {
    /// Parses `drive-fault N`, `heartbeat-loss N`, `heartbeat-restore N`,
    /// `serial-unplug`, `serial-replug`, `serial-garbage`, `obstacle X Y R`,
    /// `estop-press`, `estop-release`, `tracker-occlude MS`,
    /// `tracker-silent MS`, `tracker-clock-jump MS`, `tracker-pose-offset MS MM`,
    /// `scanner-clock-jump MS`,
    /// `udp-duplicate N`, `udp-truncate N`, `can-error N`, `can-bus-off MS`,
    /// `scanner-drop N`, `scanner-reorder N`, `scanner-duplicate N`, `quit`.
    ///
    /// # Errors
    /// An unknown command or bad number.
    pub fn parse(s: &str) -> Result<Self> {
        let parts: Vec<&str> = s.split_whitespace().collect();
        let node = |i: usize| -> Result<u8> {
            parts
                .get(i)
                .context("node id missing")?
                .parse::<u8>()
                .with_context(|| format!("bad node id in {s:?}"))
        };
        let num = |i: usize| -> Result<f64> {
            let v: f64 = parts
                .get(i)
                .context("number missing")?
                .parse()
                .with_context(|| format!("bad number in {s:?}"))?;
            if !v.is_finite() {
                bail!("bad number in {s:?}");
            }
            Ok(v)
        };
        Ok(match parts.first().copied() {
            Some("drive-fault") => Self::DriveFault(node(1)?),
            Some("heartbeat-loss") => Self::HeartbeatLoss(node(1)?),
            Some("heartbeat-restore") => Self::HeartbeatRestore(node(1)?),
            Some("serial-unplug") => Self::SerialUnplug,
            Some("serial-replug") => Self::SerialReplug,
            Some("serial-garbage") => Self::SerialGarbage,
            Some("obstacle") => Self::Obstacle(Obstacle {
                x: num(1)?,
                y: num(2)?,
                r: num(3)?.abs(),
            }),
            Some("estop-press") => Self::EStopPress,
            Some("estop-release") => Self::EStopRelease,
            Some("tracker-occlude") => Self::TrackerOcclude(num(1)?.abs()),
            Some("tracker-silent") => Self::TrackerSilent(num(1)?.abs()),
            Some("tracker-clock-jump") => Self::TrackerClockJump(num(1)?),
            Some("tracker-pose-offset") => Self::TrackerPoseOffset(num(1)?.abs(), num(2)?),
            Some("scanner-clock-jump") => Self::ScannerClockJump(num(1)?),
            Some("udp-duplicate") => Self::UdpDuplicate(num(1)?.abs() as u32),
            Some("udp-truncate") => Self::UdpTruncate(num(1)?.abs() as u32),
            Some("can-error") => Self::CanErrorFrames(num(1)?.abs() as u32),
            Some("can-bus-off") => Self::CanBusOff(num(1)?.abs()),
            Some("scanner-drop") => Self::ScannerDrop(num(1)?.abs() as u32),
            Some("scanner-reorder") => Self::ScannerReorder(num(1)?.abs() as u32),
            Some("scanner-duplicate") => Self::ScannerDuplicate(num(1)?.abs() as u32),
            Some("quit") => Self::Quit,
            _ => bail!("unknown simulator command {s:?}"),
        })
    }
}

/// Error classes of a Linux CAN error frame (shared with rt-control).
pub use mobiscan_shared::canopen::can_err as err_class;

/// A Linux error frame of `class` (`CAN_ERR_DLC` = 8 data bytes; byte 1
/// says "error passive" for controller problems, byte 2 "bit stuffing"
/// for protocol violations).
///
/// ```
/// use mobiscan_sim::{err_class, error_frame};
/// use mobiscan_shared::canopen::{CanFrame, FrameError, CAN_ERR_FLAG};
/// let f = error_frame(err_class::BUSOFF);
/// assert_eq!(u32::from_le_bytes([f[0], f[1], f[2], f[3]]), CAN_ERR_FLAG | 0x40);
/// assert_eq!(CanFrame::from_linux_bytes(&f), Err(FrameError::ErrorFrame(err_class::BUSOFF)));
/// ```
pub fn error_frame(class: u32) -> [u8; LINUX_FRAME_LEN] {
    let mut b = [0u8; LINUX_FRAME_LEN];
    b[..4].copy_from_slice(&(mobiscan_shared::canopen::CAN_ERR_FLAG | class).to_le_bytes());
    b[4] = 8;
    if class & err_class::CRTL != 0 {
        b[8 + 1] = 0x10; // CAN_ERR_CRTL_RX_PASSIVE
    }
    if class & err_class::PROT != 0 {
        b[8 + 2] = 0x04; // CAN_ERR_PROT_STUFF
    }
    b
}

/// Parses `SECONDS:COMMAND`.
///
/// # Errors
/// Bad time or command.
pub fn parse_fault_at(s: &str) -> Result<(u64, FaultCommand)> {
    let (t, cmd) = s
        .split_once(':')
        .with_context(|| format!("--fault-at {s:?}: expected SECONDS:COMMAND"))?;
    let t: f64 = t
        .trim()
        .parse()
        .with_context(|| format!("--fault-at {s:?}: bad time"))?;
    if !(t.is_finite() && t >= 0.0) {
        bail!("--fault-at {s:?}: bad time");
    }
    Ok(((t * 1e9).round() as u64, FaultCommand::parse(cmd)?))
}

/// Simulator options.
#[derive(Debug, Clone)]
pub struct SimOptions {
    /// Run directory.
    pub dir: PathBuf,
    /// Lockstep with rt-control.
    pub lockstep: bool,
    /// Lockstep: serve several rt-control runs in a row (a controller's
    /// `Quit` ends its run only).
    pub keep_running: bool,
    /// UDP port rt-control listens on for LiDAR scans.
    pub lidar_port: u16,
    /// Scheduled faults (sim time ns).
    pub faults: Vec<(u64, FaultCommand)>,
    /// Obstacles present from the start.
    pub obstacles: Vec<Obstacle>,
    /// The hall's walls as `[x0, y0, x1, y1]`: an empty hall of that size
    /// instead of the default one (a 24 m × 14 m hall with a part outline).
    pub walls: Option<[f64; 4]>,
    /// Initial base pose.
    pub start: Pose2,
    /// Initial arm joints.
    pub arm_start: [f64; 6],
    /// End after this much sim time.
    pub max_seconds: Option<f64>,
    /// Log all CAN traffic in `candump -L` format here.
    pub candump: Option<PathBuf>,
    /// LiDAR scan period, ns.
    pub lidar_period_ns: u64,
    /// Seed for noise.
    pub seed: u64,
    /// Simulate the tracker and line scanner (on simulated time in lockstep,
    /// on their own threads when free-running).
    pub sensors: Option<sensors::SensorOptions>,
}

struct Pty {
    master: RawFd,
    _slave: RawFd,
    link: PathBuf,
}

impl Pty {
    fn open(link: &Path) -> Result<Self> {
        let mut master: libc::c_int = -1;
        let mut slave: libc::c_int = -1;
        // SAFETY: out-pointers are valid; name/termios/winsize may be null.
        let rc = unsafe {
            libc::openpty(
                &mut master,
                &mut slave,
                std::ptr::null_mut(),
                std::ptr::null(),
                std::ptr::null(),
            )
        };
        if rc != 0 {
            bail!("openpty failed: {}", std::io::Error::last_os_error());
        }
        // SAFETY: valid fds; termios is plain data filled by tcgetattr.
        unsafe {
            let mut t: libc::termios = std::mem::zeroed();
            if libc::tcgetattr(slave, &mut t) == 0 {
                libc::cfmakeraw(&mut t);
                libc::tcsetattr(slave, libc::TCSANOW, &t);
            }
            let fl = libc::fcntl(master, libc::F_GETFL);
            libc::fcntl(master, libc::F_SETFL, fl | libc::O_NONBLOCK);
        }
        let mut buf = [0 as libc::c_char; 128];
        // SAFETY: buffer valid for its length.
        let rc = unsafe { libc::ptsname_r(master, buf.as_mut_ptr(), buf.len()) };
        if rc != 0 {
            bail!("ptsname failed");
        }
        // SAFETY: ptsname_r wrote a NUL-terminated string.
        let name = unsafe { std::ffi::CStr::from_ptr(buf.as_ptr()) }
            .to_string_lossy()
            .into_owned();
        let _ = std::fs::remove_file(link);
        std::os::unix::fs::symlink(&name, link)
            .with_context(|| format!("cannot link {} -> {name}", link.display()))?;
        Ok(Self {
            master,
            _slave: slave,
            link: link.to_path_buf(),
        })
    }

    fn read(&self, buf: &mut [u8]) -> usize {
        // SAFETY: buffer valid for its length.
        let n = unsafe { libc::read(self.master, buf.as_mut_ptr().cast(), buf.len()) };
        if n > 0 { n as usize } else { 0 }
    }

    fn write_all(&self, mut bytes: &[u8]) -> usize {
        let mut total = 0;
        let start = Instant::now();
        while !bytes.is_empty() && start.elapsed() < Duration::from_secs(1) {
            // SAFETY: buffer valid for its length.
            let n = unsafe { libc::write(self.master, bytes.as_ptr().cast(), bytes.len()) };
            if n > 0 {
                total += n as usize;
                bytes = &bytes[n as usize..];
            } else {
                std::thread::sleep(Duration::from_micros(100));
            }
        }
        total
    }
}

impl Drop for Pty {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.link);
        // SAFETY: fds owned by this struct.
        unsafe {
            libc::close(self.master);
            libc::close(self._slave);
        }
    }
}

/// Ground truth and counters reported at exit.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Truth {
    /// Sim time, s.
    pub time_s: f64,
    /// True base pose.
    pub base_pose: [f64; 3],
    /// Highest true base speed, m/s.
    pub base_max_speed: f64,
    /// True base speed at the end, m/s.
    pub base_final_speed: f64,
    /// Smallest footprint–obstacle clearance seen, m.
    pub min_obstacle_clearance_m: Option<f64>,
    /// Time of the last injected fault, s.
    pub last_fault_s: Option<f64>,
    /// Distance the base moved after the last injected fault, m.
    pub moved_after_fault_m: f64,
    /// Time from the last fault until the base (wheels) stood still, s.
    pub standstill_after_fault_s: Option<f64>,
    /// Faults injected.
    pub faults: Vec<String>,
    /// SYNC frames seen.
    pub syncs: u64,
    /// NMT commands seen.
    pub nmt_commands: u64,
    /// Lockstep ticks.
    pub ticks: u64,
    /// LiDAR scans sent.
    pub lidar_scans: u64,
    /// CAN error frames sent to rt-control (`can-error`, `can-bus-off`).
    pub can_error_frames: u64,
    /// CAN frames lost while the bus was off (both directions).
    pub can_frames_lost_bus_off: u64,
}

/// The simulator.
pub struct Sim {
    cfg: RobotConfig,
    opts: SimOptions,
    nodes: Vec<SimDrive>,
    wheels: Vec<(usize, usize, bool)>,
    kin: BaseKinematics,
    counts_per_rad: f64,
    pose: Pose2,
    arm: SimArm,
    cell: Cell,
    now_ns: u64,
    last_lidar_ns: Option<u64>,
    lidar_seq: u32,
    serial_unplugged: bool,
    /// Bus-off until this sim time (ns), then a restart.
    bus_off_until_ns: Option<u64>,
    can: UnixDatagram,
    can_peer: PathBuf,
    lockstep: UnixDatagram,
    lockstep_peer: PathBuf,
    ctl: UnixDatagram,
    lidar: UdpSocket,
    pty: Pty,
    arm_rx_total: u64,
    arm_tx_total: u64,
    candump: Option<std::io::BufWriter<std::fs::File>>,
    rng: ChaCha8Rng,
    truth: Truth,
    fault_pose: Option<Pose2>,
    quit: bool,
    sensor_rig: Option<(sensors::Rig, Arc<sensors::Part>)>,
    sensor_truth: Arc<Mutex<sensors::TruthState>>,
    /// Host time (`CLOCK_MONOTONIC`) of simulated time zero in free-running mode.
    host_epoch_ns: u64,
    sensor_faults: Arc<Mutex<sensors::SensorFaults>>,
    sensor_stats: Arc<Mutex<sensors::SensorStats>>,
    /// The sensors on simulated time (lockstep runs).
    sensor_stepper: Option<sensors::SensorStepper>,
}

impl std::fmt::Debug for Sim {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Sim")
            .field("now_ns", &self.now_ns)
            .field("pose", &self.pose)
            .finish_non_exhaustive()
    }
}

fn bind_dgram(path: &Path) -> Result<UnixDatagram> {
    let _ = std::fs::remove_file(path);
    UnixDatagram::bind(path).with_context(|| format!("cannot bind {}", path.display()))
}

impl Sim {
    /// Creates the sockets, the pty and the simulated devices.
    ///
    /// # Errors
    /// Socket, pty or file errors.
    pub fn create(cfg: RobotConfig, opts: SimOptions) -> Result<Self> {
        std::fs::create_dir_all(&opts.dir)
            .with_context(|| format!("cannot create {}", opts.dir.display()))?;
        let counts_per_rad = cfg.counts_per_wheel_rad();
        let wheel_r = cfg.base.wheel_radius;
        let params = DriveParams {
            tau: 0.01,
            accel_limit: cfg.base.limits.max_linear_accel * 4.0 / wheel_r * counts_per_rad,
            quick_stop_decel: cfg.base.limits.stop_decel * 1.5 / wheel_r * counts_per_rad,
            rpdo_watchdog_ns: 100_000_000,
        };
        let mut nodes = Vec::new();
        let mut wheels = Vec::new();
        for w in &cfg.base.wheels {
            wheels.push((nodes.len(), w.role.index(), w.invert));
            nodes.push(SimDrive::new(w.node, params));
        }
        nodes.push(SimDrive::with_kind(
            cfg.can.estop_node,
            NodeKind::EStop,
            params,
        ));
        let lim = &cfg.arm.limits;
        let arm = SimArm::new(
            ArmParams {
                min: lim.min,
                max: lim.max,
                vmax: lim.max_velocity,
                amax: lim.max_acceleration,
                watchdog_ns: u64::from(cfg.arm.setpoint_watchdog_ms) * 1_000_000,
                ..ArmParams::default()
            },
            opts.arm_start,
        );
        let can = bind_dgram(&opts.dir.join("can-sim.sock"))?;
        can.set_nonblocking(true)?;
        let lockstep = bind_dgram(&opts.dir.join("lockstep-sim.sock"))?;
        lockstep.set_read_timeout(Some(Duration::from_millis(100)))?;
        let ctl = bind_dgram(&opts.dir.join("sim-ctl.sock"))?;
        ctl.set_nonblocking(true)?;
        let lidar = UdpSocket::bind("127.0.0.1:0")?;
        lidar.set_nonblocking(true)?;
        let pty = Pty::open(&opts.dir.join("arm.pty"))?;
        let candump = match &opts.candump {
            Some(p) => Some(std::io::BufWriter::new(
                std::fs::File::create(p)
                    .with_context(|| format!("cannot create {}", p.display()))?,
            )),
            None => None,
        };
        let mut cell = match opts.walls {
            Some([x0, y0, x1, y1]) => Cell::hall([x0, y0], [x1, y1]),
            None => Cell::default(),
        };
        cell.obstacles.extend(opts.obstacles.iter().copied());
        let mut faults = opts.faults.clone();
        faults.sort_by_key(|(t, _)| *t);
        let opts = SimOptions { faults, ..opts };
        let sensor_rig = match &opts.sensors {
            Some(_) => {
                let se = &cfg.sensors;
                let iso = |v| mobiscan_shared::pose::Pose3::from_xyz_rpy(v).to_isometry();
                let rig = sensors::Rig {
                    arm: cfg.arm_model()?,
                    base_from_arm: iso(se.base_from_arm),
                    flange_from_scanner: iso(se.flange_from_scanner),
                    marker_from_scanner: iso(se.marker_from_scanner),
                    world_from_tracker: iso(se.tracker.world_from_tracker),
                };
                let s0 = sensors::TruthState {
                    base: [opts.start.x, opts.start.y, opts.start.theta],
                    q: opts.arm_start,
                    ..sensors::TruthState::default()
                };
                let part = match opts.sensors.as_ref().and_then(|so| so.part.as_ref()) {
                    Some((path, pose)) => sensors::Part::from_stl(path, &iso(*pose))?,
                    None => sensors::Part::panel_facing(&rig.world_from_scanner(&s0), 0.25)?,
                };
                Some((rig, Arc::new(part)))
            }
            None => None,
        };
        Ok(Self {
            sensor_rig,
            sensor_truth: Arc::new(Mutex::new(sensors::TruthState::default())),
            host_epoch_ns: 0,
            sensor_faults: Arc::new(Mutex::new(sensors::SensorFaults::default())),
            sensor_stats: Arc::new(Mutex::new(sensors::SensorStats::default())),
            sensor_stepper: None,
            kin: cfg.base_kinematics(),
            counts_per_rad,
            pose: opts.start,
            arm,
            cell,
            now_ns: 0,
            last_lidar_ns: None,
            lidar_seq: 0,
            serial_unplugged: false,
            bus_off_until_ns: None,
            can_peer: opts.dir.join("can-rt.sock"),
            can,
            lockstep_peer: opts.dir.join("lockstep-rt.sock"),
            lockstep,
            ctl,
            lidar,
            pty,
            arm_rx_total: 0,
            arm_tx_total: 0,
            candump,
            rng: ChaCha8Rng::seed_from_u64(opts.seed),
            truth: Truth::default(),
            fault_pose: None,
            quit: false,
            nodes,
            wheels,
            cfg,
            opts,
        })
    }

    fn log_frame(&mut self, f: &CanFrame) {
        if let Some(w) = &mut self.candump {
            let mut buf = [0u8; 32];
            if let Some(n) = f.write_candump(&mut buf) {
                let t = self.now_ns / 1000;
                let _ = writeln!(
                    w,
                    "({}.{:06}) vcan0 {}",
                    t / 1_000_000,
                    t % 1_000_000,
                    String::from_utf8_lossy(&buf[..n])
                );
            }
        }
    }

    /// Sends frames as datagrams of up to 64 16-byte `can_frame`s (the
    /// socket queues only a few datagrams, so bursts are batched).
    fn send_frames(&mut self, frames: &[CanFrame]) {
        if self.bus_off_until_ns.is_some() {
            self.truth.can_frames_lost_bus_off += frames.len() as u64;
            return;
        }
        for f in frames {
            self.log_frame(f);
        }
        for chunk in frames.chunks(64) {
            let bytes: Vec<u8> = chunk.iter().flat_map(|f| f.to_linux_bytes()).collect();
            let _ = self.can.send_to(&bytes, &self.can_peer);
        }
    }

    /// Sends raw 16-byte `can_frame`s (error frames) as one datagram.
    fn send_raw(&mut self, frames: &[[u8; LINUX_FRAME_LEN]]) {
        self.truth.can_error_frames += frames.len() as u64;
        for chunk in frames.chunks(64) {
            let bytes: Vec<u8> = chunk.iter().flatten().copied().collect();
            let _ = self.can.send_to(&bytes, &self.can_peer);
        }
    }

    fn process_can(&mut self) {
        let mut buf = [0u8; 64 * LINUX_FRAME_LEN + 1];
        let mut out = Vec::new();
        while let Ok(n) = self.can.recv(&mut buf) {
            if n % LINUX_FRAME_LEN != 0 {
                continue;
            }
            if self.bus_off_until_ns.is_some() {
                self.truth.can_frames_lost_bus_off += (n / LINUX_FRAME_LEN) as u64;
                continue;
            }
            for raw in buf[..n].chunks_exact(LINUX_FRAME_LEN) {
                let Ok(f) = CanFrame::from_linux_bytes(raw) else {
                    continue;
                };
                self.log_frame(&f);
                match mobiscan_shared::canopen::classify(f.id) {
                    mobiscan_shared::canopen::CobKind::Sync => self.truth.syncs += 1,
                    mobiscan_shared::canopen::CobKind::Nmt => self.truth.nmt_commands += 1,
                    _ => {}
                }
                let now = self.now_ns;
                for n in &mut self.nodes {
                    n.on_frame(&f, now, &mut out);
                }
            }
        }
        self.send_frames(&out);
    }

    fn process_arm(&mut self, min_total: u64) {
        let start = Instant::now();
        let mut buf = [0u8; 4096];
        let mut bytes = Vec::new();
        loop {
            let n = self.pty.read(&mut buf);
            self.arm_rx_total += n as u64;
            bytes.extend_from_slice(&buf[..n]);
            if n == 0
                && (self.arm_rx_total >= min_total || start.elapsed() > Duration::from_secs(2))
            {
                break;
            }
            if n == 0 {
                std::thread::sleep(Duration::from_micros(50));
            }
        }
        if self.serial_unplugged || bytes.is_empty() {
            return;
        }
        let mut reply = Vec::new();
        self.arm.on_bytes(&bytes, self.now_ns, &mut reply);
        if !reply.is_empty() {
            self.arm_tx_total += self.pty.write_all(&reply) as u64;
        }
    }

    fn apply(&mut self, cmd: &FaultCommand) {
        self.truth
            .faults
            .push(format!("{:.3}s {cmd:?}", self.now_ns as f64 * 1e-9));
        let mut out = Vec::new();
        let mut is_fault = true;
        match cmd {
            FaultCommand::DriveFault(n) => {
                if let Some(d) = self.nodes.iter_mut().find(|d| d.node == *n) {
                    d.inject_fault(0x2310, &mut out);
                }
            }
            FaultCommand::HeartbeatLoss(n) => {
                if let Some(d) = self.nodes.iter_mut().find(|d| d.node == *n) {
                    d.silent = true;
                }
            }
            FaultCommand::HeartbeatRestore(n) => {
                is_fault = false;
                if let Some(d) = self.nodes.iter_mut().find(|d| d.node == *n) {
                    d.silent = false;
                    d.boot(&mut out);
                }
            }
            FaultCommand::SerialUnplug => self.serial_unplugged = true,
            FaultCommand::SerialReplug => {
                is_fault = false;
                self.serial_unplugged = false;
            }
            FaultCommand::SerialGarbage => {
                is_fault = false;
                let mut g: Vec<u8> = (0..40).map(|_| self.rng.random::<u8>()).collect();
                g.push(0);
                // A frame-shaped run with a broken CRC.
                g.extend_from_slice(&[0x05, 0x80, 0x01, 0x02, 0x33, 0x00]);
                self.arm_tx_total += self.pty.write_all(&g) as u64;
            }
            FaultCommand::Obstacle(o) => self.cell.obstacles.push(*o),
            FaultCommand::EStopPress => {
                if let Some(d) = self.nodes.iter_mut().find(|d| d.kind == NodeKind::EStop) {
                    d.estop_closed = false;
                }
            }
            FaultCommand::EStopRelease => {
                is_fault = false;
                if let Some(d) = self.nodes.iter_mut().find(|d| d.kind == NodeKind::EStop) {
                    d.estop_closed = true;
                }
            }
            FaultCommand::Quit => {
                is_fault = false;
                self.quit = true;
            }
            FaultCommand::CanErrorFrames(n) => {
                // Survivable noise on the wire: nothing the robot must stop for.
                is_fault = false;
                let classes = [err_class::PROT, err_class::CRTL, err_class::ACK];
                let frames: Vec<[u8; LINUX_FRAME_LEN]> = (0..*n)
                    .map(|i| error_frame(classes[i as usize % classes.len()]))
                    .collect();
                self.send_raw(&frames);
            }
            FaultCommand::CanBusOff(ms) => {
                self.send_raw(&[error_frame(err_class::BUSOFF)]);
                self.bus_off_until_ns = Some(self.now_ns + (ms * 1e6) as u64);
            }
            FaultCommand::ScannerDrop(_)
            | FaultCommand::ScannerReorder(_)
            | FaultCommand::ScannerDuplicate(_) => {
                is_fault = false;
                if let Ok(mut f) = self.sensor_faults.lock() {
                    match cmd {
                        FaultCommand::ScannerDrop(n) => f.scanner_drop += n,
                        FaultCommand::ScannerReorder(n) => f.scanner_reorder += n,
                        FaultCommand::ScannerDuplicate(n) => f.scanner_duplicate += n,
                        _ => {}
                    }
                }
            }
            FaultCommand::TrackerOcclude(_)
            | FaultCommand::TrackerSilent(_)
            | FaultCommand::TrackerClockJump(_)
            | FaultCommand::TrackerPoseOffset(..)
            | FaultCommand::ScannerClockJump(_)
            | FaultCommand::UdpDuplicate(_)
            | FaultCommand::UdpTruncate(_) => {
                is_fault = false;
                let now = self.sensor_time_ns();
                if let Ok(mut f) = self.sensor_faults.lock() {
                    match cmd {
                        FaultCommand::TrackerOcclude(ms) => {
                            f.occluded_until = now + (ms * 1e6) as u64;
                        }
                        FaultCommand::TrackerSilent(ms) => {
                            f.tracker_silent_until = now + (ms * 1e6) as u64;
                        }
                        FaultCommand::TrackerClockJump(ms) => {
                            f.tracker_jump_ns += (ms * 1e6) as i64;
                        }
                        FaultCommand::TrackerPoseOffset(ms, mm) => {
                            f.pose_offset = Some((now + (ms * 1e6) as u64, mm * 1e-3));
                        }
                        FaultCommand::ScannerClockJump(ms) => {
                            f.scanner_jump_ns += (ms * 1e6) as i64;
                        }
                        FaultCommand::UdpDuplicate(n) => f.duplicate += n,
                        FaultCommand::UdpTruncate(n) => f.truncate += n,
                        _ => {}
                    }
                }
            }
        }
        if is_fault {
            self.truth.last_fault_s = Some(self.now_ns as f64 * 1e-9);
            self.fault_pose = Some(self.pose);
            self.truth.standstill_after_fault_s = None;
        }
        self.send_frames(&out);
    }

    fn due_faults(&mut self) {
        while let Some((t, _)) = self.opts.faults.first() {
            if *t > self.now_ns {
                break;
            }
            let (_, cmd) = self.opts.faults.remove(0);
            self.apply(&cmd);
        }
        let mut buf = [0u8; 256];
        while let Ok(n) = self.ctl.recv(&mut buf) {
            match std::str::from_utf8(&buf[..n])
                .map_err(anyhow::Error::from)
                .and_then(FaultCommand::parse)
            {
                Ok(c) => self.apply(&c),
                Err(e) => eprintln!("sim: ignoring control command: {e}"),
            }
        }
    }

    fn wheel_speeds(&self) -> [f64; 4] {
        let mut w = [0.0; 4];
        let mut n = [0u32; 4];
        for &(i, role, invert) in &self.wheels {
            let v = self.nodes[i].velocity / self.counts_per_rad;
            w[role] += if invert { -v } else { v };
            n[role] += 1;
        }
        for r in 0..4 {
            if n[r] > 1 {
                w[r] /= f64::from(n[r]);
            }
        }
        w
    }

    fn physics(&mut self, to_ns: u64) {
        const SUB: u64 = 500_000;
        while self.now_ns < to_ns {
            let step = SUB.min(to_ns - self.now_ns);
            let dt = step as f64 * 1e-9;
            let t = self.now_ns + step;
            for n in &mut self.nodes {
                n.physics(t, dt);
            }
            let tw = self.kin.twist(&self.wheel_speeds());
            self.pose.integrate(&tw, dt);
            self.arm.physics(t, dt);
            self.now_ns = t;
            let speed = tw.vx.hypot(tw.vy);
            self.truth.base_max_speed = self.truth.base_max_speed.max(speed);
            self.truth.base_final_speed = speed;
            let still = self.wheel_speeds().iter().all(|w| w.abs() < 1e-3);
            if self.truth.last_fault_s.is_some()
                && self.truth.standstill_after_fault_s.is_none()
                && still
            {
                self.truth.standstill_after_fault_s =
                    Some(self.now_ns as f64 * 1e-9 - self.truth.last_fault_s.unwrap_or(0.0));
            }
            if !still {
                self.truth.standstill_after_fault_s = None;
            }
            let fp = &self.cfg.base.footprint;
            if let Some(c) =
                self.cell
                    .obstacle_clearance(&self.pose, fp.length / 2.0, fp.width / 2.0)
            {
                let m = self.truth.min_obstacle_clearance_m.get_or_insert(c);
                *m = m.min(c);
            }
        }
        self.publish_sensor_truth();
        let mut out = Vec::new();
        let now = self.now_ns;
        for n in &mut self.nodes {
            n.heartbeat_due(now, &mut out);
        }
        self.send_frames(&out);
        if self
            .last_lidar_ns
            .is_none_or(|t| now.saturating_sub(t) >= self.opts.lidar_period_ns)
        {
            self.last_lidar_ns = Some(now);
            self.send_scan();
        }
    }

    /// The robot's true state now, with its rates, labelled `host_ns`.
    fn truth_state(&self, host_ns: u64) -> sensors::TruthState {
        let tw = self.kin.twist(&self.wheel_speeds());
        sensors::TruthState {
            host_ns,
            base: [self.pose.x, self.pose.y, self.pose.theta],
            base_twist: [tw.vx, tw.vy, tw.wz],
            q: self.arm.q,
            qd: self.arm.qd,
        }
    }

    /// The state the sensor threads sample, with its host time and rates
    /// (they carry it to their exposure instants, see
    /// [`sensors::TruthState`]).
    fn publish_sensor_truth(&self) {
        let state = self.truth_state(self.host_epoch_ns + self.now_ns);
        if let Ok(mut t) = self.sensor_truth.lock() {
            *t = state;
        }
    }

    /// The time the sensors run on: simulated time in lockstep, the host's
    /// `CLOCK_MONOTONIC` when free-running.
    fn sensor_time_ns(&self) -> u64 {
        if self.opts.lockstep {
            self.now_ns
        } else {
            monotonic_ns()
        }
    }

    /// Running totals of sensor datagrams sent: LiDAR, tracker, scanner.
    fn datagrams_sent(&self) -> (u64, u64, u64) {
        let st = self.sensor_stats.lock().map(|s| *s).unwrap_or_default();
        (
            self.truth.lidar_scans,
            st.tracker_datagrams,
            st.scanner_datagrams,
        )
    }

    fn send_scan(&mut self) {
        let [lx, ly, lyaw] = self.cfg.lidar.base_from_lidar;
        let origin = self.pose.world_from_base((lx, ly));
        let heading = self.pose.theta + lyaw;
        let mut scan = LidarScan::empty();
        scan.seq = self.lidar_seq;
        self.lidar_seq = self.lidar_seq.wrapping_add(1);
        scan.stamp_ns = self.now_ns;
        scan.count = MAX_BEAMS as u16;
        scan.angle_min = -std::f32::consts::PI;
        scan.angle_increment = std::f32::consts::TAU / MAX_BEAMS as f32;
        scan.range_max = 30.0;
        for i in 0..MAX_BEAMS {
            let a = f64::from(scan.angle(i));
            scan.ranges_mm[i] = match self.cell.ray(origin, heading + a, 30.0) {
                Some(r) => {
                    let noisy = r + (self.rng.random::<f64>() - 0.5) * 0.01;
                    (noisy * 1000.0).round().clamp(1.0, 65_535.0) as u16
                }
                None => 0,
            };
        }
        let mut buf = [0u8; MAX_DATAGRAM];
        if let Ok(n) = scan.encode(&mut buf) {
            let _ = self
                .lidar
                .send_to(&buf[..n], ("127.0.0.1", self.opts.lidar_port));
            self.truth.lidar_scans += 1;
        }
    }

    fn tick(&mut self, to_ns: u64, host_arm_tx: u64) {
        if self.bus_off_until_ns.is_some_and(|t| self.now_ns >= t) {
            // The controller recovers (SocketCAN's restart-ms) and says so.
            self.bus_off_until_ns = None;
            self.send_raw(&[error_frame(err_class::RESTARTED)]);
        }
        self.process_arm(host_arm_tx);
        self.process_can();
        self.physics(to_ns);
        self.due_faults();
        if self.sensor_stepper.is_some() {
            let state = self.truth_state(self.now_ns);
            if let Some(st) = &mut self.sensor_stepper {
                st.advance(self.now_ns, &state, &self.sensor_faults, &self.sensor_stats);
            }
        }
        if let Some(p) = self.fault_pose {
            self.truth.moved_after_fault_m = (self.pose.x - p.x).hypot(self.pose.y - p.y);
        }
        if self
            .opts
            .max_seconds
            .is_some_and(|s| self.now_ns as f64 * 1e-9 >= s)
        {
            self.quit = true;
        }
    }

    /// Marks the simulator ready (the `sim-ready` file).
    ///
    /// # Errors
    /// File errors.
    pub fn announce(&self) -> Result<()> {
        let p = self.opts.dir.join("sim-ready");
        std::fs::write(&p, format!("{{\"lidar_port\":{}}}\n", self.opts.lidar_port))
            .with_context(|| format!("cannot write {}", p.display()))
    }

    /// Runs until quit, then returns the truth summary.
    ///
    /// # Errors
    /// Socket errors.
    pub fn run(&mut self) -> Result<serde_json::Value> {
        // Power-on: every node boots (rt-control may not listen yet).
        let mut out = Vec::new();
        for n in &mut self.nodes {
            n.boot(&mut out);
        }
        self.send_frames(&out);
        self.announce()?;
        let stop = Arc::new(AtomicBool::new(false));
        let mut sensor_thread = None;
        if let (Some((rig, part)), Some(so)) = (&self.sensor_rig, &self.opts.sensors) {
            if self.opts.lockstep {
                self.sensor_stepper = Some(sensors::SensorStepper::create(
                    rig.clone(),
                    part.clone(),
                    so.clone(),
                    self.now_ns,
                )?);
            } else {
                self.host_epoch_ns = monotonic_ns();
                self.publish_sensor_truth();
                sensor_thread = Some(sensors::spawn(
                    rig.clone(),
                    part.clone(),
                    so.clone(),
                    sensors::SensorShared {
                        truth: self.sensor_truth.clone(),
                        faults: self.sensor_faults.clone(),
                        stats: self.sensor_stats.clone(),
                        stop: stop.clone(),
                    },
                )?);
            }
        }
        if self.opts.lockstep {
            self.run_lockstep()?;
        } else {
            self.run_realtime();
        }
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        for h in sensor_thread.into_iter().flatten() {
            let _ = h.join();
        }
        if let Some(st) = &mut self.sensor_stepper {
            st.flush();
        }
        if let Some(w) = &mut self.candump {
            let _ = w.flush();
        }
        Ok(self.summary())
    }

    fn run_lockstep(&mut self) -> Result<()> {
        let mut buf = [0u8; 64];
        let mut last = Instant::now();
        while !self.quit {
            match self.lockstep.recv(&mut buf) {
                Ok(n) => match LockstepMsg::decode(&buf[..n]) {
                    Some(LockstepMsg::Tick {
                        cycle,
                        now_ns,
                        host_arm_tx,
                    }) => {
                        last = Instant::now();
                        self.truth.ticks += 1;
                        self.tick(now_ns.max(self.now_ns), host_arm_tx);
                        let (lidar_sent, tracker_sent, scanner_sent) = self.datagrams_sent();
                        let done = LockstepMsg::TickDone {
                            cycle,
                            sim_arm_tx: self.arm_tx_total,
                            lidar_sent,
                            tracker_sent,
                            scanner_sent,
                        };
                        let _ = self.lockstep.send_to(&done.encode(), &self.lockstep_peer);
                    }
                    Some(LockstepMsg::Hello) => {
                        // A controller starts (the demo runs several in a
                        // row): its clock starts at ours, and the arm
                        // link's byte accounting starts afresh with its
                        // serial port (what the last one left unread is
                        // gone with it).
                        last = Instant::now();
                        let mut scratch = [0u8; 4096];
                        while self.pty.read(&mut scratch) > 0 {}
                        self.arm_rx_total = 0;
                        self.arm_tx_total = 0;
                        let (lidar_sent, tracker_sent, scanner_sent) = self.datagrams_sent();
                        let now = LockstepMsg::Now {
                            now_ns: self.now_ns,
                            lidar_sent,
                            tracker_sent,
                            scanner_sent,
                        };
                        let _ = self.lockstep.send_to(&now.encode(), &self.lockstep_peer);
                    }
                    Some(LockstepMsg::Quit) => {
                        if self.opts.keep_running {
                            eprintln!(
                                "sim: controller run ended at {:.3} s; waiting for the next",
                                self.now_ns as f64 * 1e-9
                            );
                        } else {
                            self.quit = true;
                        }
                    }
                    _ => {}
                },
                Err(_) => {
                    self.due_faults();
                    if last.elapsed() > Duration::from_secs(60) {
                        eprintln!("sim: no lockstep tick for 60 s; exiting");
                        self.quit = true;
                    }
                }
            }
        }
        Ok(())
    }

    fn run_realtime(&mut self) {
        let _ = self.lockstep.set_nonblocking(true);
        // Simulated time runs on the sensor threads' clock, so the state
        // they sample carries its exact host time.
        if self.host_epoch_ns == 0 {
            self.host_epoch_ns = monotonic_ns();
        }
        let mut last_activity = Instant::now();
        let mut buf = [0u8; 64];
        while !self.quit {
            std::thread::sleep(Duration::from_micros(500));
            let t = monotonic_ns().saturating_sub(self.host_epoch_ns);
            self.tick(t, 0);
            if let Ok(n) = self.lockstep.recv(&mut buf)
                && LockstepMsg::decode(&buf[..n]) == Some(LockstepMsg::Quit)
            {
                self.quit = true;
            }
            if self.truth.syncs > 0 {
                last_activity = Instant::now();
            }
            if last_activity.elapsed() > Duration::from_secs(120) {
                self.quit = true;
            }
        }
    }

    /// The truth summary.
    pub fn summary(&mut self) -> serde_json::Value {
        self.truth.time_s = self.now_ns as f64 * 1e-9;
        self.truth.base_pose = [self.pose.x, self.pose.y, self.pose.theta];
        let drives: Vec<_> = self
            .nodes
            .iter()
            .map(|n| {
                serde_json::json!({
                    "node": n.node,
                    "kind": format!("{:?}", n.kind),
                    "nmt": n.nmt.map(|s| format!("{s:?}")),
                    "state": format!("{:?}", n.state),
                    "visited": n.visited.iter().map(|s| format!("{s:?}")).collect::<Vec<_>>(),
                    "nmt_visited": n.nmt_visited.iter().map(|s| format!("{s:?}")).collect::<Vec<_>>(),
                    "mode": n.mode,
                    "velocity_rad_s": n.velocity / self.counts_per_rad,
                    "fault_code": n.fault_code,
                    "silent": n.silent,
                    "stats": n.stats,
                })
            })
            .collect();
        let model = self.cfg.arm_model().ok();
        let flange = model.map(|m| {
            let t = m.base_from_flange(&self.arm.q);
            [t.translation.x, t.translation.y, t.translation.z]
        });
        serde_json::json!({
            "truth": self.truth,
            "drives": drives,
            "arm": {
                "mode": format!("{:?}", self.arm.mode),
                "joints": self.arm.q,
                "flange": flange,
                "stats": self.arm.stats,
                "unplugged": self.serial_unplugged,
            },
            "obstacles": self.cell.obstacles,
            "sensors": self.sensor_stats.lock().map(|s| *s).unwrap_or_default(),
            "estop_closed": self.nodes.iter().find(|n| n.kind == NodeKind::EStop).map(|n| n.estop_closed),
            "drives_ever_enabled": self.nodes.iter().filter(|n| n.visited.contains(&DriveState::OperationEnabled)).count(),
            "nodes_operational": self.nodes.iter().filter(|n| n.nmt_visited.contains(&NmtState::Operational)).count(),
        })
    }
}
