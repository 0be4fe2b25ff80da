//! The daemon's decisions, with no I/O: the control loop and its tick ([`control`], on the
//! schedulers of [`ticker`]), the safety supervisor ([`safety`]), the mode handshake with
//! the autopilot ([`handshake`]), the message-rate requests ([`streams`]), the
//! ground-station explainer ([`gcs`]), the camera's blank-frame test and watchdog
//! ([`camera`]), on the vehicle state as plain data ([`vehicle`]) and the engagement record
//! ([`engagement`]). What drives the loop (clock, camera, link) and where its results go
//! (recorder, exact explanations, engagement store) are the traits of [`ports`], which the
//! daemon implements.
//!
//! Everything here is driven by the time passed in (`now_us`, the daemon's monotonic
//! clock) and the inputs passed in, so a test or a simulation drives it with any clock it
//! likes. The crate depends on no tokio, serial, socket or file crate, and its
//! `clippy.toml` refuses the std clocks, files, sockets and threads (CI runs clippy with
//! `-D warnings`): `xnavd` does the I/O around it.
#![warn(missing_docs)]

pub mod camera;
pub mod control;
pub mod engagement;
pub mod gcs;
pub mod handback;
pub mod handshake;
pub mod ports;
pub mod safety;
pub mod streams;
pub mod ticker;
pub mod vehicle;
