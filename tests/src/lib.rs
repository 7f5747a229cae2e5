//! Helpers for mobiscan's cross-process integration tests: starting the
//! simulator, rt-control and processing as real processes ([`harness`]),
//! and the checks behind the fuzz targets ([`fuzz`]).

pub mod fuzz;
pub mod harness;

pub use harness::binary;
