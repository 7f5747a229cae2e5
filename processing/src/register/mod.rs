//! Registration (work in progress).
pub mod descriptor;
pub mod eval;
pub mod icp;
pub mod kabsch;
pub mod matching;
pub mod pipeline;
pub mod ransac;
pub mod transform;

pub use pipeline::{
    CoarseReport, Keypoints, Method, RegisterConfig, RegisterError, Registration, StageSeconds,
    Status, UsedParameters, register,
};
