//! Real-time set-up of the daemon's threads: CPU pinning, SCHED_FIFO
//! priorities, locked memory.
//!
//! Everything here degrades gracefully: where the kernel refuses (not root,
//! no RT scheduling, a container), the thread keeps running with the default
//! policy and a warning is printed once per kind of refusal.

use nix::sched::{sched_setaffinity, CpuSet};
use nix::sys::mman::{mlockall, MlockAllFlags};
use nix::unistd::Pid;
use std::sync::atomic::{AtomicBool, Ordering};

/// Scheduling wishes for one thread.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ThreadRt {
    /// Core to pin the thread to (None: any core).
    pub core: Option<usize>,
    /// SCHED_FIFO priority 1–99 (None: keep the default time-sharing policy).
    pub fifo_priority: Option<u8>,
}

/// What [`apply_to_current_thread`] achieved.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RtOutcome {
    /// The thread is pinned as asked.
    pub pinned: bool,
    /// The thread runs under SCHED_FIFO as asked.
    pub fifo: bool,
}

static WARNED_AFFINITY: AtomicBool = AtomicBool::new(false);
static WARNED_FIFO: AtomicBool = AtomicBool::new(false);
static WARNED_MLOCK: AtomicBool = AtomicBool::new(false);

fn warn_once(flag: &AtomicBool, message: &str) {
    if !flag.swap(true, Ordering::Relaxed) {
        log::warn!("{message}; continuing without it");
    }
}

/// Pins the calling thread and sets its SCHED_FIFO priority as far as permitted.
pub fn apply_to_current_thread(name: &str, rt: &ThreadRt) -> RtOutcome {
    let mut outcome = RtOutcome::default();
    if let Some(core) = rt.core {
        match pin_current_thread(core) {
            Ok(()) => outcome.pinned = true,
            Err(e) => warn_once(
                &WARNED_AFFINITY,
                &format!("cannot pin thread '{name}' to core {core}: {e}"),
            ),
        }
    }
    if let Some(priority) = rt.fifo_priority {
        match set_fifo_priority(priority) {
            Ok(()) => outcome.fifo = true,
            Err(e) => warn_once(
                &WARNED_FIFO,
                &format!("cannot give thread '{name}' SCHED_FIFO priority {priority}: {e}"),
            ),
        }
    }
    outcome
}

fn pin_current_thread(core: usize) -> nix::Result<()> {
    let mut set = CpuSet::new();
    set.set(core)?;
    // Pid 0 is the calling thread.
    sched_setaffinity(Pid::from_raw(0), &set)
}

fn set_fifo_priority(priority: u8) -> nix::Result<()> {
    if !(1..=99).contains(&priority) {
        return Err(nix::errno::Errno::EINVAL);
    }
    let param = nix::libc::sched_param {
        sched_priority: priority as i32,
    };
    // SAFETY: `param` is a valid sched_param for the duration of the call and
    // pid 0 designates the calling thread; the call has no other effects.
    let rc = unsafe { nix::libc::sched_setscheduler(0, nix::libc::SCHED_FIFO, &param) };
    if rc == 0 {
        Ok(())
    } else {
        Err(nix::errno::Errno::last())
    }
}

/// The calling thread's scheduling policy is SCHED_FIFO.
pub fn current_thread_is_fifo() -> bool {
    // SAFETY: sched_getscheduler only reads the calling thread's policy.
    unsafe { nix::libc::sched_getscheduler(0) == nix::libc::SCHED_FIFO }
}

/// Locks current and future pages in RAM; warns once and returns false when
/// refused. Without CAP_IPC_LOCK and with a finite RLIMIT_MEMLOCK it does not
/// try: MCL_FUTURE would make later allocations beyond the limit fail.
pub fn lock_memory() -> bool {
    if !may_lock_everything() {
        warn_once(
            &WARNED_MLOCK,
            "not locking memory: no CAP_IPC_LOCK and RLIMIT_MEMLOCK is limited",
        );
        return false;
    }
    match mlockall(MlockAllFlags::MCL_CURRENT | MlockAllFlags::MCL_FUTURE) {
        Ok(()) => true,
        Err(e) => {
            warn_once(
                &WARNED_MLOCK,
                &format!("cannot lock memory (mlockall): {e}"),
            );
            false
        }
    }
}

/// Spawns a named thread that applies `rt` to itself before running `body`.
pub fn spawn<T: Send + 'static>(
    name: &str,
    rt: ThreadRt,
    body: impl FnOnce() -> T + Send + 'static,
) -> std::io::Result<std::thread::JoinHandle<T>> {
    let thread_name = name.to_string();
    std::thread::Builder::new()
        .name(name.to_string())
        .spawn(move || {
            apply_to_current_thread(&thread_name, &rt);
            body()
        })
}

/// CAP_IPC_LOCK is effective or the locked-memory limit is infinite.
fn may_lock_everything() -> bool {
    has_capability(CAP_IPC_LOCK) || memlock_unlimited()
}

/// Bit of CAP_IPC_LOCK in the capability sets.
const CAP_IPC_LOCK: u32 = 14;

/// Reads the effective capability set from /proc/self/status.
fn has_capability(bit: u32) -> bool {
    let Ok(status) = std::fs::read_to_string("/proc/self/status") else {
        return false;
    };
    status
        .lines()
        .find_map(|line| line.strip_prefix("CapEff:"))
        .and_then(|hex| u64::from_str_radix(hex.trim(), 16).ok())
        .is_some_and(|caps| caps & (1 << bit) != 0)
}

fn memlock_unlimited() -> bool {
    let mut limit = nix::libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit only writes the limit into `limit`.
    let rc = unsafe { nix::libc::getrlimit(nix::libc::RLIMIT_MEMLOCK, &mut limit) };
    rc == 0 && limit.rlim_cur == nix::libc::RLIM_INFINITY
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pinning_to_core_zero_takes_effect_or_reports_failure() {
        let handle = spawn(
            "pin-test",
            ThreadRt {
                core: Some(0),
                fifo_priority: None,
            },
            || {
                let outcome = apply_to_current_thread(
                    "pin-test",
                    &ThreadRt {
                        core: Some(0),
                        fifo_priority: None,
                    },
                );
                let set = nix::sched::sched_getaffinity(Pid::from_raw(0)).ok();
                (outcome, set)
            },
        )
        .unwrap();
        let (outcome, set) = handle.join().unwrap();
        let set = set.unwrap();
        let only_core_zero =
            set.is_set(0).unwrap() && (1..CpuSet::count()).all(|c| !set.is_set(c).unwrap_or(false));
        assert_eq!(outcome.pinned, only_core_zero);
    }

    #[test]
    fn fifo_priority_is_reported_truthfully() {
        let handle = spawn(
            "fifo-test",
            ThreadRt {
                core: None,
                fifo_priority: Some(10),
            },
            || {
                let outcome = apply_to_current_thread(
                    "fifo-test",
                    &ThreadRt {
                        core: None,
                        fifo_priority: Some(10),
                    },
                );
                (outcome.fifo, current_thread_is_fifo())
            },
        )
        .unwrap();
        let (claimed, actual) = handle.join().unwrap();
        assert_eq!(claimed, actual);
    }

    #[test]
    fn out_of_range_priority_is_refused() {
        assert_eq!(set_fifo_priority(0), Err(nix::errno::Errno::EINVAL));
        assert_eq!(set_fifo_priority(100), Err(nix::errno::Errno::EINVAL));
    }
}
