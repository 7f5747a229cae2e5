//! mobiscan's point-cloud algorithms: everything that turns points into an
//! inspection report and needs no process around it.
//!
//! This crate has no IPC, no network and no runtime: it may not depend on
//! iceoryx2, tokio or foxglove (`.ci/run` checks its dependency tree). The
//! live service that feeds it frames is `mobiscan-processing`; the simulator
//! and benchmarks are in `mobiscan-tools`.
//!
//! - [`cloud`]: the packed point-cloud type.
//! - [`io`]: PLY, PCD and XYZ readers and writers.
//! - [`mesh`]: triangle meshes (STL, PLY, OBJ) for design models and simulation.
//! - [`spatial`]: spatial ordering and the all-k-nearest-neighbour engine.
//! - [`denoise`]: Statistical Outlier Removal, with automatic parameters.
//! - [`synth`]: seeded synthetic scans with labelled outliers, for evaluation.
//! - [`geometry`]: resolution, voxel downsampling, normals, ISS key points.
//! - [`register`]: RMFD / FPFH coarse registration, ICP, multi-view pose graphs.
//! - [`inspect`]: best fit to the design model, deviations, coverage, the report.
//! - [`reconstruct`]: TSDF fusion and surface extraction.
//! - [`plan`]: missions: environment model, coverage planning, stations, base paths.
//! - [`survey`]: LiDAR survey scans with base poses from a recorded log, for the planner.
//! - [`calib`]: hand-eye calibration (AX = XB).
//! - [`bundle`]: tracker stations tied into one world by reference targets (the bundle, with `faer`).
//!
//! ```
//! use mobiscan_algorithms::cloud::PointCloud;
//! let cloud = PointCloud::from_positions(vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]);
//! assert_eq!(cloud.len(), 2);
//! ```

pub mod bundle;
pub mod calib;
pub mod cloud;
pub mod denoise;
pub mod geometry;
pub mod inspect;
pub mod io;
pub mod mesh;
pub mod plan;
pub mod reconstruct;
pub mod register;
pub mod spatial;
pub mod survey;
pub mod synth;
