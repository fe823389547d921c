//! Peak resident memory of this process, resettable, from Linux's /proc.

/// Resets the peak-RSS mark (`VmHWM`) to the current RSS, so the next [`peak_rss_bytes`]
/// covers only what runs after. False where the kernel does not allow it.
pub fn reset_peak() -> bool {
    // "5" clears the high-water mark (Documentation/filesystems/proc.rst, clear_refs).
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// Peak resident set size since start or the last [`reset_peak`].
pub fn peak_rss_bytes() -> Option<u64> {
    status_kib("VmHWM:").map(|k| k * 1024)
}

/// Current resident set size.
pub fn rss_bytes() -> Option<u64> {
    status_kib("VmRSS:").map(|k| k * 1024)
}

fn status_kib(key: &str) -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(key))?;
    line[key.len()..]
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_peak_follows_a_large_allocation_and_resets() {
        let Some(before) = peak_rss_bytes() else {
            return; // not Linux
        };
        let big = vec![1u8; 256 << 20];
        std::hint::black_box(&big);
        let with = peak_rss_bytes().unwrap();
        assert!(with >= before.max(200 << 20), "{before} -> {with}");
        drop(big);
        if reset_peak() {
            let after = peak_rss_bytes().unwrap();
            assert!(after + (128 << 20) < with, "reset: {with} -> {after}");
        }
        assert!(rss_bytes().unwrap() > 0);
    }
}
