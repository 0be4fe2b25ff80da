//! When the control loop ticks: on absolute deadlines ([`Ticker`]), or when a new depth
//! frame arrives with a deadline as the fallback ([`FrameTicker`], the default).
//!
//! Deadlines are `start + k * period`: sleeping `period` after each tick would drift by the
//! tick's own duration. A late tick is never caught up by running several ticks back to
//! back (that would send a burst of setpoints computed on the same inputs): the missed
//! deadlines are counted as overruns and the ticker moves on to the next deadline in the
//! future.

use crate::ports::Clock;

/// What [`Ticker::wait`] tells the loop about the tick it releases.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TickInfo {
    /// Ticks released so far, this one included minus one (0 for the first).
    pub index: u64,
    /// The deadline this tick was scheduled for (µs).
    pub deadline_us: u64,
    /// When the ticker released it (µs, >= `deadline_us`).
    pub now_us: u64,
    /// Deadlines skipped just before this tick because the previous one ran too long.
    pub missed: u64,
}

impl TickInfo {
    /// How late the tick was released after its deadline (µs): scheduler jitter, or the
    /// previous tick running long.
    pub fn late_us(&self) -> u64 {
        self.now_us - self.deadline_us
    }
}

/// Absolute-deadline ticker; the clock is passed in, so a mock clock drives it in tests.
#[derive(Clone, Debug)]
pub struct Ticker {
    period_us: u64,
    next_us: u64,
    index: u64,
    overruns: u64,
}

impl Ticker {
    /// A ticker whose first deadline is `start_us`, then every `period_us` (>= 1).
    pub fn new(start_us: u64, period_us: u64) -> Self {
        Self {
            period_us: period_us.max(1),
            next_us: start_us,
            index: 0,
            overruns: 0,
        }
    }

    /// A ticker at `rate_hz`, first deadline `start_us`.
    pub fn with_rate(start_us: u64, rate_hz: f64) -> Self {
        Self::new(start_us, (1e6 / rate_hz).round() as u64)
    }

    /// The period (µs).
    pub fn period_us(&self) -> u64 {
        self.period_us
    }

    /// Deadlines missed since start (each skipped deadline counts once).
    pub fn overruns(&self) -> u64 {
        self.overruns
    }

    /// Sleep until the next deadline and release the tick. If that deadline has already
    /// passed by a whole period or more, the deadlines in between are skipped and counted.
    pub fn wait(&mut self, clock: &dyn Clock) -> TickInfo {
        let mut now = clock.now_us();
        let mut missed = 0;
        if now >= self.next_us + self.period_us {
            // Late by at least one whole period: skip to the most recent deadline.
            let behind = (now - self.next_us) / self.period_us;
            missed = behind;
            self.next_us += behind * self.period_us;
            self.overruns += behind;
        }
        if now < self.next_us {
            clock.sleep_until(self.next_us);
            now = clock.now_us().max(self.next_us);
        }
        let info = TickInfo {
            index: self.index,
            deadline_us: self.next_us,
            now_us: now,
            missed,
        };
        self.index += 1;
        self.next_us += self.period_us;
        info
    }
}

/// Why a [`FrameTicker`] tick runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TickCause {
    /// A new depth frame is there: the tick runs at once (rate permitting), so the frame's
    /// setpoint leaves without waiting for a deadline.
    Frame,
    /// No new frame for a fallback period: the tick keeps the safety checks running and the
    /// setpoint stream alive while the camera is slow or gone.
    Deadline,
}

/// Frame-driven tick schedule: a tick runs when a new frame arrives, at most `rate_hz` on
/// average (a token bucket of two ticks, so frame jitter does not delay a tick when the
/// camera runs slower than the rate), and at the latest `1 / fallback_hz` after the
/// previous tick. Pure arithmetic on the times passed in: the loop does the waiting.
///
/// The rate is a cap: with a camera as fast as the rate, an early frame waits for its
/// token. Set `control.rate_hz` above the camera's frame rate.
#[derive(Clone, Debug)]
pub struct FrameTicker {
    period_us: u64,
    fallback_us: u64,
    /// Rate tokens in µs of tick time (one tick costs `period_us`), at `credit_at_us`.
    credit_us: u64,
    credit_at_us: u64,
    last_tick_us: u64,
    index: u64,
    deadline_ticks: u64,
}

impl FrameTicker {
    /// A schedule starting at `start_us` (one tick may run at once).
    pub fn new(start_us: u64, rate_hz: f64, fallback_hz: f64) -> Self {
        let period_us = ((1e6 / rate_hz).round() as u64).max(1);
        Self {
            period_us,
            fallback_us: ((1e6 / fallback_hz).round() as u64).max(period_us),
            credit_us: period_us,
            credit_at_us: start_us,
            last_tick_us: start_us,
            index: 0,
            deadline_ticks: 0,
        }
    }

    fn credit(&self, now_us: u64) -> u64 {
        let earned = now_us.saturating_sub(self.credit_at_us);
        (self.credit_us + earned).min(2 * self.period_us)
    }

    /// The earliest time a frame tick may run (`now_us` if a token is there).
    pub fn frame_ok_at(&self, now_us: u64) -> u64 {
        now_us + self.period_us.saturating_sub(self.credit(now_us))
    }

    /// When a tick runs even without a new frame.
    pub fn fallback_at(&self) -> u64 {
        self.last_tick_us + self.fallback_us
    }

    /// Ticks run because no frame came in time.
    pub fn deadline_ticks(&self) -> u64 {
        self.deadline_ticks
    }

    /// Account for a tick released at `now_us` and describe it. A frame tick's deadline is
    /// when its token was there, a fallback tick's the fallback time.
    pub fn release(&mut self, now_us: u64, cause: TickCause) -> TickInfo {
        let deadline_us = match cause {
            TickCause::Frame => self.frame_ok_at(now_us).min(now_us),
            TickCause::Deadline => {
                self.deadline_ticks += 1;
                self.fallback_at().min(now_us)
            }
        };
        let credit = self.credit(now_us);
        self.credit_us = credit.saturating_sub(self.period_us);
        self.credit_at_us = now_us;
        self.last_tick_us = now_us;
        let info = TickInfo {
            index: self.index,
            deadline_us,
            now_us,
            missed: 0,
        };
        self.index += 1;
        info
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ports::MockClock;

    #[test]
    fn frame_ticker_runs_frames_at_once_and_falls_back_when_they_stop() {
        // 60 Hz cap, 20 Hz fallback, a 30 Hz camera.
        let mut t = FrameTicker::new(0, 60.0, 20.0);
        let p = 16_667;
        for k in 0..100u64 {
            let f = k * 33_333;
            assert_eq!(t.frame_ok_at(f), f, "frame {k} delayed");
            assert!(t.fallback_at() > f);
            let i = t.release(f, TickCause::Frame);
            assert_eq!((i.index, i.late_us()), (k, 0));
        }
        // Frames stop: ticks every 50 ms.
        let last = 99 * 33_333;
        assert_eq!(t.fallback_at(), last + 50_000);
        let i = t.release(last + 50_000, TickCause::Deadline);
        assert_eq!(i.deadline_us, last + 50_000);
        assert_eq!(t.fallback_at(), last + 100_000);
        assert_eq!(t.deadline_ticks(), 1);
        // A frame right after it still has a saved token; the next one waits for its own,
        // at most one period.
        let now = last + 50_100;
        assert_eq!(t.frame_ok_at(now), now);
        t.release(now, TickCause::Frame);
        let at = t.frame_ok_at(now + 100);
        assert!(at > now + p - 300 && at <= now + p, "{}", at - now);
    }

    #[test]
    fn frame_ticker_caps_a_fast_camera_at_the_rate() {
        // A camera with a new frame always waiting, against a 60 Hz cap: the loop sleeps to
        // each token and ticks; over 10 s, 600 ticks plus the one it starts with.
        let mut t = FrameTicker::new(0, 60.0, 20.0);
        let mut ticks = 0;
        let mut now = 0u64;
        loop {
            now = t.frame_ok_at(now);
            if now >= 10_000_000 {
                break;
            }
            t.release(now, TickCause::Frame);
            ticks += 1;
            now += 100;
        }
        assert!((600..=601).contains(&ticks), "{ticks} ticks");
    }

    #[test]
    fn deadlines_are_absolute_and_do_not_drift_with_work_time() {
        let clock = MockClock::at(0);
        let mut t = Ticker::new(1_000, 1_000);
        for k in 0..100u64 {
            let info = t.wait(&clock);
            assert_eq!(info.deadline_us, 1_000 + k * 1_000);
            assert_eq!(info.now_us, info.deadline_us);
            assert_eq!(info.missed, 0);
            clock.advance(700); // work shorter than the period
        }
        assert_eq!(t.overruns(), 0);
    }

    #[test]
    fn a_long_tick_is_counted_not_caught_up() {
        let clock = MockClock::at(0);
        let mut t = Ticker::new(0, 1_000);
        assert_eq!(t.wait(&clock).deadline_us, 0);
        clock.advance(3_500); // stalls through deadlines 1000, 2000 and 3000
        let info = t.wait(&clock);
        // Released at once for the most recent deadline, two skipped, no burst.
        assert_eq!(info.deadline_us, 3_000);
        assert_eq!(info.now_us, 3_500);
        assert_eq!(info.missed, 2);
        let next = t.wait(&clock);
        assert_eq!(next.deadline_us, 4_000);
        assert_eq!(next.now_us, 4_000);
        assert_eq!(next.missed, 0);
        assert_eq!(t.overruns(), 2);
    }

    #[test]
    fn slightly_late_tick_runs_without_skipping() {
        let clock = MockClock::at(0);
        let mut t = Ticker::new(0, 1_000);
        t.wait(&clock);
        clock.advance(1_400);
        let info = t.wait(&clock);
        assert_eq!(
            (info.deadline_us, info.now_us, info.missed),
            (1_000, 1_400, 0)
        );
        assert_eq!(info.late_us(), 400);
        assert_eq!(t.wait(&clock).deadline_us, 2_000);
    }

    #[test]
    fn rate_sets_the_period() {
        assert_eq!(Ticker::with_rate(0, 60.0).period_us(), 16_667);
        assert_eq!(Ticker::new(0, 0).period_us(), 1);
    }
}
