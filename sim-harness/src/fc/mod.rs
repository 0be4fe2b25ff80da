//! Flight-controller emulator: a PX4- or ArduPilot-flavoured autopilot that speaks real
//! MAVLink 2 (the `mavlink` crate's common dialect) over UDP or a pseudo-terminal, so the
//! real `xnavd` binary can be flown on a desktop — and so that every setpoint it sends is
//! judged from the vehicle's side (see [`record`]).
//!
//! Layers, each testable alone:
//! - [`codec`]: framing, CRC, signing; counts every rejected frame by reason.
//! - [`emulator`]: the autopilot state machine (modes, arming, takeoff, OFFBOARD/GUIDED
//!   rules, failsafes, telemetry), sans I/O, driven with explicit time.
//! - [`link`]: UDP and pty transports.
//! - [`vehicle`]: the velocity-controller interface the emulator flies through, and a
//!   kinematic stand-in.
//! - [`script`]: scripted faults and pilot actions.
//! - [`runner`]: the emulator on a thread in real time with a simple vehicle (tests).

pub mod codec;
pub mod config;
pub mod emulator;
pub mod link;
pub mod modes;
pub mod record;
pub mod runner;
pub mod script;
pub mod vehicle;

pub use codec::{Encoder, Parser, RxStats, SigningKey};
pub use config::{FcConfig, LossAction, SetpointLimits, SigningSettings};
pub use emulator::FcEmulator;
pub use link::{Link, LinkAddr};
pub use modes::{Flavour, Mode};
pub use record::{FcSummary, FlightRecord, SetpointRecord, SetpointVerdict, UnsafeReason};
pub use script::{EventKind, ScriptedEvent};
pub use vehicle::{KinematicVehicle, VehicleCommand, VehicleIo, VehicleState};
