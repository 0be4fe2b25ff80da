//! Formats that cross a process boundary: link addresses and MAVLink as both ends speak them
//! (daemon ↔ autopilot or the harness's emulator), the sim camera datagram (harness →
//! daemon), the flight-record schema (daemon / harness → `xnav replay` / `xnav report`) and
//! the flight controller's record of a harness flight (emulator → the HIL tests).
//! Both sides link this crate, so there is exactly one definition of each.
#![warn(missing_docs)]

pub mod address;
pub mod camera;
pub mod fc;
pub mod mav;
pub mod modes;
#[cfg(feature = "net")]
pub mod net;
pub mod record;
pub mod recorder;
