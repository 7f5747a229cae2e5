//! mobiscan's deterministic control process for the mobile base and the arm.
//!
//! Structure (ros2_control style: hardware behind traits, read → update →
//! write each cycle; copper-rs style: an injected clock, recorded inputs
//! replay to bit-identical outputs):
//!
//! - [`executive`]: the cycle loop — absolute-deadline sleeps, overrun and
//!   jitter statistics, real-time setup ([`rt`]), allocation accounting
//!   ([`alloc_count`]), input tracing ([`trace`]) and lockstep with the
//!   simulator ([`lockstep`]).
//! - [`controller`]: the deterministic logic (no I/O, no clock, no heap).
//! - [`can`]: the `CanBus` transport and its socketcan / simulated bus /
//!   candump-replay backends; [`master`], [`sdo`], [`drive`]: CANopen master
//!   and CiA 402.
//! - [`arm`]: the arm link (serialport) and protocol client.
//! - [`base`], [`safety`]: base control and LiDAR fields; [`report`]: faults,
//!   events, counters.
//! - [`sensors`]: tracker and scanner receiver threads (UDP), pose history,
//!   frame stamping, zero-copy iceoryx2 publishing; [`recorder`]: the MCAP
//!   recorder thread; [`telemetry`]: robot state, LiDAR scans and mission
//!   events to iceoryx2 and the recorder.
//! - [`plan_exec`]: a scan plan (`--plan`) as mission steps, with the
//!   station tag each step's frames carry.
//! - [`command_server`]: pause/resume/abort/status from the operator page over
//!   iceoryx2 request-response, handed to the cycle lock-free.
//!
//! ```
//! use mobiscan_rt_control::controller::{Controller, RunOptions};
//! use mobiscan_shared::config::RobotConfig;
//! let cfg = RobotConfig::from_yaml_str(RobotConfig::EXAMPLE_YAML, "example").unwrap();
//! let c = Controller::new(&cfg, RunOptions::default()).unwrap();
//! assert_eq!(c.phase(), mobiscan_rt_control::controller::Phase::BusBringup);
//! ```

pub mod alloc_count;
pub mod arm;
pub mod base;
pub mod can;
pub mod clock;
pub mod command_server;
pub mod controller;
pub mod drive;
pub mod executive;
pub mod lockstep;
pub mod master;
pub mod plan_exec;
pub mod recorder;
pub mod report;
pub mod rt;
pub mod safety;
pub mod sdo;
pub mod sensors;
pub mod telemetry;
pub mod trace;
