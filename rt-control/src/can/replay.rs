//! `candump -L` log replay. Frames that the master itself would send
//! (NMT, SYNC, RPDOs, SDO requests) are skipped; the rest are delivered in
//! log order at the first cycle whose time is later than their log time
//! (relative to the first frame and the first cycle): a frame logged while
//! a cycle ran is read by the next cycle, as it was on the live bus.
//! Frames the master sends are kept for inspection.
//!
//! ```
//! use mobiscan_rt_control::can::{CanBus, replay::ReplayBus};
//! let log = "(100.000000) can0 701#00\n(100.010000) can0 181#37020000\n(100.010000) can0 000#0100\n";
//! let mut bus = ReplayBus::builder().text(log, "inline").create().unwrap();
//! bus.begin_cycle(0);
//! assert!(bus.recv().unwrap().is_none()); // logged during cycle 0: read by cycle 1
//! bus.begin_cycle(2_000_000);
//! assert_eq!(bus.recv().unwrap().map(|f| f.id), Some(0x701));
//! assert!(bus.recv().unwrap().is_none()); // 0x181 is due after 10 ms
//! bus.begin_cycle(12_000_000);
//! assert_eq!(bus.recv().unwrap().map(|f| f.id), Some(0x181));
//! assert!(bus.recv().unwrap().is_none()); // the NMT frame is the master's own
//! ```

use super::{CanBus, OpenError, RecvError, SendError};
use mobiscan_shared::canopen::{CanFrame, CobKind, classify};
use std::path::PathBuf;

/// Builder for [`ReplayBus`].
#[derive(Debug, Clone, Default)]
pub struct ReplayBusBuilder {
    file: Option<PathBuf>,
    text: Option<(String, String)>,
}

impl ReplayBusBuilder {
    /// Replays this log file.
    pub fn file(mut self, path: impl Into<PathBuf>) -> Self {
        self.file = Some(path.into());
        self
    }

    /// Replays this log text (`name` appears in errors).
    pub fn text(mut self, text: &str, name: &str) -> Self {
        self.text = Some((text.to_string(), name.to_string()));
        self
    }

    /// Parses the whole log up front (no I/O in the cycle).
    ///
    /// # Errors
    /// Unreadable file, or a malformed line (named by line number).
    pub fn create(self) -> Result<ReplayBus, OpenError> {
        let (text, name) = match (self.text, self.file) {
            (Some(t), _) => t,
            (None, Some(p)) => {
                let name = p.display().to_string();
                let text = std::fs::read_to_string(&p).map_err(|cause| OpenError::Io {
                    what: name.clone(),
                    cause,
                })?;
                (text, name)
            }
            (None, None) => (String::new(), "(empty)".into()),
        };
        let mut frames = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let (t_us, f) = CanFrame::parse_candump_line(line).map_err(|cause| OpenError::Log {
                file: name.clone(),
                line: i + 1,
                cause,
            })?;
            if !is_master_tx(&f) {
                frames.push((t_us, f));
            }
        }
        let t0 = frames.first().map_or(0, |(t, _)| *t);
        Ok(ReplayBus {
            frames,
            next: 0,
            t0_us: t0,
            start_ns: None,
            now_ns: 0,
            sent: Vec::with_capacity(4096),
        })
    }
}

fn is_master_tx(f: &CanFrame) -> bool {
    !f.extended
        && matches!(
            classify(f.id),
            CobKind::Nmt | CobKind::Sync | CobKind::Rpdo(..) | CobKind::SdoRx(_)
        )
}

/// Replays a recorded bus.
#[derive(Debug)]
pub struct ReplayBus {
    frames: Vec<(u64, CanFrame)>,
    next: usize,
    t0_us: u64,
    start_ns: Option<u64>,
    now_ns: u64,
    sent: Vec<CanFrame>,
}

impl ReplayBus {
    /// Starts a builder.
    pub fn builder() -> ReplayBusBuilder {
        ReplayBusBuilder::default()
    }

    /// Frames still to deliver.
    pub fn remaining(&self) -> usize {
        self.frames.len() - self.next
    }

    /// Frames the master sent (first 4096 kept, no allocation past that).
    pub fn sent(&self) -> &[CanFrame] {
        &self.sent
    }
}

impl CanBus for ReplayBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), SendError> {
        if self.sent.len() < self.sent.capacity() {
            self.sent.push(*frame);
        }
        Ok(())
    }

    fn recv(&mut self) -> Result<Option<CanFrame>, RecvError> {
        let Some(start) = self.start_ns else {
            return Ok(None);
        };
        let Some(&(t_us, f)) = self.frames.get(self.next) else {
            return Ok(None);
        };
        let due_ns = start + (t_us - self.t0_us) * 1000;
        if due_ns < self.now_ns {
            self.next += 1;
            Ok(Some(f))
        } else {
            Ok(None)
        }
    }

    fn begin_cycle(&mut self, now_ns: u64) {
        if self.start_ns.is_none() {
            self.start_ns = Some(now_ns);
        }
        self.now_ns = now_ns;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn malformed_line_is_named() {
        let e = ReplayBus::builder()
            .text("(1.000000) can0 701#00\nnonsense\n", "bus.log")
            .create()
            .unwrap_err();
        assert_eq!(e.to_string(), "bus.log:2: malformed candump line");
    }

    #[test]
    fn sent_frames_are_kept() {
        let mut bus = ReplayBus::builder().create().unwrap();
        bus.send(&mobiscan_shared::canopen::sync()).unwrap();
        assert_eq!(bus.sent().len(), 1);
        assert_eq!(bus.remaining(), 0);
    }
}
