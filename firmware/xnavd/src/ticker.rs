//! A fixed-rate ticker on absolute deadlines.
//!
//! Deadlines are `start + k * period`: sleeping `period` after each tick would drift by the
//! tick's own duration. A late tick is never caught up by running several ticks back to
//! back (that would send a burst of setpoints computed on the same inputs): the missed
//! deadlines are counted as overruns and the ticker moves on to the next deadline in the
//! future.

use crate::hw::Clock;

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hw::MockClock;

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
