//! The contract between mobiscan's processes.
//!
//! `rt-control` and `processing` never depend on each other; everything they
//! agree on lives here: message payloads, service names, poses and time, and
//! the frame-naming convention (`world_from_scanner` maps points expressed in
//! the scanner frame into the world frame).
//!
//! Wire codecs used by both ends of a link live here too, each tested
//! against byte-exact vectors from its standard: [`canopen`] (CiA 301 /
//! CiA 402), [`arm_protocol`] (COBS + CRC-16/CCITT-FALSE, see
//! `docs/arm-protocol.md`), [`lidar`] (the scan datagram), [`sensors`]
//! (tracker and line-scanner datagrams). [`frame`] is the shared-memory
//! frame contract (layout and flags: [`frame::FrameHeader`]); [`pose`] and [`timesync`] hold
//! pose interpolation and the device-to-host clock map, [`clock`] the host
//! clock they map to; [`command`] the
//! operator's pause/resume/abort requests to rt-control.
//!
//! ```
//! use mobiscan_shared::data::DataDir;
//! // Where the real test data lives (MOBISCAN_DATA, default ../shared/data).
//! let data = DataDir::locate();
//! println!("test data at {}", data.root().display());
//! ```

pub mod arm_protocol;
pub mod canopen;
pub mod clock;
pub mod cobs;
pub mod command;
#[cfg(feature = "config")]
pub mod config;
pub mod crc;
pub mod data;
pub mod frame;
pub mod histogram;
#[cfg(feature = "ipc")]
pub mod ipc;
pub mod kinematics;
pub mod lidar;
pub mod lockstep;
#[cfg(feature = "config")]
pub mod mission;
pub mod mobile;
#[cfg(feature = "config")]
pub mod plan;
pub mod pose;
#[cfg(feature = "record")]
pub mod record;
pub mod sensors;
pub mod signals;
#[cfg(feature = "systemd")]
pub mod systemd;
pub mod timesync;
