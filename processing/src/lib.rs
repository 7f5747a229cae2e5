//! mobiscan's processing service: the process that receives the scanner
//! frames rt-control publishes over iceoryx2 and turns them into a fused,
//! checked cloud while the mission runs.
//!
//! The algorithms it runs (clouds, neighbour search, SOR, registration,
//! reconstruction, inspection, planning) are the `mobiscan-algorithms`
//! crate; this crate is what needs a process around them.
//!
//! - [`pipeline`]: the live/replay frame pipeline (validate, filter, world,
//!   pose and map checks, voxel fusion), fed by iceoryx2 or a frame log.
//! - [`operator`]: the operator page (HTTP), live state, commands to rt-control.
//! - [`foxglove`]: the live stream for the Foxglove app (WebSocket, standard schemas).
//! - [`memory`]: the process's peak resident set, for the summaries.
//!
//! The `processing` binary (`src/bin/processing/`) has one file per
//! subcommand; the offline ones (`denoise`, `register`, `inspect`, ...) are
//! thin command lines over `mobiscan-algorithms`.

pub mod foxglove;
pub mod memory;
pub mod operator;
pub mod pipeline;
