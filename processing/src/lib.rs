//! mobiscan's processing side: the point-cloud core and the algorithms that
//! turn scanner frames into an inspection report.
//!
//! - [`cloud`]: the packed point-cloud type.
//! - [`io`]: PLY, PCD and XYZ readers and writers.
//! - [`mesh`]: triangle meshes (STL) for design models and simulation.
//! - [`spatial`]: spatial ordering and the all-k-nearest-neighbour engine.
//! - [`denoise`]: Statistical Outlier Removal, with automatic parameters.
//! - [`synth`]: seeded synthetic scans with labelled outliers, for evaluation.

pub mod cloud;
pub mod denoise;
pub mod io;
pub mod mesh;
pub mod spatial;
pub mod synth;
pub mod geometry;
pub mod inspect;
pub mod register;
pub mod reconstruct;
