//! xnavd's configuration parser: TOML into the typed config, path resolution, and the
//! validation `xnavd --check-config` and the start-up run. A config that validates must
//! give the supervisor finite, ordered limits.
//!
//! Input: the config file's text (non-UTF-8 input is what `read_to_string` refuses, so it
//! is skipped). Relative paths resolve against `deploy/`, as for the shipped configs.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use xnavd::config::Config;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let base = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy"));
    let cfg = match Config::from_toml(text, base) {
        Ok(c) => c,
        Err(e) => {
            assert!(!e.to_string().is_empty());
            return;
        }
    };
    let _ = cfg.summary();
    if cfg.validate().is_err() {
        return;
    }
    let s = cfg.safety_config();
    let l = s.limits;
    for (name, v) in [
        ("max_v_xy", l.max_v_xy),
        ("max_climb", l.max_climb),
        ("max_descent", l.max_descent),
        ("max_yaw_rate", l.max_yaw_rate),
    ] {
        assert!(v.is_finite() && v >= 0.0, "validated limit {name} = {v}");
    }
    if let Some(h) = l.min_height_m {
        assert!(h.is_finite() && h > 0.0);
    }
    assert!(s.depth_stale_us > 0 && s.telemetry_stale_us > 0);
    if let Some(g) = s.geofence {
        assert!(g.radius_m.is_finite() && g.min_rel_alt_m < g.max_rel_alt_m);
    }
    if let Some(c) = s.clearance {
        assert!(c.margin_m.is_finite() && c.margin_m >= 0.0);
        assert!(c.decel_m_s2.is_finite() && c.decel_m_s2 > 0.0);
        assert!(c.latency_s.is_finite() && c.latency_s > 0.0);
        let g = c.guard_m(l.max_v_xy);
        assert!(g.is_finite() && g >= c.margin_m, "guard {g} at max_v_xy");
    }
});
