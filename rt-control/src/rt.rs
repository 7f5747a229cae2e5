//! Real-time process setup: `SCHED_FIFO`, `mlockall`, CPU affinity. Each
//! step is tried and reported; where it is not permitted the process warns
//! clearly and continues with normal scheduling.
//!
//! Placement, in the order rt-control applies it:
//!
//! 1. [`apply_helpers`] on the main thread before any other thread starts:
//!    `mlockall`, normal scheduling and affinity to `cycle.helper_cpus`.
//!    Every thread spawned afterwards (receivers, janitor, recorder,
//!    telemetry, logger) inherits that, so none of them runs at the
//!    cycle's priority or on its CPU. (Before, they inherited the cycle's
//!    `SCHED_FIFO` 80 and its CPU: the scanner thread's 64 KiB frame copy
//!    then held the cycle off its deadline, and the cycle's p99 jitter
//!    roughly tripled with the stream on.)
//! 2. [`raise_receiver`] at the start of the tracker and scanner threads:
//!    `SCHED_FIFO` at `cycle.receiver_priority` (below the cycle's), when
//!    configured.
//! 3. [`apply`] on the main thread just before the first cycle: the
//!    cycle's `SCHED_FIFO` priority and CPU.
//!
//! ```
//! use mobiscan_rt_control::rt::{HelperRequest, RtRequest, apply, apply_helpers};
//! let mut report = apply_helpers(&HelperRequest { cpus: None, lock_memory: false, cycle_priority: 0 });
//! report.merge(apply(&RtRequest { priority: 0, cpu: None, lock_memory: false }));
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
    /// The other threads are pinned to these CPUs.
    pub helper_cpus: Option<Vec<usize>>,
    /// The cycle's `SCHED_FIFO` priority was permitted when probed before
    /// any other thread started (see [`apply_helpers`]).
    pub cycle_fifo_permitted: bool,
    warnings: Vec<String>,
}

impl RtReport {
    /// Human-readable warnings for every step that failed.
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }

    /// Folds a later step's report into this one.
    pub fn merge(&mut self, later: RtReport) {
        self.sched_fifo |= later.sched_fifo;
        self.memory_locked |= later.memory_locked;
        self.pinned_cpu = later.pinned_cpu.or(self.pinned_cpu);
        self.helper_cpus = later.helper_cpus.or(self.helper_cpus.take());
        self.cycle_fifo_permitted |= later.cycle_fifo_permitted;
        self.warnings.extend(later.warnings);
    }
}

/// Where every thread but the cycle runs.
#[derive(Debug, Clone, Default)]
pub struct HelperRequest {
    /// CPUs to pin the calling thread (and so every thread it starts) to.
    pub cpus: Option<Vec<usize>>,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`.
    pub lock_memory: bool,
    /// The cycle's `SCHED_FIFO` priority (0: none), probed here so that
    /// receivers are raised only when the cycle will be above them.
    pub cycle_priority: i32,
}

/// Pins the calling thread to `cpus` (empty: nothing to do).
///
/// # Errors
/// The OS error when the kernel refuses (a CPU that does not exist or is
/// outside this process's cpuset, or no permission).
pub fn pin_thread(cpus: &[usize]) -> std::io::Result<()> {
    if cpus.is_empty() {
        return Ok(());
    }
    // SAFETY: cpu_set_t is plain data; CPU_SET writes within it for CPU
    // numbers below CPU_SETSIZE, which is checked first.
    let rc = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for &cpu in cpus {
            if cpu >= libc::CPU_SETSIZE as usize {
                return Err(std::io::Error::from_raw_os_error(libc::EINVAL));
            }
            libc::CPU_SET(cpu, &mut set);
        }
        libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set)
    };
    if rc == 0 { Ok(()) } else { Err(errno()) }
}

fn lock_memory(rep: &mut RtReport) {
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

/// Sets the calling thread's policy; `Err` with the OS error when refused.
fn set_scheduler(policy: libc::c_int, priority: i32) -> std::io::Result<()> {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: valid param pointer; pid 0 is the calling thread.
    let rc = unsafe { libc::sched_setscheduler(0, policy, &param) };
    if rc == 0 { Ok(()) } else { Err(errno()) }
}

/// Step 1 (see the module documentation): memory locked, normal
/// scheduling, the calling thread pinned to the helper CPUs, so every
/// thread it starts from now on inherits that placement. It also probes
/// whether the cycle's `SCHED_FIFO` priority will be granted
/// ([`RtReport::cycle_fifo_permitted`]): receivers raised to FIFO while
/// the cycle is refused it would outrank the cycle.
pub fn apply_helpers(req: &HelperRequest) -> RtReport {
    let mut rep = RtReport::default();
    if req.lock_memory {
        lock_memory(&mut rep);
    }
    if req.cycle_priority > 0 {
        rep.cycle_fifo_permitted = set_scheduler(libc::SCHED_FIFO, req.cycle_priority).is_ok();
    }
    // Explicitly, not by inheritance: a policy set on the whole process
    // (`chrt`, a unit's `CPUSchedulingPolicy=`) would otherwise pass to
    // every helper thread, and the probe above must not.
    if let Err(e) = set_scheduler(libc::SCHED_OTHER, 0) {
        rep.warnings.push(format!(
            "cannot set normal scheduling for the receiver/recorder threads ({e}); they keep the process's policy"
        ));
    }
    if let Some(cpus) = &req.cpus {
        match pin_thread(cpus) {
            Ok(()) => rep.helper_cpus = Some(cpus.clone()),
            Err(e) => rep.warnings.push(format!(
                "cannot pin the receiver/recorder threads to CPUs {cpus:?} ({e}); they run unpinned and may share the cycle's CPU"
            )),
        }
    }
    rep
}

/// Step 2: `SCHED_FIFO` at `priority` for the calling receiver thread (0:
/// nothing to do). A warning, never an error, where it is not permitted.
pub fn raise_receiver(priority: i32) -> Option<String> {
    if priority <= 0 {
        return None;
    }
    set_scheduler(libc::SCHED_FIFO, priority).err().map(|e| {
        format!(
            "receiver SCHED_FIFO priority {priority} not permitted ({e}); the receiver runs with normal scheduling"
        )
    })
}

fn errno() -> std::io::Error {
    std::io::Error::last_os_error()
}

/// Applies the request to the calling thread/process.
pub fn apply(req: &RtRequest) -> RtReport {
    let mut rep = RtReport::default();
    if req.lock_memory {
        lock_memory(&mut rep);
    }
    if let Some(cpu) = req.cpu {
        match pin_thread(&[cpu]) {
            Ok(()) => rep.pinned_cpu = Some(cpu),
            Err(e) => rep.warnings.push(format!(
                "cannot pin the control cycle to CPU {cpu} ({e}); it keeps the main thread's affinity (cycle.helper_cpus when those were pinned)"
            )),
        }
    }
    if req.priority > 0 {
        match set_scheduler(libc::SCHED_FIFO, req.priority) {
            Ok(()) => rep.sched_fifo = true,
            Err(e) => rep.warnings.push(format!(
                "SCHED_FIFO priority {} not permitted ({e}); using normal scheduling, expect more jitter (grant CAP_SYS_NICE or an rtprio limit)",
                req.priority
            )),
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

    #[test]
    fn helpers_get_normal_scheduling_even_after_the_fifo_probe() {
        std::thread::spawn(|| {
            let rep = apply_helpers(&HelperRequest {
                cpus: None,
                lock_memory: false,
                cycle_priority: 50,
            });
            // Whether FIFO 50 is permitted depends on the user; the thread
            // (and so every thread it starts) is back at SCHED_OTHER.
            // SAFETY: plain syscall on the calling thread.
            assert_eq!(unsafe { libc::sched_getscheduler(0) }, libc::SCHED_OTHER);
            let child = std::thread::spawn(|| {
                // SAFETY: as above.
                unsafe { libc::sched_getscheduler(0) }
            });
            assert_eq!(child.join().unwrap(), libc::SCHED_OTHER);
            // SAFETY: plain syscall.
            let root = unsafe { libc::geteuid() } == 0;
            if root {
                assert!(rep.cycle_fifo_permitted, "{:?}", rep.warnings());
            }
        })
        .join()
        .unwrap();
    }

    #[test]
    fn helper_placement_is_inherited_by_new_threads() {
        // On a thread of its own so the test runner's threads keep theirs.
        std::thread::spawn(|| {
            // A CPU this process may use (a container's cpuset need not
            // hold CPU 0).
            // SAFETY: cpu_set_t is plain data; the call fills it.
            let allowed = unsafe {
                let mut set: libc::cpu_set_t = std::mem::zeroed();
                assert_eq!(
                    libc::sched_getaffinity(0, size_of::<libc::cpu_set_t>(), &mut set),
                    0
                );
                (0..libc::CPU_SETSIZE as usize).find(|&c| libc::CPU_ISSET(c, &set))
            };
            let cpu = allowed.unwrap();
            let rep = apply_helpers(&HelperRequest {
                cpus: Some(vec![cpu]),
                lock_memory: false,
                cycle_priority: 0,
            });
            assert!(rep.warnings().is_empty(), "{:?}", rep.warnings());
            assert_eq!(rep.helper_cpus, Some(vec![cpu]));
            let child = std::thread::spawn(move || {
                // SAFETY: cpu_set_t is plain data; the call fills it.
                unsafe {
                    let mut set: libc::cpu_set_t = std::mem::zeroed();
                    assert_eq!(
                        libc::sched_getaffinity(0, size_of::<libc::cpu_set_t>(), &mut set),
                        0
                    );
                    (libc::CPU_ISSET(cpu, &set), libc::CPU_COUNT(&set))
                }
            });
            assert_eq!(child.join().unwrap(), (true, 1));
            let mut bad = apply_helpers(&HelperRequest {
                cpus: Some(vec![1000]),
                lock_memory: false,
                cycle_priority: 0,
            });
            assert_eq!(bad.helper_cpus, None);
            assert_eq!(bad.warnings().len(), 1);
            bad.merge(rep);
            assert_eq!(bad.helper_cpus, Some(vec![cpu]));
            assert_eq!(bad.warnings().len(), 1);
        })
        .join()
        .unwrap();
    }
}
