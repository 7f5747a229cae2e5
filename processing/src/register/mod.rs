//! Registration (work in progress).
pub mod descriptor;
pub mod eval;
pub mod icp;
pub mod kabsch;
pub mod matching;
pub mod multi;
pub mod pipeline;
pub mod ransac;
pub mod transform;

pub use pipeline::{
    CoarseReport, Information, Keypoints, Method, PreparedView, RegisterConfig, RegisterError,
    Registration, Roles, StageSeconds, Status, UsedParameters, ViewSeconds, check_and_measure,
    choose_voxel, prepare_view, register, register_prepared,
};
