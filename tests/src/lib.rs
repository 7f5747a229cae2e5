//! Helpers for mobiscan's cross-process integration tests: where the built
//! binaries are, and the checks behind the fuzz targets ([`fuzz`]).

use std::path::PathBuf;

pub mod fuzz;

/// Path of a workspace binary built in the same profile as the tests.
pub fn binary(name: &str) -> PathBuf {
    // tests/ sits beside the other crates; binaries land in the shared
    // target dir, in the profile folder that holds this test executable.
    let mut dir = std::env::current_exe().unwrap_or_default();
    dir.pop();
    if dir.ends_with("deps") {
        dir.pop();
    }
    dir.join(name)
}
