//! Training of the paper's actor in the harness, with no Python and no GPU stack: a
//! privileged planner (ground-truth geometry) imitated by DAgger, then the paper's TD3;
//! every conv and linear weight learned by gradient descent from a random initialisation.
//! The fixed signed-halves depth gain in front of conv 1 is the one architectural prior.
//! Each stage writes ONNX files the firmware flies, with provenance, and a held-out curve.

// Numeric kernels over fixed layouts read as the maths does, with explicit indices.
#![allow(
    clippy::needless_range_loop,
    clippy::type_complexity,
    clippy::too_many_arguments
)]

pub mod common;
pub mod dagger;
pub mod export;
pub mod net;
pub mod select;
pub mod td3;
pub mod teacher;
