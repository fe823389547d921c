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

/// K up to which no memory check is made: such chunks are what the model is measured with.
pub const PROBE_CANDIDATES: usize = 8;

/// What one chunk costs in memory on this machine, measured: the peak resident memory of a
/// chunk of K = 1 and of K = [`PROBE_CANDIDATES`], extrapolated linearly in K (the candidates'
/// activations grow with K; the weights and the observation's encoding do not).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MemoryModel {
    /// Peak resident bytes while a chunk of K = 1 ran.
    pub peak_k1: u64,
    /// Peak resident bytes while a chunk of `probe_k` ran.
    pub peak_probe: u64,
    /// The K of `peak_probe`.
    pub probe_k: usize,
    /// Resident bytes after the probes.
    pub resident: u64,
}

impl MemoryModel {
    /// Extra bytes per candidate.
    pub fn per_candidate(&self) -> u64 {
        self.peak_probe.saturating_sub(self.peak_k1) / (self.probe_k.max(2) as u64 - 1)
    }

    /// Bytes beyond what is resident now that a chunk of `k` candidates needs.
    pub fn extra_for(&self, k: usize) -> u64 {
        let above = self.peak_probe.saturating_sub(self.resident);
        let more = (k.saturating_sub(self.probe_k) as u64).saturating_mul(self.per_candidate());
        above.saturating_add(more)
    }

    /// Refuses `k` when a chunk of it needs more than `available` bytes.
    pub fn check(&self, k: usize, available: u64) -> Result<(), super::ProfilingError> {
        let need = self.extra_for(k);
        if need <= available {
            return Ok(());
        }
        let mib = |b: u64| b as f64 / (1024.0 * 1024.0);
        let fits = available.saturating_sub(self.peak_probe.saturating_sub(self.resident))
            / self.per_candidate().max(1)
            + self.probe_k as u64;
        Err(super::ProfilingError::Request(format!(
            "K = {k} candidates needs about {:.0} MiB more memory for one chunk ({:.2} MiB per candidate, measured here with K = 1 and K = {}), but only {:.0} MiB is available (MemAvailable); use --candidates {} or fewer",
            mib(need),
            mib(self.per_candidate()),
            self.probe_k,
            mib(available),
            fits.max(1)
        )))
    }
}

/// Before a chunk of `k` > [`PROBE_CANDIDATES`] candidates runs: measures the
/// [`MemoryModel`] on `obs` and refuses `k` if the machine cannot hold one chunk of it.
/// Nothing is checked where peak memory cannot be measured (not Linux).
pub fn check_candidates_fit(
    policy: &mut crate::policy::Policy,
    obs: &crate::policy::Observation,
    language: &crate::bundle::Language,
    k: usize,
) -> Result<(), crate::Error> {
    if k <= PROBE_CANDIDATES {
        return Ok(());
    }
    let Some(model) = measure(policy, obs, language, PROBE_CANDIDATES)? else {
        return Ok(());
    };
    match available_bytes() {
        Some(free) => Ok(model.check(k, free)?),
        None => Ok(()),
    }
}

fn measure(
    policy: &mut crate::policy::Policy,
    obs: &crate::policy::Observation,
    language: &crate::bundle::Language,
    probe_k: usize,
) -> Result<Option<MemoryModel>, crate::Error> {
    let noise = crate::policy::Noise::Seeded(0);
    // The first chunk sets up what every chunk shares (arenas, caches): not per candidate.
    policy.infer(obs, language, 1, &noise)?;
    let mut peak = |k: usize| -> Result<Option<u64>, crate::Error> {
        if !reset_peak() {
            return Ok(None);
        }
        policy.infer(obs, language, k, &noise)?;
        Ok(peak_rss_bytes())
    };
    let (Some(peak_k1), Some(peak_probe)) = (peak(1)?, peak(probe_k)?) else {
        return Ok(None);
    };
    Ok(rss_bytes().map(|resident| MemoryModel {
        peak_k1,
        peak_probe,
        probe_k,
        resident,
    }))
}

/// Memory this process can still take: the kernel's `MemAvailable`, lowered to what the
/// process's cgroup (a container's limit) leaves, if that is less. `None` where unknown.
pub fn available_bytes() -> Option<u64> {
    let meminfo = std::fs::read_to_string("/proc/meminfo").ok()?;
    let available = meminfo_kib(&meminfo, "MemAvailable:")? * 1024;
    Some(match cgroup_headroom() {
        Some(h) => available.min(h),
        None => available,
    })
}

/// `memory.max − memory.current` of this process's cgroup (v2), if it has a limit.
fn cgroup_headroom() -> Option<u64> {
    let cgroup = std::fs::read_to_string("/proc/self/cgroup").ok()?;
    let rel = cgroup.lines().find_map(|l| l.strip_prefix("0::"))?;
    let dir = std::path::Path::new("/sys/fs/cgroup").join(rel.trim_start_matches('/'));
    let read = |f: &str| std::fs::read_to_string(dir.join(f)).ok();
    let max: u64 = read("memory.max")?.trim().parse().ok()?; // "max": no limit
    let current: u64 = read("memory.current")?.trim().parse().ok()?;
    Some(max.saturating_sub(current))
}

fn meminfo_kib(text: &str, key: &str) -> Option<u64> {
    let line = text.lines().find(|l| l.starts_with(key))?;
    line[key.len()..]
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()
}

fn status_kib(key: &str) -> Option<u64> {
    // /proc/self/status writes its sizes as /proc/meminfo does: `Key:   123 kB`.
    meminfo_kib(&std::fs::read_to_string("/proc/self/status").ok()?, key)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_model_extrapolates_per_candidate_and_names_what_fits() {
        let mib = 1024 * 1024;
        let m = MemoryModel {
            peak_k1: 100 * mib,
            peak_probe: 107 * mib,
            probe_k: 8,
            resident: 100 * mib,
        };
        assert_eq!(m.per_candidate(), mib);
        assert_eq!(m.extra_for(8), 7 * mib);
        assert_eq!(m.extra_for(1000), 7 * mib + 992 * mib);
        m.check(1000, 2000 * mib).unwrap();
        let e = m.check(1000, 500 * mib).unwrap_err().to_string();
        assert!(
            e.contains("K = 1000") && e.contains("999 MiB") && e.contains("500 MiB"),
            "{e}"
        );
        assert!(e.contains("--candidates 501 or fewer"), "{e}");
    }

    #[test]
    fn available_memory_is_read_from_meminfo() {
        let text = "MemTotal:       24000000 kB\nMemAvailable:   1234 kB\n";
        assert_eq!(meminfo_kib(text, "MemAvailable:"), Some(1234));
        if std::path::Path::new("/proc/meminfo").exists() {
            assert!(available_bytes().unwrap() > 0);
        }
    }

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
