//! Formats that cross a process boundary: the sim camera datagram (harness → daemon) and
//! the flight-record schema (daemon / harness → `xnav replay` / `xnav report`).
//! Both sides link this crate, so there is exactly one definition of each.
#![warn(missing_docs)]

pub mod camera;
pub mod record;
pub mod recorder;
