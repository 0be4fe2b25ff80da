//! Simulated time against wall time.
//!
//! The harness has two ways to run: lockstep (simulation advances exactly one control
//! period per tick, as fast as the CPU allows; deterministic, for training and
//! evaluation) and real time (for HIL against the real daemon). Both drive the same
//! [`crate::sim::Sim::advance`]; only the clock differs. This module has the trait and the
//! lockstep clock; the real-time clock lives with the flight-controller emulator.

/// Decides when the simulation may reach a given sim time.
pub trait SimClock {
    /// The sim time this clock has released so far (µs).
    fn now_us(&self) -> u64;
    /// Block until sim time `t_us` may be simulated: lockstep returns at once, a
    /// real-time clock sleeps until the wall clock reaches it.
    fn wait_until_us(&mut self, t_us: u64);
}

/// Lockstep: time jumps to wherever it is asked to; nothing ever sleeps.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LockstepClock {
    now_us: u64,
}

impl LockstepClock {
    /// A clock at t = 0.
    pub fn new() -> Self {
        Self::default()
    }
}

impl SimClock for LockstepClock {
    fn now_us(&self) -> u64 {
        self.now_us
    }
    fn wait_until_us(&mut self, t_us: u64) {
        self.now_us = self.now_us.max(t_us);
    }
}

/// The control period of `rate_hz` in whole microseconds (refuses rates outside 0.1..10 kHz).
pub fn period_us(rate_hz: f32) -> Result<u64, String> {
    if !(rate_hz.is_finite() && (0.1..=10_000.0).contains(&rate_hz)) {
        return Err(format!("rate must be 0.1..10000 Hz, got {rate_hz}"));
    }
    Ok((1e6 / rate_hz as f64).round() as u64)
}

/// Fixed-rate ticks on absolute deadlines: tick k is due at `k * period`, so rounding
/// never accumulates into drift.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ticker {
    rate_hz: f64,
    tick: u64,
}

impl Ticker {
    /// A ticker at `rate_hz` (0.1..10 kHz).
    pub fn new(rate_hz: f32) -> Result<Ticker, String> {
        period_us(rate_hz)?;
        Ok(Ticker {
            rate_hz: rate_hz as f64,
            tick: 0,
        })
    }

    /// Deadline of the next tick (µs since start) and advance to it.
    pub fn next_deadline_us(&mut self) -> u64 {
        self.tick += 1;
        (self.tick as f64 * 1e6 / self.rate_hz).round() as u64
    }

    /// Ticks handed out so far.
    pub fn ticks(&self) -> u64 {
        self.tick
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lockstep_never_goes_back() {
        let mut c = LockstepClock::new();
        c.wait_until_us(100);
        c.wait_until_us(50);
        assert_eq!(c.now_us(), 100);
    }

    #[test]
    fn ticker_has_no_drift_at_60hz() {
        let mut t = Ticker::new(60.0).unwrap();
        let mut last = 0;
        for _ in 0..60 * 3600 {
            last = t.next_deadline_us();
        }
        assert_eq!(last, 3_600_000_000);
        assert!(Ticker::new(f32::NAN).is_err());
        assert!(period_us(0.0).is_err());
        assert_eq!(period_us(10.0), Ok(100_000));
    }
}
