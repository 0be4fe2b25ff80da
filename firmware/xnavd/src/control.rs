//! The one thing about the control loop ([`xnav_logic::control`]) that the daemon knows
//! and the logic crate does not: the configuration file it is set up from.

use xnav_logic::control::LoopSettings;

use crate::config::Config;

/// The loop's settings from the daemon configuration.
pub fn loop_settings(cfg: &Config) -> LoopSettings {
    LoopSettings {
        rate_hz: cfg.control.rate_hz,
        frame_driven_fallback_hz: cfg.control.frame_driven.then_some(cfg.control.fallback_hz),
        goal: cfg.goal.clone(),
        input_decimation: if cfg.recorder.enabled {
            cfg.recorder.input_decimation
        } else {
            0
        },
        watchdog_us: cfg.depth.watchdog_ms as u64 * 1000,
        overrun_log_interval_us: (cfg.control.overrun_log_interval_s as f64 * 1e6) as u64,
        safety: cfg.safety_config(),
        blank_frame_min_height_m: cfg.depth.blank_frame_min_height_m,
        max_no_return_fraction: cfg.depth.max_no_return_fraction,
        max_no_return_fraction_centre: cfg.depth.max_no_return_fraction_centre,
        min_range_m: cfg.depth.min_range_m,
        thread_stall_us: cfg.failsafe.thread_stall_ms as u64 * 1000,
    }
}
