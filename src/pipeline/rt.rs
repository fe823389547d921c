//! Real-time hygiene for the control thread: SCHED_FIFO, locked memory, a pinned core.
//!
//! Each is applied when the OS permits and reported otherwise; none is required to run (a
//! development laptop has no RT privileges), but the run report says what was not granted.

/// What real-time settings took effect.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RtStatus {
    /// Warnings for settings that were not granted.
    pub warnings: Vec<String>,
    /// The core the control thread is pinned to.
    pub control_core: Option<usize>,
}

/// Cores this process may run on.
pub fn allowed_cores() -> Vec<usize> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: `set` is a plain bit set that sched_getaffinity fills; size is passed.
        unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) == 0 {
                return (0..libc::CPU_SETSIZE as usize)
                    .filter(|c| libc::CPU_ISSET(*c, &set))
                    .collect();
            }
        }
    }
    (0..std::thread::available_parallelism().map_or(1, |n| n.get())).collect()
}

/// Pins the calling thread to `cores`.
pub fn pin_current_thread(cores: &[usize]) -> Result<(), String> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: as above; pid 0 is the calling thread.
        unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            for c in cores {
                libc::CPU_SET(*c, &mut set);
            }
            if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
                return Err(format!(
                    "cannot pin to cores {cores:?}: {}",
                    std::io::Error::last_os_error()
                ));
            }
        }
        Ok(())
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = cores;
        Err("thread pinning is only implemented on Linux".into())
    }
}

/// Splits cores: the last one for the control thread, the rest for everything else (the
/// inference worker pins itself there before building sessions, so ONNX Runtime's pool
/// threads inherit that mask and stay off the control core).
pub fn plan_cores() -> (Option<usize>, Vec<usize>) {
    let cores = allowed_cores();
    match cores.split_last() {
        Some((last, rest)) if !rest.is_empty() => (Some(*last), rest.to_vec()),
        _ => (None, cores),
    }
}

/// Applies SCHED_FIFO at `priority`, mlockall and pinning to the calling (control) thread.
pub fn make_current_thread_realtime(priority: i32, core: Option<usize>) -> RtStatus {
    let mut status = RtStatus::default();
    #[cfg(target_os = "linux")]
    {
        // SAFETY: sched_param is a plain struct; pid 0 is the calling thread.
        let rc = unsafe {
            let param = libc::sched_param {
                sched_priority: priority,
            };
            libc::sched_setscheduler(0, libc::SCHED_FIFO, &param)
        };
        if rc != 0 {
            status.warnings.push(format!(
                "SCHED_FIFO {priority} not granted ({}); the control loop runs at normal priority (grant CAP_SYS_NICE or rtprio in limits.conf)",
                std::io::Error::last_os_error()
            ));
        }
        // SAFETY: mlockall takes flags only.
        if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0 {
            status.warnings.push(format!(
                "mlockall not granted ({}); pages may be swapped or faulted on the control path (raise memlock)",
                std::io::Error::last_os_error()
            ));
        }
    }
    #[cfg(not(target_os = "linux"))]
    status
        .warnings
        .push("real-time scheduling is only implemented on Linux".into());
    match core {
        Some(c) => match pin_current_thread(&[c]) {
            Ok(()) => status.control_core = Some(c),
            Err(e) => status.warnings.push(e),
        },
        None => status
            .warnings
            .push("only one core available: the control thread shares it with inference".into()),
    }
    status
}
