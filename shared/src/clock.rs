//! The host clock every mobiscan process stamps with: `CLOCK_MONOTONIC`.
//!
//! rt-control stamps each frame's `host_time_ns` on it, processing measures
//! its latency against it, and the simulator's free-running devices map
//! their own clocks from it. One definition, so the three cannot drift into
//! different clocks (`CLOCK_MONOTONIC` vs `CLOCK_BOOTTIME`, `Instant`'s
//! private epoch).
//!
//! ```
//! use mobiscan_shared::clock::monotonic_ns;
//! let a = monotonic_ns();
//! let b = monotonic_ns();
//! assert!(b >= a);
//! ```

/// `CLOCK_MONOTONIC` now, in ns since an arbitrary epoch (boot on Linux).
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always
    // exists on Linux, so the call cannot fail.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    (ts.tv_sec as u64)
        .saturating_mul(1_000_000_000)
        .saturating_add(ts.tv_nsec as u64)
}
