//! Thread placement: which cores and scheduling class every thread of a run gets.
//!
//! pthreads inherit their creator's scheduling policy and CPU mask, so a thread spawned from a
//! pinned SCHED_FIFO thread would silently become real-time on the control core. Nothing here
//! relies on inheritance: the [`CorePlan`] is taken once from the process's mask, and every
//! thread the runtime starts (control, inference and ONNX Runtime's pool, observation, robot
//! I/O, recorder) calls [`apply`] with its [`ThreadRole`] first, which sets both the class and
//! the mask explicitly. [`census`] reads back what every thread of the process really has.

use std::sync::OnceLock;

/// SCHED_FIFO priority of the control thread.
pub const CONTROL_PRIORITY: i32 = 80;
/// SCHED_FIFO priority of robot I/O that must keep time (a controller link): below the
/// control thread, above everything that is not real-time.
pub const IO_PRIORITY: i32 = 70;

/// How a thread is scheduled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ThreadRole {
    /// The control loop: SCHED_FIFO [`CONTROL_PRIORITY`], pinned to the control core alone.
    Control,
    /// I/O with a real controller that must keep time whatever inference does (the serial
    /// link's reader and writer, the robot thread that sends its setpoints): SCHED_FIFO
    /// [`IO_PRIORITY`], on the control core, where no inference thread may run.
    Io,
    /// Everything else (inference, ONNX Runtime's pool, capture, the simulated robot,
    /// recording): SCHED_OTHER, pinned to the cores that are not the control core.
    Worker,
}

/// The split of the process's cores between the control thread and everything else.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CorePlan {
    /// The control thread's core; `None` with a single core (then it shares it).
    pub control: Option<usize>,
    /// Cores for every other thread (never empty).
    pub others: Vec<usize>,
}

impl CorePlan {
    /// Splits `cores` (the process's allowed cores): the last for control, the rest for the
    /// others; one core is shared by all.
    pub fn split(cores: &[usize]) -> Self {
        match cores.split_last() {
            Some((last, rest)) if !rest.is_empty() => Self {
                control: Some(*last),
                others: rest.to_vec(),
            },
            _ => Self {
                control: None,
                others: if cores.is_empty() {
                    vec![0]
                } else {
                    cores.to_vec()
                },
            },
        }
    }

    /// The plan for this process, taken from its mask the first time it is asked for (before
    /// any thread of the runtime pinned itself) and the same ever after: a later episode can
    /// never plan from a thread that an earlier one pinned.
    pub fn of_process() -> &'static CorePlan {
        static PLAN: OnceLock<CorePlan> = OnceLock::new();
        PLAN.get_or_init(|| Self::split(&process_cores()))
    }

    /// The cores a thread of `role` may run on.
    pub fn cores_for(&self, role: ThreadRole) -> Vec<usize> {
        match (role, self.control) {
            (ThreadRole::Control | ThreadRole::Io, Some(c)) => vec![c],
            _ => self.others.clone(),
        }
    }

    /// ONNX Runtime's affinity string for `threads` pool threads (`intra_op_num_threads - 1`:
    /// the calling thread is not in the pool): one entry per thread, round-robin over the
    /// non-control cores. ONNX Runtime numbers logical processors from 1.
    pub fn ort_affinity(&self, threads: usize) -> String {
        (0..threads)
            .map(|i| (self.others[i % self.others.len()] + 1).to_string())
            .collect::<Vec<_>>()
            .join(";")
    }
}

/// The cores the process may run on: the main thread's mask (thread id = process id), read
/// once by [`CorePlan::of_process`] before the runtime pins anything.
fn process_cores() -> Vec<usize> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: `set` is a plain bit set that sched_getaffinity fills; its size is passed.
        unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            if libc::sched_getaffinity(
                libc::getpid(),
                std::mem::size_of::<libc::cpu_set_t>(),
                &mut set,
            ) == 0
            {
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

/// Moves every thread of the process that may run on the control core onto the other cores
/// (threads started by libraries, and the main thread, which waits while an episode runs),
/// except real-time threads, which took their place with a role ([`ThreadRole::Io`]). Call
/// before the control thread starts; returns how many threads were moved.
pub fn keep_off_control_core(plan: &CorePlan) -> usize {
    let Some(control) = plan.control else {
        return 0;
    };
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return 0;
    };
    let mut moved = 0;
    for task in tasks.flatten() {
        let Some(tid) = task
            .file_name()
            .to_str()
            .and_then(|t| t.parse::<i32>().ok())
        else {
            continue;
        };
        let realtime = std::fs::read_to_string(task.path().join("stat"))
            .ok()
            .and_then(|s| stat_policy(&s))
            .is_some_and(|p| p == 1 || p == 2);
        if realtime {
            continue;
        }
        let allowed = std::fs::read_to_string(task.path().join("status"))
            .ok()
            .and_then(|s| {
                s.lines()
                    .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
                    .map(parse_core_list)
            })
            .unwrap_or_default();
        if allowed.contains(&control) && pin_thread(tid, &plan.others).is_ok() {
            moved += 1;
        }
    }
    moved
}

/// Pins thread `tid` of this process to `cores`.
fn pin_thread(tid: i32, cores: &[usize]) -> Result<(), String> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: `set` is a plain bit set filled here; its size is passed; `tid` names a
        // thread of this process (an id that ended meanwhile only makes the call fail).
        unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            for c in cores {
                libc::CPU_SET(*c, &mut set);
            }
            if libc::sched_setaffinity(tid, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
                return Err(std::io::Error::last_os_error().to_string());
            }
        }
        Ok(())
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = (tid, cores);
        Err("thread pinning is only implemented on Linux".into())
    }
}

/// What [`apply`] could not grant (empty when everything took effect).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RtStatus {
    /// Warnings for settings that were not granted.
    pub warnings: Vec<String>,
    /// The core the control thread is pinned to.
    pub control_core: Option<usize>,
}

/// Gives the calling thread the class and mask of `role` under `plan`, explicitly (whatever
/// it inherited). For [`ThreadRole::Control`] also locks memory; what the OS refuses is
/// reported, not fatal (a development machine has no real-time privileges).
pub fn apply(role: ThreadRole, plan: &CorePlan) -> RtStatus {
    let mut status = RtStatus::default();
    #[cfg(target_os = "linux")]
    {
        let (policy, priority) = match role {
            ThreadRole::Control => (libc::SCHED_FIFO, CONTROL_PRIORITY),
            ThreadRole::Io => (libc::SCHED_FIFO, IO_PRIORITY),
            ThreadRole::Worker => (libc::SCHED_OTHER, 0),
        };
        // SAFETY: sched_param is a plain struct; pid 0 is the calling thread.
        let rc = unsafe {
            let param = libc::sched_param {
                sched_priority: priority,
            };
            libc::sched_setscheduler(0, policy, &param)
        };
        if rc != 0 {
            status.warnings.push(match role {
                ThreadRole::Control | ThreadRole::Io => format!(
                    "SCHED_FIFO {priority} not granted ({}); the {} runs at normal priority (grant CAP_SYS_NICE or rtprio in limits.conf)",
                    std::io::Error::last_os_error(),
                    if role == ThreadRole::Control { "control loop" } else { "controller link" }
                ),
                ThreadRole::Worker => format!(
                    "cannot make a worker thread SCHED_OTHER ({})",
                    std::io::Error::last_os_error()
                ),
            });
        }
        let locked = role != ThreadRole::Control || lock_memory();
        if !locked {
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
    if role == ThreadRole::Control && plan.control.is_none() {
        status
            .warnings
            .push("only one core available: the control thread shares it with inference".into());
    }
    match pin_current_thread(&plan.cores_for(role)) {
        Ok(()) if role == ThreadRole::Control => status.control_core = plan.control,
        Ok(()) => {}
        Err(e) => status.warnings.push(e),
    }
    status
}

/// Spawns a named thread that takes `role` under `plan` before running `f`.
pub fn spawn<T: Send + 'static>(
    name: &str,
    role: ThreadRole,
    plan: &CorePlan,
    f: impl FnOnce() -> T + Send + 'static,
) -> std::io::Result<std::thread::JoinHandle<T>> {
    let plan = plan.clone();
    std::thread::Builder::new()
        .name(name.to_string())
        .spawn(move || {
            let status = apply(role, &plan);
            for w in &status.warnings {
                tracing::debug!("{w}");
            }
            f()
        })
}

/// One thread of the process as the kernel schedules it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ThreadInfo {
    /// Thread name (`comm`, at most 15 bytes).
    pub name: String,
    /// Scheduling policy is SCHED_FIFO or SCHED_RR.
    pub realtime: bool,
    /// Cores it may run on.
    pub cores: Vec<usize>,
}

/// `MCL_ONFAULT` (Linux ≥ 4.4; the generic value, used by x86-64 and aarch64): lock pages
/// as they are first touched instead of populating every mapping.
#[cfg(target_os = "linux")]
const MCL_ONFAULT: libc::c_int = 4;

/// Locks the process's memory for the control loop: what is resident now and what is touched
/// later. On fault: a GPU driver maps large ranges (on a Jetson's unified memory, gigabytes)
/// that are never touched; populating and locking them all would take memory from everything
/// else. Falls back to a plain lock on kernels without `MCL_ONFAULT`.
#[cfg(target_os = "linux")]
fn lock_memory() -> bool {
    // SAFETY: mlockall takes flags only.
    unsafe {
        libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE | MCL_ONFAULT) == 0
            || libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) == 0
    }
}

/// Memory locked and resident (KiB): resident pages of locked mappings (`Locked`) and all
/// resident pages (`Rss`), from `/proc/self/smaps_rollup`. (`VmLck` of `/proc/self/status`
/// counts whole locked mappings, touched or not, which with `MCL_ONFAULT` says nothing.)
pub fn memory_status() -> Option<(u64, u64)> {
    let text = std::fs::read_to_string("/proc/self/smaps_rollup").ok()?;
    parse_memory_status(&text)
}

fn parse_memory_status(text: &str) -> Option<(u64, u64)> {
    let field = |name: &str| {
        text.lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
    };
    Some((field("Locked:")?, field("Rss:")?))
}

/// Every thread of this process with its class and mask (Linux; empty elsewhere).
pub fn census() -> Vec<ThreadInfo> {
    let mut out = Vec::new();
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return out;
    };
    for task in tasks.flatten() {
        let dir = task.path();
        let (Ok(status), Ok(stat)) = (
            std::fs::read_to_string(dir.join("status")),
            std::fs::read_to_string(dir.join("stat")),
        ) else {
            continue; // the thread ended meanwhile
        };
        let field = |k: &str| {
            status
                .lines()
                .find_map(|l| l.strip_prefix(k))
                .map(|v| v.trim().to_string())
                .unwrap_or_default()
        };
        out.push(ThreadInfo {
            name: field("Name:"),
            realtime: matches!(stat_policy(&stat), Some(1 | 2)),
            cores: parse_core_list(&field("Cpus_allowed_list:")),
        });
    }
    out
}

/// Field 41 (`policy`) of `/proc/.../stat`, counted after the parenthesised name (which may
/// itself hold spaces and parentheses).
fn stat_policy(stat: &str) -> Option<u32> {
    let rest = &stat[stat.rfind(')')? + 1..];
    // After ')' the first field is number 3 (state); policy is number 41.
    rest.split_whitespace()
        .nth(41 - 3)
        .and_then(|v| v.parse().ok())
}

/// `0-2,5` → `[0, 1, 2, 5]`.
pub fn parse_core_list(list: &str) -> Vec<usize> {
    let mut out = Vec::new();
    for part in list.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        match part.split_once('-') {
            Some((a, b)) => {
                if let (Ok(a), Ok(b)) = (a.parse::<usize>(), b.parse::<usize>()) {
                    out.extend(a..=b);
                }
            }
            None => out.extend(part.parse::<usize>().ok()),
        }
    }
    out
}

#[cfg(test)]
mod tests {

    #[test]
    fn locked_and_resident_memory_are_read_from_smaps_rollup() {
        let rollup = "55e0-7ffd ---p 00000000 00:00 0  [rollup]\nRss:              204800 kB\nPss:     1 kB\nLocked:            12288 kB\n";
        assert_eq!(parse_memory_status(rollup), Some((12288, 204800)));
        assert_eq!(parse_memory_status("Rss: 1 kB\n"), None);
        #[cfg(target_os = "linux")]
        assert!(memory_status().is_some_and(|(_, rss)| rss > 0));
    }

    use super::*;

    #[test]
    fn the_last_core_is_for_control_and_one_core_is_shared() {
        let p = CorePlan::split(&[0, 1, 2, 3]);
        assert_eq!((p.control, p.others.clone()), (Some(3), vec![0, 1, 2]));
        assert_eq!(p.cores_for(ThreadRole::Control), vec![3]);
        assert_eq!(p.cores_for(ThreadRole::Worker), vec![0, 1, 2]);
        let one = CorePlan::split(&[5]);
        assert_eq!((one.control, one.others.clone()), (None, vec![5]));
        assert_eq!(one.cores_for(ThreadRole::Control), vec![5]);
    }

    #[test]
    fn ort_affinity_is_one_based_and_round_robin() {
        let p = CorePlan::split(&[0, 1, 2]);
        assert_eq!(p.ort_affinity(3), "1;2;1");
        assert_eq!(p.ort_affinity(0), "");
    }

    #[test]
    fn core_lists_and_stat_policy_parse() {
        assert_eq!(parse_core_list("0-2,5"), vec![0, 1, 2, 5]);
        assert_eq!(parse_core_list("3"), vec![3]);
        let me = std::fs::read_to_string("/proc/thread-self/stat").unwrap();
        assert_eq!(stat_policy(&me), Some(0), "a test thread is SCHED_OTHER");
        // A name with a space and a parenthesis does not shift the fields.
        let fake = format!(
            "12 (a b) c) {}",
            (3..=45)
                .map(|i| i.to_string())
                .collect::<Vec<_>>()
                .join(" ")
        );
        assert_eq!(stat_policy(&fake), Some(41));
    }

    #[test]
    fn a_spawned_worker_gets_its_mask_whatever_its_parent_has() {
        let plan = CorePlan::of_process().clone();
        let got = spawn("mowam-t-worker", ThreadRole::Worker, &plan, || {
            let me = std::fs::read_to_string("/proc/thread-self/status").unwrap();
            let list = me
                .lines()
                .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
                .unwrap()
                .trim()
                .to_string();
            parse_core_list(&list)
        })
        .unwrap()
        .join()
        .unwrap();
        assert_eq!(got, plan.others);
    }
}
