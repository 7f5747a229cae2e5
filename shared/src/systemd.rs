//! systemd notifications for `Type=notify` units (`config/systemd/`):
//! `READY=1` once a process is up, `STATUS=` lines, `STOPPING=1`, and a
//! watchdog keep-alive that is sent only while the supervised work makes
//! progress.
//!
//! The keep-alive runs on its own (non-real-time) thread and watches a
//! progress counter the supervised loop bumps (one relaxed atomic add per
//! cycle, nothing else on the real-time path). When the counter stops moving
//! the pings stop, systemd's `WatchdogSec` expires and the unit restarts:
//! a stuck control cycle cannot hide behind a healthy helper thread.
//! Outside systemd (`NOTIFY_SOCKET` unset) every call is a no-op.
//!
//! ```
//! use std::sync::Arc;
//! use std::sync::atomic::{AtomicU64, Ordering};
//! use mobiscan_shared::systemd::{Notifier, Watchdog};
//! let notifier = Notifier::from_env();
//! let progress = Arc::new(AtomicU64::new(0));
//! // Without systemd there is no watchdog to feed.
//! let watchdog = Watchdog::spawn(notifier, Arc::clone(&progress))?;
//! progress.fetch_add(1, Ordering::Relaxed); // once per cycle
//! notifier.ready("cycle running")?;
//! drop(watchdog);
//! # Ok::<(), std::io::Error>(())
//! ```

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use sd_notify::NotifyState;

/// Sends notifications to the service manager, if there is one.
#[derive(Debug, Clone, Copy)]
pub struct Notifier {
    /// The unit's watchdog timeout (`WATCHDOG_USEC`), when enabled for this process.
    watchdog_timeout: Option<Duration>,
}

impl Notifier {
    /// Reads `NOTIFY_SOCKET` / `WATCHDOG_USEC` / `WATCHDOG_PID` as systemd set them.
    pub fn from_env() -> Self {
        Self {
            watchdog_timeout: sd_notify::watchdog_enabled(),
        }
    }

    /// The watchdog timeout systemd enforces, if any.
    pub fn watchdog_timeout(&self) -> Option<Duration> {
        self.watchdog_timeout
    }

    /// `READY=1` with a status line.
    ///
    /// # Errors
    /// When the notification socket exists but cannot be written.
    pub fn ready(&self, status: &str) -> std::io::Result<()> {
        sd_notify::notify(&[NotifyState::Ready, NotifyState::Status(status)])
    }

    /// A `STATUS=` line (shown by `systemctl status`).
    ///
    /// # Errors
    /// When the notification socket exists but cannot be written.
    pub fn status(&self, status: &str) -> std::io::Result<()> {
        sd_notify::notify(&[NotifyState::Status(status)])
    }

    /// `STOPPING=1`: a controlled shutdown has begun.
    ///
    /// # Errors
    /// When the notification socket exists but cannot be written.
    pub fn stopping(&self) -> std::io::Result<()> {
        sd_notify::notify(&[NotifyState::Stopping])
    }

    /// One `WATCHDOG=1` keep-alive.
    ///
    /// # Errors
    /// When the notification socket exists but cannot be written.
    pub fn keep_alive(&self) -> std::io::Result<()> {
        sd_notify::notify(&[NotifyState::Watchdog])
    }
}

/// A thread that sends `WATCHDOG=1` every half timeout while `progress`
/// keeps moving. Dropping it stops the thread.
#[derive(Debug)]
pub struct Watchdog {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl Watchdog {
    /// Starts the keep-alive thread when systemd enabled a watchdog for
    /// this process; otherwise returns an inert handle.
    ///
    /// # Errors
    /// When the thread cannot be spawned.
    pub fn spawn(notifier: Notifier, progress: Arc<AtomicU64>) -> std::io::Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let Some(timeout) = notifier.watchdog_timeout() else {
            return Ok(Self { stop, thread: None });
        };
        let period = timeout / 2;
        let thread_stop = Arc::clone(&stop);
        let thread = std::thread::Builder::new()
            .name("systemd-watchdog".into())
            .spawn(move || {
                let mut last = progress.load(Ordering::Relaxed);
                // Sleep in short slices so a drop is not held up by a long period.
                let slice = period
                    .min(Duration::from_millis(100))
                    .max(Duration::from_millis(1));
                let mut waited = Duration::ZERO;
                while !thread_stop.load(Ordering::Relaxed) {
                    std::thread::sleep(slice);
                    waited += slice;
                    if waited < period {
                        continue;
                    }
                    waited = Duration::ZERO;
                    let now = progress.load(Ordering::Relaxed);
                    if now != last {
                        last = now;
                        // A failed ping means the manager went away; the
                        // next one tries again, and the timeout decides.
                        let _ = notifier.keep_alive();
                    }
                }
            })?;
        Ok(Self {
            stop,
            thread: Some(thread),
        })
    }

    /// Whether a keep-alive thread runs (systemd asked for a watchdog).
    pub fn is_active(&self) -> bool {
        self.thread.is_some()
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::net::UnixDatagram;

    /// One test owns the process environment: the notify socket is a real
    /// Unix datagram socket, as systemd provides it.
    #[test]
    fn ready_status_and_keep_alives_reach_the_socket_only_while_progressing() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("notify.sock");
        let socket = UnixDatagram::bind(&path).unwrap();
        socket
            .set_read_timeout(Some(Duration::from_secs(5)))
            .unwrap();
        // SAFETY: this is the only test in the crate that touches these
        // variables, and nothing else reads them concurrently.
        unsafe {
            std::env::set_var("NOTIFY_SOCKET", &path);
            std::env::set_var("WATCHDOG_USEC", "200000");
            std::env::set_var("WATCHDOG_PID", std::process::id().to_string());
        }
        let notifier = Notifier::from_env();
        assert_eq!(
            notifier.watchdog_timeout(),
            Some(Duration::from_millis(200))
        );
        notifier.ready("up").unwrap();
        let mut buf = [0u8; 256];
        let n = socket.recv(&mut buf).unwrap();
        let text = std::str::from_utf8(&buf[..n]).unwrap();
        assert!(
            text.contains("READY=1") && text.contains("STATUS=up"),
            "{text}"
        );

        let progress = Arc::new(AtomicU64::new(0));
        let watchdog = Watchdog::spawn(notifier, Arc::clone(&progress)).unwrap();
        assert!(watchdog.is_active());
        // Progress: keep-alives arrive.
        let mut pings = 0;
        for _ in 0..10 {
            progress.fetch_add(1, Ordering::Relaxed);
            std::thread::sleep(Duration::from_millis(60));
        }
        socket
            .set_read_timeout(Some(Duration::from_millis(10)))
            .unwrap();
        while let Ok(n) = socket.recv(&mut buf) {
            assert_eq!(&buf[..n], b"WATCHDOG=1\n");
            pings += 1;
        }
        assert!(pings >= 1, "no keep-alive while progressing");
        // No progress: the pings stop.
        std::thread::sleep(Duration::from_millis(400));
        while socket.recv(&mut buf).is_ok() {}
        std::thread::sleep(Duration::from_millis(500));
        assert!(
            socket.recv(&mut buf).is_err(),
            "a keep-alive without progress"
        );
        drop(watchdog);
        unsafe {
            std::env::remove_var("NOTIFY_SOCKET");
            std::env::remove_var("WATCHDOG_USEC");
            std::env::remove_var("WATCHDOG_PID");
        }
    }
}
