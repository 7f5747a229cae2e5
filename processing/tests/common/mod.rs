//! What the `processing` command-line tests share: the binary under test,
//! and running it to success (with its stderr in the failure message) and
//! to its JSON summary.

#![cfg(test)] // test code: clippy allows unwrap here as in the tests
#![allow(dead_code)] // each test binary uses its own part of this

use std::process::{Command, Output};

/// The `processing` binary of this build.
pub fn processing() -> Command {
    Command::new(env!("CARGO_BIN_EXE_processing"))
}

/// Runs `command` and asserts that it succeeded, showing its stderr when
/// it did not.
pub fn succeeds(command: &mut Command) -> Output {
    let out = command.output().unwrap();
    assert!(
        out.status.success(),
        "{:?} failed ({}): {}",
        command,
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Runs `command` to success and parses the one JSON object it printed.
pub fn json(command: &mut Command) -> serde_json::Value {
    let out = succeeds(command);
    serde_json::from_slice(&out.stdout).unwrap()
}
