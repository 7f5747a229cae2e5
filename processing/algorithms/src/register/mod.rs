//! Registration: bringing scans of one part into one frame.
//!
//! - [`pairwise`]: one source onto one target, coarse (ISS key points,
//!   FPFH / RMFD descriptors, RANSAC) then fine (ICP at two scales); the
//!   `processing register` command. Its types are re-exported here.
//! - [`multi`]: many overlapping views: every pair, a spanning tree, then a
//!   pose graph (`processing register-multi`).
//! - [`icp`]: point-to-point and point-to-plane ICP with degeneracy checks.
//! - [`descriptor`], [`matching`], [`ransac`], [`kabsch`]: the coarse stages.
//! - [`transform`]: rigid transforms: the 4×4 file format, a cloud's frame
//!   versus its local coordinates, error measures.
//! - [`eval`]: ground-truth poses (`bun.conf`), seeded perturbations, for
//!   tests, benchmarks and studies.
//!
//! ```
//! use mobiscan_algorithms::register::RegisterConfig;
//! let config = RegisterConfig::default();
//! let _ = config;
//! ```
pub mod descriptor;
pub mod eval;
pub mod icp;
pub mod kabsch;
pub mod matching;
pub mod multi;
pub mod pairwise;
pub mod ransac;
pub mod transform;

pub use pairwise::{
    CoarseReport, Information, Keypoints, Method, PreparedView, RegisterConfig, RegisterError,
    Registration, Roles, StageSeconds, Status, UsedParameters, ViewSeconds, check_and_measure,
    choose_voxel, prepare_view, register, register_prepared,
};
