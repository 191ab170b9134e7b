//! Background work's OS priority: the threads that do seconds of CPU work beside the
//! control loop (a counterfactual replay, a campaign's predictions) run at a higher nice
//! value, so that the scheduler gives the CPU to the control loop first.
//!
//! Owns: the nice value of the calling thread. Linux keeps a nice value per thread;
//! elsewhere (where it is the whole process's) nothing is changed.

/// Background threads' nice value (the control loop runs at the process's own, 0 usually).
pub const BACKGROUND_NICE: i32 = 10;

/// The calling thread's nice value (Linux: per thread; 0 elsewhere).
pub fn thread_nice() -> i32 {
    #[cfg(target_os = "linux")]
    // SAFETY: plain system calls on the calling thread, with no pointers; errno is
    // cleared first, as getpriority(2) asks (-1 is a valid answer).
    unsafe {
        *libc::__errno_location() = 0;
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        libc::getpriority(libc::PRIO_PROCESS, tid)
    }
    #[cfg(not(target_os = "linux"))]
    0
}

/// Lowers the calling thread's scheduling priority to `nice` at least (a thread already
/// nicer keeps its own). `what` names the thread in the warning when it cannot.
pub fn lower(nice: i32, what: &str) {
    #[cfg(target_os = "linux")]
    {
        if thread_nice() >= nice {
            return;
        }
        // SAFETY: plain system calls on the calling thread, with no pointers.
        let r = unsafe {
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            libc::setpriority(libc::PRIO_PROCESS, tid, nice)
        };
        if r != 0 {
            tracing::warn!(
                error = %std::io::Error::last_os_error(),
                nice,
                "{what} keeps its priority"
            );
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = (nice, what);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[cfg(target_os = "linux")]
    fn a_lowered_thread_is_nicer_and_its_neighbours_are_not() {
        let before = thread_nice();
        let inside = std::thread::spawn(|| {
            lower(BACKGROUND_NICE, "the test's thread");
            thread_nice()
        })
        .join()
        .unwrap();
        assert!(inside >= BACKGROUND_NICE, "{inside}");
        assert_eq!(thread_nice(), before, "only the calling thread");
    }
}
