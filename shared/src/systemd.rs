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
    /// `NOTIFY_SOCKET` is set: a service manager listens.
    under_manager: bool,
}

impl Notifier {
    /// Reads `NOTIFY_SOCKET` / `WATCHDOG_USEC` / `WATCHDOG_PID` as systemd set them.
    pub fn from_env() -> Self {
        Self {
            watchdog_timeout: sd_notify::watchdog_enabled(),
            under_manager: std::env::var_os("NOTIFY_SOCKET").is_some(),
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
/// keeps moving, and optionally `READY=1` once it first moves and a
/// `STATUS=` line now and then. Dropping it stops the thread.
#[derive(Debug)]
pub struct Watchdog {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

/// A status line from the progress count.
type StatusLine = Box<dyn Fn(u64) -> String + Send>;

/// Builds a [`Watchdog`]; see [`Watchdog::builder`].
pub struct WatchdogBuilder {
    notifier: Notifier,
    progress: Arc<AtomicU64>,
    ready: Option<String>,
    status: Option<(Duration, StatusLine)>,
}

impl std::fmt::Debug for WatchdogBuilder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WatchdogBuilder")
            .field("notifier", &self.notifier)
            .field("ready", &self.ready)
            .field("status_every", &self.status.as_ref().map(|(d, _)| *d))
            .finish_non_exhaustive()
    }
}

impl WatchdogBuilder {
    /// Sends `READY=1` with this status line as soon as `progress` first
    /// moves (for a process that is ready once its loop has run).
    pub fn ready_on_first_progress(mut self, status: impl Into<String>) -> Self {
        self.ready = Some(status.into());
        self
    }

    /// Sends `STATUS=` with `line(progress)` every `every` (after READY,
    /// when [`Self::ready_on_first_progress`] is set).
    pub fn status_every(
        mut self,
        every: Duration,
        line: impl Fn(u64) -> String + Send + 'static,
    ) -> Self {
        self.status = Some((every, Box::new(line)));
        self
    }

    /// Starts the thread when there is anything to send: a watchdog systemd
    /// enabled for this process, or READY/STATUS under a service manager.
    /// Otherwise the handle is inert.
    ///
    /// # Errors
    /// When the thread cannot be spawned.
    pub fn create(self) -> std::io::Result<Watchdog> {
        let stop = Arc::new(AtomicBool::new(false));
        let Self {
            notifier,
            progress,
            mut ready,
            status,
        } = self;
        let keep_alive_every = notifier.watchdog_timeout().map(|t| t / 2);
        let reports = notifier.under_manager && (ready.is_some() || status.is_some());
        if keep_alive_every.is_none() && !reports {
            return Ok(Watchdog { stop, thread: None });
        }
        // READY should follow the first progress closely; keep-alives only
        // need to be on time within their half timeout.
        let slice = if ready.is_some() {
            Duration::from_millis(10)
        } else {
            keep_alive_every
                .unwrap_or(Duration::from_millis(100))
                .min(Duration::from_millis(100))
                .max(Duration::from_millis(1))
        };
        let thread_stop = Arc::clone(&stop);
        let thread = std::thread::Builder::new()
            .name("systemd-watchdog".into())
            .spawn(move || {
                let mut last = progress.load(Ordering::Relaxed);
                let mut since_keep_alive = Duration::ZERO;
                let mut since_status = Duration::ZERO;
                // Failed notifications mean the manager went away; the next
                // one tries again, and the watchdog timeout decides.
                while !thread_stop.load(Ordering::Relaxed) {
                    std::thread::sleep(slice);
                    let now = progress.load(Ordering::Relaxed);
                    if let Some(line) = ready.as_ref().filter(|_| now > 0) {
                        let _ = notifier.ready(line);
                        ready = None;
                    }
                    if let Some((every, line)) = status.as_ref().filter(|_| ready.is_none()) {
                        since_status += slice;
                        if since_status >= *every {
                            since_status = Duration::ZERO;
                            let _ = notifier.status(&line(now));
                        }
                    }
                    if let Some(period) = keep_alive_every {
                        since_keep_alive += slice;
                        if since_keep_alive >= period {
                            since_keep_alive = Duration::ZERO;
                            if now != last {
                                last = now;
                                let _ = notifier.keep_alive();
                            }
                        }
                    }
                }
            })?;
        Ok(Watchdog {
            stop,
            thread: Some(thread),
        })
    }
}

impl Watchdog {
    /// A keep-alive thread for `progress`, to be configured further.
    pub fn builder(notifier: Notifier, progress: Arc<AtomicU64>) -> WatchdogBuilder {
        WatchdogBuilder {
            notifier,
            progress,
            ready: None,
            status: None,
        }
    }

    /// Starts the keep-alive thread when systemd enabled a watchdog for
    /// this process; otherwise returns an inert handle
    /// (`Watchdog::builder(notifier, progress).create()`).
    ///
    /// # Errors
    /// When the thread cannot be spawned.
    pub fn spawn(notifier: Notifier, progress: Arc<AtomicU64>) -> std::io::Result<Self> {
        Self::builder(notifier, progress).create()
    }

    /// Whether a thread runs (systemd asked for a watchdog, or READY/STATUS
    /// go to a service manager).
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

/// The service manager's end of a notify socket: a Unix datagram socket
/// as systemd passes it in `NOTIFY_SOCKET`, collecting what a process
/// reports. The integration tests of both processes run the real binaries
/// against it.
///
/// ```
/// use mobiscan_shared::systemd::NotifyListener;
/// use std::time::Duration;
/// let dir = tempfile::tempdir()?;
/// let listener = NotifyListener::bind(&dir.path().join("notify.sock"))?;
/// let sender = std::os::unix::net::UnixDatagram::unbound()?;
/// sender.send_to(b"READY=1\n", listener.path())?;
/// sender.send_to(b"STOPPING=1\n", listener.path())?;
/// let messages = listener.collect_until_stopping(Duration::from_secs(5), || false, |_| {})?;
/// assert_eq!(messages, ["READY=1\n", "STOPPING=1\n"]);
/// # Ok::<(), std::io::Error>(())
/// ```
#[derive(Debug)]
pub struct NotifyListener {
    socket: std::os::unix::net::UnixDatagram,
    path: std::path::PathBuf,
}

impl NotifyListener {
    /// Binds the socket at `path`.
    ///
    /// # Errors
    /// When the socket cannot be bound.
    pub fn bind(path: &std::path::Path) -> std::io::Result<Self> {
        let socket = std::os::unix::net::UnixDatagram::bind(path)?;
        socket.set_read_timeout(Some(Duration::from_millis(200)))?;
        Ok(Self {
            socket,
            path: path.to_path_buf(),
        })
    }

    /// Where the socket is (the value for `NOTIFY_SOCKET`).
    pub fn path(&self) -> &std::path::Path {
        &self.path
    }

    /// Collects messages until one holds `STOPPING=1`, or `limit` passes,
    /// or `finished()` (asked whenever 200 ms pass without a message) says
    /// the process is gone. `on_message` sees each message as it arrives.
    ///
    /// # Errors
    /// A receive error other than the timeout.
    pub fn collect_until_stopping(
        &self,
        limit: Duration,
        mut finished: impl FnMut() -> bool,
        mut on_message: impl FnMut(&str),
    ) -> std::io::Result<Vec<String>> {
        let deadline = std::time::Instant::now() + limit;
        let mut messages = Vec::new();
        let mut buf = [0u8; 4096];
        while std::time::Instant::now() < deadline {
            match self.socket.recv(&mut buf) {
                Ok(n) => {
                    let text = String::from_utf8_lossy(&buf[..n]).into_owned();
                    on_message(&text);
                    let stopping = text.lines().any(|l| l == "STOPPING=1");
                    messages.push(text);
                    if stopping {
                        break;
                    }
                }
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) =>
                {
                    if finished() {
                        break;
                    }
                }
                Err(e) => return Err(e),
            }
        }
        Ok(messages)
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
        // READY once progress moves, then status lines with the count.
        let progress = Arc::new(AtomicU64::new(0));
        let supervisor = Watchdog::builder(notifier, Arc::clone(&progress))
            .ready_on_first_progress("looping")
            .status_every(Duration::from_millis(50), |n| format!("{n} turns"))
            .create()
            .unwrap();
        std::thread::sleep(Duration::from_millis(100));
        assert!(socket.recv(&mut buf).is_err(), "READY before any progress");
        progress.fetch_add(7, Ordering::Relaxed);
        socket
            .set_read_timeout(Some(Duration::from_secs(5)))
            .unwrap();
        let n = socket.recv(&mut buf).unwrap();
        assert_eq!(&buf[..n], b"READY=1\nSTATUS=looping\n");
        let mut saw_status = false;
        for _ in 0..20 {
            let n = socket.recv(&mut buf).unwrap();
            if &buf[..n] == b"STATUS=7 turns\n" {
                saw_status = true;
                break;
            }
        }
        assert!(saw_status, "no status line");
        drop(supervisor);
        unsafe {
            std::env::remove_var("NOTIFY_SOCKET");
            std::env::remove_var("WATCHDOG_USEC");
            std::env::remove_var("WATCHDOG_PID");
        }
    }
}
