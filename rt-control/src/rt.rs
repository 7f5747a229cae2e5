//! Real-time process setup: `SCHED_FIFO`, `mlockall`, CPU affinity. Each
//! step is tried and reported; where it is not permitted the process warns
//! clearly and continues with normal scheduling.
//!
//! ```
//! use mobiscan_rt_control::rt::{RtRequest, apply};
//! let report = apply(&RtRequest { priority: 0, cpu: None, lock_memory: false });
//! assert!(report.warnings().is_empty());
//! ```

/// What to try.
#[derive(Debug, Clone, Copy)]
pub struct RtRequest {
    /// SCHED_FIFO priority; 0 = do not try.
    pub priority: i32,
    /// CPU to pin the calling thread to.
    pub cpu: Option<usize>,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`.
    pub lock_memory: bool,
}

/// What happened.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct RtReport {
    /// SCHED_FIFO in effect.
    pub sched_fifo: bool,
    /// Memory locked.
    pub memory_locked: bool,
    /// Pinned to this CPU.
    pub pinned_cpu: Option<usize>,
    warnings: Vec<String>,
}

impl RtReport {
    /// Human-readable warnings for every step that failed.
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }
}

fn errno() -> std::io::Error {
    std::io::Error::last_os_error()
}

/// Applies the request to the calling thread/process.
pub fn apply(req: &RtRequest) -> RtReport {
    let mut rep = RtReport::default();
    if req.lock_memory {
        // SAFETY: plain syscall.
        let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if rc == 0 {
            rep.memory_locked = true;
        } else {
            rep.warnings.push(format!(
                "mlockall not permitted ({}); page faults may delay cycles (grant CAP_IPC_LOCK or raise RLIMIT_MEMLOCK)",
                errno()
            ));
        }
    }
    if let Some(cpu) = req.cpu {
        // SAFETY: cpu_set_t is plain data; CPU_SET writes within it.
        let rc = unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            libc::CPU_SET(cpu, &mut set);
            libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set)
        };
        if rc == 0 {
            rep.pinned_cpu = Some(cpu);
        } else {
            rep.warnings.push(format!(
                "cannot pin to CPU {cpu} ({}); running unpinned",
                errno()
            ));
        }
    }
    if req.priority > 0 {
        let param = libc::sched_param {
            sched_priority: req.priority,
        };
        // SAFETY: valid param pointer.
        let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
        if rc == 0 {
            rep.sched_fifo = true;
        } else {
            rep.warnings.push(format!(
                "SCHED_FIFO priority {} not permitted ({}); using normal scheduling, expect more jitter (grant CAP_SYS_NICE or an rtprio limit)",
                req.priority,
                errno()
            ));
        }
    }
    rep
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn impossible_cpu_is_a_warning_not_an_error() {
        let rep = apply(&RtRequest {
            priority: 0,
            cpu: Some(1000),
            lock_memory: false,
        });
        assert_eq!(rep.pinned_cpu, None);
        assert_eq!(rep.warnings().len(), 1);
    }
}
