//! SIGTERM and SIGINT as a flag the process polls: systemd's stop and an
//! operator's Ctrl-C both become a controlled stop (rt-control brings the
//! drives to rest, processing drains the pipeline and writes its outputs)
//! instead of the default of dying with data unwritten.
//!
//! One process-wide flag: a signal handler can do nothing but store to an
//! atomic, so the loop that owns the stop reads it.
//!
//! ```
//! use mobiscan_shared::signals;
//! signals::install_termination_handlers();
//! assert!(!signals::termination_requested());
//! ```

use std::sync::atomic::{AtomicBool, Ordering};

static TERMINATION_REQUESTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_terminate(_signal: libc::c_int) {
    TERMINATION_REQUESTED.store(true, Ordering::Relaxed);
}

/// Turns SIGTERM and SIGINT into the termination flag (instead of ending
/// the process). Idempotent.
pub fn install_termination_handlers() {
    // SAFETY: the handler only stores to an atomic (async-signal-safe).
    unsafe {
        libc::signal(
            libc::SIGTERM,
            on_terminate as *const () as libc::sighandler_t,
        );
        libc::signal(
            libc::SIGINT,
            on_terminate as *const () as libc::sighandler_t,
        );
    }
}

/// Whether SIGTERM or SIGINT has arrived (the flag stays set).
pub fn termination_requested() -> bool {
    TERMINATION_REQUESTED.load(Ordering::Relaxed)
}

/// Whether SIGTERM or SIGINT has arrived since the last call (clears the
/// flag: a second signal is a second request).
pub fn take_termination_request() -> bool {
    TERMINATION_REQUESTED.swap(false, Ordering::Relaxed)
}
