//! Locating the real test data (Stanford bunny scans, PCL scenes, STL parts).
//!
//! The data is read in place, never copied into the repository. Its root is
//! the `MOBISCAN_DATA` environment variable, or `../shared/data` beside the
//! workspace. A test that needs it asks [`DataDir::require`]: where the data
//! is absent it prints a visible `SKIP` line and returns `None`, so that a
//! fresh clone still passes; where `MOBISCAN_REQUIRE_DATA=1` (set by
//! `.ci/run`) an absent data set is an error instead, so CI cannot silently
//! skip the real-data tests.
//!
//! ```
//! use mobiscan_shared::data::DataDir;
//! let data = DataDir::locate();
//! let bunny = data.root().join("stanford_bunny_scans").join("bun000.ply");
//! // `exists` is false on a machine without the data; tests then skip.
//! let _ = bunny.exists();
//! ```

use std::path::{Path, PathBuf};

/// Environment variable naming the data root.
pub const DATA_ENV: &str = "MOBISCAN_DATA";
/// Environment variable that turns a missing data set into a failure.
pub const REQUIRE_ENV: &str = "MOBISCAN_REQUIRE_DATA";

/// The data root and whether it must exist.
#[derive(Debug, Clone)]
pub struct DataDir {
    root: PathBuf,
    required: bool,
}

/// A required data file or folder is missing.
#[derive(Debug, thiserror::Error)]
#[error(
    "test data {path} is missing and {REQUIRE_ENV}=1 demands it (set {DATA_ENV} to the data root)"
)]
pub struct MissingDataError {
    /// The path that was looked for.
    pub path: PathBuf,
}

impl DataDir {
    /// Finds the data root from the environment, defaulting to
    /// `<workspace>/../shared/data`.
    pub fn locate() -> Self {
        let root = std::env::var_os(DATA_ENV)
            .map(PathBuf::from)
            .unwrap_or_else(default_root);
        let required = std::env::var(REQUIRE_ENV).is_ok_and(|v| v == "1" || v == "true");
        Self { root, required }
    }

    /// The data root (which may not exist).
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Whether missing data is an error rather than a skip.
    pub fn is_required(&self) -> bool {
        self.required
    }

    /// Resolves `relative` under the root. Returns `Ok(None)` after printing a
    /// `SKIP` line when the file is absent and not required, and an error when
    /// it is absent and required.
    pub fn try_require(&self, relative: &str) -> Result<Option<PathBuf>, MissingDataError> {
        let path = self.root.join(relative);
        if path.exists() {
            return Ok(Some(path));
        }
        if self.required {
            return Err(MissingDataError { path });
        }
        eprintln!(
            "SKIP: test data {} not found (set {DATA_ENV}); skipping",
            path.display()
        );
        Ok(None)
    }

    /// Like [`DataDir::try_require`], but panics when required data is
    /// missing: for use in tests, where a panic is the failure report.
    ///
    /// # Panics
    /// When the data is absent and `MOBISCAN_REQUIRE_DATA=1`.
    pub fn require(&self, relative: &str) -> Option<PathBuf> {
        match self.try_require(relative) {
            Ok(found) => found,
            #[allow(clippy::panic)]
            Err(missing) => panic!("{missing}"),
        }
    }
}

/// A tool a test needs (a peer library, a browser, a system utility) is
/// not installed, and [`REQUIRE_ENV`] says nothing may skip.
#[derive(Debug, thiserror::Error)]
#[error("{tool} is not installed ({install}) and {REQUIRE_ENV}=1 demands it")]
pub struct MissingToolError {
    /// The tool.
    pub tool: String,
    /// How to install it.
    pub install: String,
}

impl DataDir {
    /// A test found `tool` missing: prints a visible `SKIP` line and
    /// returns `Ok` on a user's machine; under [`REQUIRE_ENV`] (CI) it is
    /// an error, so CI cannot pass by skipping.
    ///
    /// # Errors
    /// [`MissingToolError`] when required.
    pub fn try_skip_without(&self, tool: &str, install: &str) -> Result<(), MissingToolError> {
        if self.required {
            return Err(MissingToolError {
                tool: tool.to_string(),
                install: install.to_string(),
            });
        }
        eprintln!("SKIP: {tool} not installed ({install}); skipping");
        Ok(())
    }

    /// [`DataDir::try_skip_without`] for tests: panics when required.
    ///
    /// # Panics
    /// When `MOBISCAN_REQUIRE_DATA=1`.
    pub fn skip_without(&self, tool: &str, install: &str) {
        if let Err(missing) = self.try_skip_without(tool, install) {
            #[allow(clippy::panic)]
            {
                panic!("{missing}");
            }
        }
    }
}

fn default_root() -> PathBuf {
    // shared/ sits one level below the workspace root; the data sits beside
    // the workspace, in ../shared/data.
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join("..")
        .join("shared")
        .join("data")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn absent_file_is_skipped_when_not_required() {
        let dir = DataDir {
            root: PathBuf::from("/nonexistent-mobiscan-data"),
            required: false,
        };
        assert!(dir.try_require("x.ply").unwrap().is_none());
    }

    #[test]
    fn a_missing_tool_skips_only_when_not_required() {
        let mut dir = DataDir {
            root: PathBuf::from("/nonexistent-mobiscan-data"),
            required: false,
        };
        assert!(dir.try_skip_without("pcl_outlier_removal", "apt").is_ok());
        dir.required = true;
        let err = dir
            .try_skip_without("pcl_outlier_removal", "apt")
            .unwrap_err();
        assert!(err.to_string().contains("pcl_outlier_removal"));
    }

    #[test]
    fn absent_file_is_an_error_when_required() {
        let dir = DataDir {
            root: PathBuf::from("/nonexistent-mobiscan-data"),
            required: true,
        };
        let err = dir.try_require("x.ply").unwrap_err();
        assert!(err.to_string().contains("x.ply"));
    }
}
