//! Helpers for the HIL tests in `tests/tests/`: spawning `xnavd` and `sim-harness`.
//!
//! A test describes one flight ([`Flight`]: flavour, link, world, fault script, daemon
//! config overrides, model), [`Flight::fly`] writes the daemon's base config and the
//! `sim-harness fly` config into its own run directory (`target/hil-runs/<name>`, kept for
//! post-mortems), runs the real `sim-harness` binary (which spawns the real `xnavd` per
//! episode), and reads back everything both sides wrote: the harness's summary line, the
//! vehicle's record of every setpoint (`episode-0.fc.jsonl`), the episode result, the
//! daemon's stderr and its flight log. [`Flown`] then lines the daemon's ticks up with the
//! setpoints the vehicle received, so a test can say "this setpoint, which arrived at t on
//! the vehicle, was made by a tick whose safety state was `depth_stale`".
//!
//! Every flight picks its own free UDP ports, so tests run in parallel.
#![warn(missing_docs)]

mod daemon;
mod flight;
mod floor;
mod flown;
pub mod sitl;

pub use daemon::*;
pub use flight::*;
pub use floor::*;
pub use flown::*;

use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Mutex, OnceLock};

/// The workspace root (this crate lives in `<root>/tests`).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ has a parent")
        .to_path_buf()
}

/// `target/<profile>` of the running test binary (`target/debug/deps/hil-…` → `target/debug`).
pub fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("current_exe");
    let deps = exe.parent().expect("exe dir");
    if deps.file_name().is_some_and(|n| n == "deps") {
        deps.parent().expect("profile dir").to_path_buf()
    } else {
        deps.to_path_buf()
    }
}

/// Where flights write their files: `target/hil-runs/<name>`.
pub fn runs_dir() -> PathBuf {
    profile_dir()
        .parent()
        .map(|t| t.join("hil-runs"))
        .unwrap_or_else(|| std::env::temp_dir().join("xnav-hil-runs"))
}

/// The workspace binaries the suite flies: `xnavd` and `sim-harness` from the same profile
/// as the test. `cargo test --workspace` builds both (their crates have integration tests);
/// when one is missing (e.g. `cargo test -p xnav-hil` on a fresh tree) they are built once
/// with the cargo that runs us.
pub fn bins() -> &'static (PathBuf, PathBuf) {
    static BINS: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    BINS.get_or_init(|| {
        let dir = profile_dir();
        let xnavd = dir.join("xnavd");
        let harness = dir.join("sim-harness");
        if !(xnavd.is_file() && harness.is_file()) {
            eprintln!(
                "hil: building xnavd and sim-harness (missing in {})",
                dir.display()
            );
            let release = dir.file_name().is_some_and(|n| n == "release");
            let st = Command::new(env!("CARGO"))
                .args(["build", "-p", "xnavd", "-p", "sim-harness", "--bins"])
                .args(release.then_some("--release"))
                .current_dir(workspace_root())
                .status()
                .expect("run cargo build");
            assert!(st.success(), "cargo build -p xnavd -p sim-harness failed");
        }
        for (bin, src) in [
            (
                &xnavd,
                &["firmware/xnavd", "firmware/logic", "firmware/policy", "firmware/proto"][..],
            ),
            (
                &harness,
                &["sim-harness/src", "firmware/policy", "firmware/proto"][..],
            ),
        ] {
            let built = mtime(bin);
            let newest = src
                .iter()
                .map(|d| newest_mtime(&workspace_root().join(d)))
                .max()
                .flatten();
            if let (Some(b), Some(n)) = (built, newest) {
                if n > b {
                    eprintln!(
                        "hil: WARNING {} is older than its sources: this run flies a stale binary \
                         (`cargo test --workspace` rebuilds it; or `cargo build -p xnavd -p sim-harness`)",
                        bin.display()
                    );
                }
            }
        }
        (xnavd, harness)
    })
}

pub(crate) fn mtime(p: &Path) -> Option<std::time::SystemTime> {
    std::fs::metadata(p).and_then(|m| m.modified()).ok()
}

/// Newest modification time of the `.rs` files under `dir`.
pub(crate) fn newest_mtime(dir: &Path) -> Option<std::time::SystemTime> {
    let mut newest = None;
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(rd) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "rs" || x == "toml") {
                newest = newest.max(mtime(&p));
            }
        }
    }
    newest
}

/// The `xnavd` binary.
pub fn xnavd_bin() -> PathBuf {
    bins().0.clone()
}

/// The `sim-harness` binary.
pub fn harness_bin() -> PathBuf {
    bins().1.clone()
}

/// A free UDP port on 127.0.0.1 (bound to port 0, then released); never the same twice in
/// one test process, so parallel flights do not collide.
pub fn free_udp_port() -> u16 {
    static GIVEN: Mutex<Vec<u16>> = Mutex::new(Vec::new());
    let mut given = GIVEN.lock().unwrap_or_else(|e| e.into_inner());
    loop {
        let s = UdpSocket::bind("127.0.0.1:0").expect("bind a UDP port");
        let p = s.local_addr().expect("local addr").port();
        if !given.contains(&p) {
            given.push(p);
            return p;
        }
    }
}

/// Flights at the same time, at most (a 2-core machine runs two or three comfortably).
pub(crate) fn flight_slots() -> usize {
    std::env::var("XNAV_HIL_JOBS")
        .ok()
        .and_then(|v| v.parse().ok())
        .filter(|&n: &usize| n > 0)
        .unwrap_or(3)
}

struct Slots {
    busy: Mutex<usize>,
    cv: std::sync::Condvar,
}

static SLOTS: Slots = Slots {
    busy: Mutex::new(0),
    cv: std::sync::Condvar::new(),
};

pub(crate) struct SlotGuard;

pub(crate) fn take_slot() -> SlotGuard {
    let mut b = SLOTS.busy.lock().unwrap_or_else(|e| e.into_inner());
    while *b >= flight_slots() {
        b = SLOTS.cv.wait(b).unwrap_or_else(|e| e.into_inner());
    }
    *b += 1;
    SlotGuard
}

impl Drop for SlotGuard {
    fn drop(&mut self) {
        let mut b = SLOTS.busy.lock().unwrap_or_else(|e| e.into_inner());
        *b -= 1;
        SLOTS.cv.notify_one();
    }
}
