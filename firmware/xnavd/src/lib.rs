//! The onboard daemon's library: everything `xnavd` is, testable without a vehicle.
#![warn(missing_docs)]
