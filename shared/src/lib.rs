//! The contract between mobiscan's processes.
//!
//! `rt-control` and `processing` never depend on each other; everything they
//! agree on lives here: message payloads, service names, poses and time, and
//! the frame-naming convention (`world_from_scanner` maps points expressed in
//! the scanner frame into the world frame).
//!
//! ```
//! use mobiscan_shared::data::DataDir;
//! // Where the real test data lives (MOBISCAN_DATA, default ../shared/data).
//! let data = DataDir::locate();
//! println!("test data at {}", data.root().display());
//! ```

pub mod data;
