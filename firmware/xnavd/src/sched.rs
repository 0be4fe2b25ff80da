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
}
