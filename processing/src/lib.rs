//! mobiscan's processing side: the point-cloud core and the algorithms that
//! turn scanner frames into an inspection report.
//!
//! - [`cloud`]: the packed point-cloud type.
//! - [`io`]: PLY, PCD and XYZ readers and writers.
//! - [`mesh`]: triangle meshes (STL) for design models and simulation.
//! - [`spatial`]: spatial ordering and the all-k-nearest-neighbour engine.
//! - [`denoise`]: Statistical Outlier Removal, with automatic parameters.
//! - [`synth`]: seeded synthetic scans with labelled outliers, for evaluation.
//! - [`geometry`]: resolution, voxel downsampling, normals, ISS key points.
//! - [`register`]: RMFD / FPFH coarse registration, ICP, multi-view pose graphs.
//! - [`inspect`]: best fit to the design model, deviations, coverage, the report.
//! - [`reconstruct`]: TSDF fusion and surface extraction.
//! - [`operator`]: the operator page (HTTP), live state, commands to rt-control.
//! - [`foxglove`]: the live stream for the Foxglove app (WebSocket, standard schemas).
//! - [`plan`]: missions: environment model, coverage planning, stations, base paths.
//! - [`survey`]: LiDAR survey scans with base poses from a recorded log, for the planner.
//! - [`pipeline`]: the live/replay frame pipeline (validate, filter, world, voxel fusion).
//! - [`calib`]: hand-eye calibration (AX = XB).

pub mod calib;
pub mod cloud;
pub mod denoise;
pub mod foxglove;
pub mod geometry;
pub mod inspect;
pub mod io;
pub mod mesh;
pub mod operator;
pub mod pipeline;
pub mod plan;
pub mod reconstruct;
pub mod register;
pub mod spatial;
pub mod survey;
pub mod synth;
