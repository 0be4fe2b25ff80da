//! The onboard daemon's library: everything `xnavd` is, testable without a vehicle.
#![warn(missing_docs)]

pub mod encode;
pub mod gcs;
pub mod handshake;
pub mod link;
