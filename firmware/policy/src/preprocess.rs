//! Any depth frame (z16, any resolution) to the network's 80x100 input, without allocation.
//!
//! The harness builds its training observations with this same function, so the policy
//! is trained on exactly what the daemon feeds it.

use crate::DepthImage;

/// A borrowed z16 depth frame as cameras deliver it.
#[derive(Clone, Copy, Debug)]
pub struct DepthFrame<'a> {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Row-major raw depth values; 0 = no return.
    pub data: &'a [u16],
    /// Metres per raw unit (D435 z16: 0.001).
    pub depth_scale_m: f32,
}

/// Why a frame could not be turned into a network input (small and `Copy`: used in the tick).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PreprocessError {
    /// `data.len() != width * height`, or a zero dimension.
    BadSize,
}

/// Area-average `frame` onto the 80x100 grid into `out`: no return (0) counts as far,
/// depth is clipped to `max_m`, then `1 - d/max_m` (near = 1, far = 0).
/// Returns the nearest valid depth seen (m), for the clearance guard (`f32::INFINITY` if none).
pub fn depth_to_input(
    frame: &DepthFrame<'_>,
    max_m: f32,
    out: &mut DepthImage,
) -> Result<f32, PreprocessError> {
    todo!("policy engine: preprocess {frame:?} {max_m} {}", out.len())
}
