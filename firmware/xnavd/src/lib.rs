//! The onboard daemon's library: everything `xnavd` is, testable without a vehicle.
//!
//! The logic (the tick, its scheduler, the safety supervisor, the handshake, the streams
//! and the ground station's commands) lives in `xnav-logic`, which cannot reach I/O and is
//! imported by its own name; MAVLink encoding is `xnav_proto::mav`, shared with the
//! harness. This crate is what the logic's traits ([`xnav_logic::ports`]) meet on a
//! vehicle: the clock and the flight link in [`hw`], the I/O beside it ([`link`] on tokio,
//! [`depth`] producer threads, the [`recording`] thread), the configuration file
//! ([`config`], [`control::loop_settings`]), all meeting the 60 Hz loop only through the
//! preallocated, lock-free hand-overs in [`slots`].
#![warn(missing_docs)]

pub mod config;
pub mod control;
pub mod depth;
pub mod engagement;
pub mod exact;
pub mod hw;
pub mod link;
pub mod logging;
pub mod recording;
pub mod sched;
pub mod sdnotify;
pub mod slots;
