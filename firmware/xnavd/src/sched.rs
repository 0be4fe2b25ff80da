//! Real-time scheduling of the control-loop thread (`control.realtime_priority`): under
//! SCHED_FIFO a tick is not delayed by anything of lower priority on the companion (a
//! desktop, a logger, a compiler). Off by default, and the shipped unit forbids it
//! (`RestrictRealtime=yes`, `~@resources`); `deploy/xnavd-realtime.conf` allows it.

/// Put the calling thread under SCHED_FIFO at `priority` (1-99); 0 leaves it as it is and
/// returns `Ok(false)`. A refusal (the unit, or no RLIMIT_RTPRIO) comes back as the
/// message to log: the loop then runs at normal priority, which is how it runs by default.
pub fn set_thread_fifo(priority: u8) -> Result<bool, String> {
    if priority == 0 {
        return Ok(false);
    }
    let param = libc::sched_param {
        sched_priority: i32::from(priority),
    };
    // SAFETY: `param` is a valid sched_param for the duration of the call; pid 0 is the
    // calling thread (Linux schedules threads as tasks), so no other thread is touched.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if rc == 0 {
        return Ok(true);
    }
    let e = std::io::Error::last_os_error();
    Err(format!(
        "control.realtime_priority {priority}: SCHED_FIFO refused ({e}); under systemd install \
         deploy/xnavd-realtime.conf as /etc/systemd/system/xnavd.service.d/realtime.conf \
         (RestrictRealtime=no, LimitRTPRIO), elsewhere raise RLIMIT_RTPRIO; the control loop \
         runs at normal priority"
    ))
}

/// The kernel's CPU wake-up latency request (PM QoS): the value written is held while the
/// file stays open, and released when it closes (the process ends).
pub const PM_QOS_CPU_LATENCY: &str = "/dev/cpu_dma_latency";

/// The daemon's hold on the CPUs' idle states (`control.cpu_wake_latency_us`): while it
/// lives, no CPU enters an idle state it takes longer than the value to wake from. Why: a
/// frame passes several threads on its way to the link, and each hand-over to a core that
/// sleeps deeply (a Jetson's power-gated cores; a VM's halted vCPU) costs the wake-up.
#[derive(Debug)]
pub struct CpuWakeLatency {
    _file: std::fs::File,
    /// What was requested (µs).
    pub us: u32,
}

/// Request that no CPU sleeps deeper than `us` to wake from, for as long as the returned
/// hold lives. `path` is [`PM_QOS_CPU_LATENCY`] (tests pass a file of their own). A refusal
/// comes back as the message to log: the CPUs then idle as the kernel chooses, which is how
/// they idle by default.
pub fn hold_cpu_wake_latency(path: &std::path::Path, us: u32) -> Result<CpuWakeLatency, String> {
    use std::io::Write as _;
    let refused = |e: std::io::Error| {
        format!(
            "control.cpu_wake_latency_us {us}: {} refused ({e}); under systemd install \
             deploy/xnavd-realtime.conf as /etc/systemd/system/xnavd.service.d/realtime.conf \
             (DeviceAllow) with the udev rule of deploy/99-xnav.rules (group write), \
             elsewhere run as a user who may write it; the CPUs idle as the kernel chooses",
            path.display()
        )
    };
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .open(path)
        .map_err(refused)?;
    // The binary form the kernel reads: one native-endian s32 (µs).
    let v = i32::try_from(us).unwrap_or(i32::MAX);
    file.write_all(&v.to_ne_bytes()).map_err(refused)?;
    Ok(CpuWakeLatency { _file: file, us })
}

/// How far below the process's own priority a helper thread runs (nice steps): the
/// exact-Shapley lane works only in time the loop leaves over, the recorder a little
/// behind the loop. Why: on a companion with few cores a helper that holds a core when a
/// frame arrives delays the tick by up to a scheduler slice (milliseconds); a lower
/// priority lets the waking loop take the core at once.
pub mod helper_nice {
    /// The exact head Shapley lane (10 Hz is all it needs; it yields to everything).
    pub const EXACT_LANE: i32 = 19;
    /// The flight recorder (it must keep up with the loop, which a short queue covers).
    pub const RECORDER: i32 = 5;
}

/// Lower the calling thread's priority by `delta` nice steps (clamped to 19). Lowering is
/// allowed to every process; a refusal (a seccomp filter without `setpriority`) comes back
/// as the message to log, and the thread then runs at the process's priority.
pub fn lower_thread_priority(delta: i32) -> Result<i32, String> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: gettid has no arguments and cannot fail.
        let tid = unsafe { libc::gettid() } as libc::id_t;
        // SAFETY: plain syscalls on the calling thread's own id. getpriority returns the
        // nice value (-20..19), so -1 is a valid answer: errno tells an error apart.
        let now = unsafe {
            *libc::__errno_location() = 0;
            libc::getpriority(libc::PRIO_PROCESS, tid)
        };
        // SAFETY: reading errno right after the call on the same thread.
        if now == -1 && unsafe { *libc::__errno_location() } != 0 {
            return Err(format!(
                "helper thread priority: getpriority failed ({})",
                std::io::Error::last_os_error()
            ));
        }
        let want = (now + delta.max(0)).min(19);
        // SAFETY: as above; only the calling thread is changed.
        if unsafe { libc::setpriority(libc::PRIO_PROCESS, tid, want) } != 0 {
            return Err(format!(
                "helper thread priority: setpriority({want}) refused ({}); it runs at the \
                 control loop's priority (the unit's system-call filter must allow setpriority)",
                std::io::Error::last_os_error()
            ));
        }
        Ok(want)
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = delta;
        Ok(0)
    }
}

/// The calling thread's nice value (what the tests check).
#[cfg(all(test, target_os = "linux"))]
fn thread_nice() -> i32 {
    // SAFETY: plain syscalls on the calling thread's own id.
    unsafe { libc::getpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t) }
}

/// The calling thread's scheduling policy is SCHED_FIFO.
pub fn thread_is_fifo() -> bool {
    // SAFETY: no arguments besides the calling thread's id (0); only reads.
    unsafe { libc::sched_getscheduler(0) == libc::SCHED_FIFO }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn off_is_untouched_and_on_is_fifo_or_a_refusal_that_says_what_allows_it() {
        std::thread::spawn(|| {
            assert_eq!(set_thread_fifo(0), Ok(false));
            assert!(!thread_is_fifo(), "priority 0 changes nothing");
            match set_thread_fifo(10) {
                Ok(true) => assert!(thread_is_fifo(), "granted, so the thread is SCHED_FIFO"),
                Ok(false) => panic!("a non-zero priority is never a no-op"),
                Err(msg) => {
                    assert!(!thread_is_fifo());
                    assert!(msg.contains("xnavd-realtime.conf"), "{msg}");
                    assert!(msg.contains("RLIMIT_RTPRIO"), "{msg}");
                }
            }
        })
        .join()
        .unwrap();
    }

    #[test]
    fn a_wake_latency_hold_writes_the_kernels_binary_value_and_a_refusal_says_what_allows_it() {
        let dir = std::env::temp_dir().join(format!("xnavd-pmqos-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("cpu_dma_latency");
        std::fs::write(&f, b"").unwrap();
        let hold = hold_cpu_wake_latency(&f, 50).expect("a writable file");
        assert_eq!(hold.us, 50);
        assert_eq!(std::fs::read(&f).unwrap(), 50i32.to_ne_bytes());
        drop(hold);
        let msg = hold_cpu_wake_latency(&dir.join("absent"), 0).unwrap_err();
        assert!(msg.contains("xnavd-realtime.conf"), "{msg}");
        assert!(msg.contains("99-xnav.rules"), "{msg}");
        assert!(msg.contains("cpu_wake_latency_us 0"), "{msg}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_helper_thread_runs_below_the_thread_that_started_it_and_others_keep_theirs() {
        let base = thread_nice();
        std::thread::spawn(move || {
            let got = lower_thread_priority(helper_nice::RECORDER).expect("lowering is allowed");
            assert_eq!(got, (base + helper_nice::RECORDER).min(19));
            assert_eq!(thread_nice(), got);
            assert!(thread_nice() > base || base == 19);
            let got = lower_thread_priority(helper_nice::EXACT_LANE).unwrap();
            assert_eq!(got, 19, "clamped to the lowest priority");
        })
        .join()
        .unwrap();
        assert_eq!(thread_nice(), base, "only the helper thread was changed");
    }
}
