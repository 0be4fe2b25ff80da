//! The desktop stand-in for camera and flight controller.
#![warn(missing_docs)]
