//! The daemon's side of the loop's traits ([`xnav_logic::ports`]): the real clock, a mock
//! clock for tests, and the flight link over MAVLink; the depth backends (sim UDP stream,
//! replay, RealSense) live in [`crate::depth`] and implement [`xnav_logic::ports::DepthSource`].

use std::time::Duration;

use xnav_logic::ports::{Clock, FlightLink};

use crate::link::VehicleSnapshot;
use xnav_proto::mav::{OutFrame, Setpoint};

/// The real clock: the process-wide monotonic time base [`crate::link::mono_us`], which
/// the link also stamps telemetry with, so frame ages, telemetry ages and the handshake's
/// timeouts are all measured on one clock.
#[derive(Clone, Copy, Debug, Default)]
pub struct MonotonicClock;

impl Clock for MonotonicClock {
    fn now_us(&self) -> u64 {
        crate::link::mono_us()
    }

    fn sleep_until(&self, deadline_us: u64) {
        // Sleep most of the way, then re-check: thread::sleep may wake early or late, the
        // absolute deadline is what counts.
        loop {
            let now = self.now_us();
            if now >= deadline_us {
                return;
            }
            std::thread::sleep(Duration::from_micros(deadline_us - now));
        }
    }
}

/// The real link: the two handles [`crate::link::spawn`] returns.
pub struct MavLink {
    /// Vehicle state.
    pub rx: crate::link::LinkRx,
    /// Setpoint and frame hand-off.
    pub tx: crate::link::LinkTx,
}

impl FlightLink for MavLink {
    fn snapshot(&self) -> VehicleSnapshot {
        self.rx.snapshot()
    }

    fn send_setpoint(&self, sp: &Setpoint) -> bool {
        self.tx.send_setpoint(sp)
    }

    fn try_send(&self, frame: &OutFrame) -> bool {
        self.tx.try_send(frame)
    }

    fn io_beats(&self) -> Option<u64> {
        Some(self.rx.task_beats())
    }

    fn set_status(&self, status: u8) {
        self.tx.set_system_status(status)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use xnav_logic::ports::{FrameBuf, MockClock};

    #[test]
    fn mock_clock_sleep_jumps_and_never_goes_back() {
        let c = MockClock::at(100);
        c.sleep_until(50);
        assert_eq!(c.now_us(), 100);
        c.sleep_until(1_000);
        assert_eq!(c.now_us(), 1_000);
        c.set(10);
        assert_eq!(c.now_us(), 1_000);
        c.advance(5);
        assert_eq!(c.now_us(), 1_005);
    }

    #[test]
    fn monotonic_clock_sleeps_to_the_deadline() {
        let c = MonotonicClock;
        let d = c.now_us() + 2_000;
        c.sleep_until(d);
        assert!(c.now_us() >= d);
    }

    #[test]
    fn oversized_dimensions_give_an_empty_frame_not_a_panic() {
        let mut f = FrameBuf::new();
        f.width = 10_000;
        f.height = 10_000;
        assert!(f.as_frame().data.is_empty());
        f.width = 10;
        f.height = 8;
        assert_eq!(f.as_frame().data.len(), 80);
    }
}
