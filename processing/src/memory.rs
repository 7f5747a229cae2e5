//! How much memory this process has used: the peak resident set the
//! kernel recorded (`VmHWM` in `/proc/self/status`), reported in the
//! summaries so memory bounds are measured, not assumed.
//!
//! ```
//! let peak = mobiscan_processing::memory::peak_rss_mib();
//! assert!(peak.is_none_or(|mib| mib > 0.0));
//! ```

/// Peak resident set size of this process, MiB (`None` where `/proc` is
/// not mounted).
pub fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}
