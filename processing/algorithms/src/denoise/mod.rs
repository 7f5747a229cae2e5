//! Denoising: Statistical Outlier Removal (paper §3.1, eqs. 1–3) and the
//! automatic choice of its parameters.

pub mod auto;
pub mod sor;
pub mod tiled;

pub use auto::{AutoSorConfig, auto_parameters};
pub use sor::{SorError, SorMode, SorOutcome, SorParams, statistical_outlier_removal};
