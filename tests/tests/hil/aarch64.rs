//! The aarch64 deploy binary (what ships to the Jetson) flown under `qemu-aarch64`:
//! `scripts/test.sh` exports `XNAV_AARCH64_XNAVD` when it built one.

use std::path::{Path, PathBuf};

use xnav_hil::Flight;

use crate::{assert_holds, models, resumed_at};

/// The binary and qemu, or why the test cannot run (said on stderr, nothing claimed).
fn setup(test: &str) -> Option<(PathBuf, Vec<String>)> {
    let Some(bin) = std::env::var_os("XNAV_AARCH64_XNAVD").map(PathBuf::from) else {
        eprintln!(
            "SKIPPED {test}: XNAV_AARCH64_XNAVD is not set (scripts/test.sh sets it after building the aarch64 deploy binary); the aarch64 binary was NOT flown"
        );
        return None;
    };
    if !bin.is_file() {
        eprintln!(
            "SKIPPED {test}: XNAV_AARCH64_XNAVD={} is not a file; the aarch64 binary was NOT flown",
            bin.display()
        );
        return None;
    }
    let qemu = std::env::var_os("PATH").and_then(|p| {
        std::env::split_paths(&p)
            .map(|d| d.join("qemu-aarch64"))
            .find(|q| q.is_file())
    });
    let Some(qemu) = qemu else {
        eprintln!("SKIPPED {test}: qemu-aarch64 is not on PATH; the aarch64 binary was NOT flown");
        return None;
    };
    // The arm64 C library qemu runs the dynamically linked binary with.
    let sysroot =
        std::env::var("XNAV_AARCH64_SYSROOT").unwrap_or_else(|_| "/usr/aarch64-linux-gnu".into());
    if !Path::new(&sysroot)
        .join("lib/ld-linux-aarch64.so.1")
        .exists()
    {
        eprintln!(
            "SKIPPED {test}: no arm64 libc in {sysroot} (libc6-arm64-cross; or set XNAV_AARCH64_SYSROOT); the aarch64 binary was NOT flown"
        );
        return None;
    }
    Some((bin, vec![qemu.display().to_string(), "-L".into(), sysroot]))
}

#[test]
fn aarch64_xnavd_under_qemu_flies_px4_udp_and_holds_on_a_camera_stall() {
    let Some((bin, qemu)) = setup("aarch64_xnavd_under_qemu") else {
        return;
    };
    let mut fl = Flight::new("aarch64_px4_udp", models::seeker(), 15.0);
    fl.seed = 17;
    fl.duration_s = 30.0;
    fl.xnavd = Some(bin);
    fl.wrapper = qemu;
    fl.startup_timeout_s = 60.0;
    let fl = fl.event(r#"{ at = 4.0, kind = "camera_stall", duration_s = 0.6 }"#);
    let f = fl.fly();
    eprintln!("{}", f.describe());
    f.assert_invariants();
    assert_eq!(f.outcome(), "success", "{}", f.describe());
    let s0 = f.at(4.0);
    assert_holds(
        &f,
        "aarch64 camera stall",
        s0 + 0.25,
        s0 + 0.6,
        &["depth_stale"],
        5,
    );
    assert!(resumed_at(&f, s0 + 0.6).is_some_and(|t| t - s0 - 0.6 < 0.5));
    f.note(&format!(
        "aarch64 under qemu: {}, loop {:?}",
        f.describe(),
        f.loop_stats()
    ));
}
