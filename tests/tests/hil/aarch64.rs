//! The aarch64 deploy binary (what ships to the Jetson) flown under `qemu-aarch64`.
//! Ignored by default: `scripts/test.sh` builds the binary, exports `XNAV_AARCH64_XNAVD` and
//! runs this with `--ignored` when qemu and an arm64 libc are there (it says SKIPPED and why
//! otherwise). Asked for and missing one of those, the test fails saying which.

use std::path::{Path, PathBuf};

use xnav_hil::Flight;

use crate::{assert_holds, models, resumed_at};

/// The binary and the qemu wrapper; a missing one fails the test with what to set.
fn setup() -> (PathBuf, Vec<String>) {
    let bin = std::env::var_os("XNAV_AARCH64_XNAVD")
        .map(PathBuf::from)
        .expect("XNAV_AARCH64_XNAVD is not set: the aarch64 deploy binary to fly (scripts/test.sh sets it after building it)");
    assert!(
        bin.is_file(),
        "XNAV_AARCH64_XNAVD={} is not a file",
        bin.display()
    );
    let qemu = std::env::var_os("PATH")
        .and_then(|p| {
            std::env::split_paths(&p)
                .map(|d| d.join("qemu-aarch64"))
                .find(|q| q.is_file())
        })
        .expect("qemu-aarch64 is not on PATH (qemu-user)");
    // The arm64 C library qemu runs the dynamically linked binary with.
    let sysroot =
        std::env::var("XNAV_AARCH64_SYSROOT").unwrap_or_else(|_| "/usr/aarch64-linux-gnu".into());
    assert!(
        Path::new(&sysroot)
            .join("lib/ld-linux-aarch64.so.1")
            .exists(),
        "no arm64 libc in {sysroot} (libc6-arm64-cross; or set XNAV_AARCH64_SYSROOT)"
    );
    (bin, vec![qemu.display().to_string(), "-L".into(), sysroot])
}

#[test]
#[ignore = "needs the aarch64 deploy binary (XNAV_AARCH64_XNAVD) and qemu-aarch64: scripts/test.sh runs it"]
fn aarch64_xnavd_under_qemu_flies_px4_udp_and_holds_on_a_camera_stall() {
    let (bin, qemu) = setup();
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
