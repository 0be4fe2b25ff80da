//! The onboard daemon's library: everything `xnavd` is, testable without a vehicle.
//!
//! Logic ([`ticker`], [`control`]'s tick; [`xnav_logic::safety`], [`xnav_logic::handshake`],
//! [`xnav_logic::streams`] and [`xnav_logic::gcs`] live in `xnav-logic`, which cannot reach
//! I/O and is imported by its own name; MAVLink encoding is
//! `xnav_proto::mav`, shared with the harness) is written against the small traits in
//! [`hw`] and plain data; the I/O lives beside it ([`link`] on tokio, [`depth`] producer
//! threads, the [`recording`] thread) and meets the 60 Hz loop only through the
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
pub mod ticker;
