//! Any depth frame (z16, any resolution) to the network's 80x100 input, without allocation.
//!
//! The harness builds its training observations with this same function, so the policy
//! is trained on exactly what the daemon feeds it.

use crate::{DepthImage, DEPTH_H, DEPTH_W};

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
    /// `depth_scale_m` or `max_m` is not a positive finite number.
    BadScale,
}

/// Area-average `frame` onto the 80x100 grid into `out`: no return (0) counts as far,
/// depth is clipped to `max_m`, then `1 - d/max_m` (near = 1, far = 0).
/// Returns the nearest valid depth seen (m), for the clearance guard (`f32::INFINITY` if none).
pub fn depth_to_input(
    frame: &DepthFrame<'_>,
    max_m: f32,
    out: &mut DepthImage,
) -> Result<f32, PreprocessError> {
    let (w, h) = (frame.width, frame.height);
    if w == 0 || h == 0 || w.checked_mul(h) != Some(frame.data.len()) {
        return Err(PreprocessError::BadSize);
    }
    let scale = frame.depth_scale_m;
    if !(scale.is_finite() && scale > 0.0 && max_m.is_finite() && max_m > 0.0) {
        return Err(PreprocessError::BadScale);
    }
    // No return (0) as the largest value, so that the minimum vectorises; u16::MAX is a
    // real (65.5 m) reading only if the frame holds one.
    let nearest_raw = frame
        .data
        .iter()
        .map(|&v| v.wrapping_sub(1))
        .min()
        .map(|v| v.wrapping_add(1))
        .filter(|&v| v != 0);
    let nearest_m = nearest_raw.map_or(f32::INFINITY, |v| v as f32 * scale);
    if (DEPTH_W..=FAST_MAX_W).contains(&w) {
        area_resize_by_columns(frame, max_m, out);
    } else {
        area_resize_reference(frame, max_m, out);
    }
    Ok(nearest_m)
}

/// Widest frame [`area_resize_by_columns`] takes (the D435 streams at most 1280 columns);
/// its column table lives on the stack.
const FAST_MAX_W: usize = 1280;

/// The area average with each source column's share of its (at most two, as the frame is
/// at least 100 wide) output columns worked out once per frame instead of once per pixel:
/// per pixel one nearness and two multiply-adds. The same weights as
/// [`area_resize_reference`], summed in another order (equal to ~1e-7).
fn area_resize_by_columns(frame: &DepthFrame<'_>, max_m: f32, out: &mut DepthImage) {
    let (w, h) = (frame.width, frame.height);
    let (scale, max_m) = (frame.depth_scale_m as f64, max_m as f64);
    let k = scale / max_m;
    let sy = h as f64 / DEPTH_H as f64;
    let sx = w as f64 / DEPTH_W as f64;
    // Source column x covers [x, x + 1): `w0` of it falls into output column `col[x]`, the
    // rest (`w1`) into the next one.
    let mut col = [0u8; FAST_MAX_W];
    let mut w0 = [0.0f64; FAST_MAX_W];
    let mut w1 = [0.0f64; FAST_MAX_W];
    for x in 0..w {
        let ox = ((x as f64 / sx).floor() as usize).min(DEPTH_W - 1);
        let edge = (ox + 1) as f64 * sx;
        let (a, b) = (x as f64, x as f64 + 1.0);
        col[x] = ox as u8;
        w0[x] = (b.min(edge) - a.max(ox as f64 * sx)).max(0.0);
        w1[x] = if ox + 1 < DEPTH_W {
            (b - edge).max(0.0)
        } else {
            0.0
        };
    }
    // Per output row: the source rows' nearness, weighted by their share of the row,
    // summed column by column (contiguous: vectorises), then the columns folded into the
    // 100 output cells with the table above.
    let mut col_acc = [0.0f32; FAST_MAX_W];
    let col_acc = &mut col_acc[..w];
    let area = sy * sx;
    for (oy, out_row) in out.chunks_exact_mut(DEPTH_W).enumerate() {
        col_acc.fill(0.0);
        for (y, wy) in rows_under(oy, sy, h) {
            let src = &frame.data[y * w..(y + 1) * w];
            let (wy32, k32) = (wy as f32, k as f32);
            for (acc, &raw) in col_acc.iter_mut().zip(src) {
                // Nearness 1 - min(d, max_m)/max_m = max(0, 1 - raw * scale/max_m); no
                // return (0) is far, i.e. exactly 0. Branch-free f32 (a few rows per
                // column: the sum stays within 1e-6 of the f64 one), so it vectorises.
                let near = (1.0 - f32::from(raw) * k32).max(0.0);
                let weight = if raw == 0 { 0.0 } else { wy32 };
                *acc += weight * near;
            }
        }
        let mut row_acc = [0.0f64; DEPTH_W + 1];
        for (x, &c) in col_acc.iter().enumerate() {
            let ox = col[x] as usize;
            let c = f64::from(c);
            row_acc[ox] += w0[x] * c;
            row_acc[ox + 1] += w1[x] * c;
        }
        for (o, acc) in out_row.iter_mut().zip(&row_acc[..DEPTH_W]) {
            *o = (acc / area).clamp(0.0, 1.0) as f32;
        }
    }
}

/// The source rows under output row `oy` (`sy` source rows per output row, `h` rows in
/// all), each with the share of it that falls into that output row.
fn rows_under(oy: usize, sy: f64, h: usize) -> impl Iterator<Item = (usize, f64)> {
    let (y0, y1) = (oy as f64 * sy, (oy + 1) as f64 * sy);
    (y0.floor() as usize..h)
        .take_while(move |&y| (y as f64) < y1)
        .map(move |y| (y, (y1.min(y as f64 + 1.0) - y0.max(y as f64)).max(0.0)))
}

/// The area average computed cell by cell, straight from its definition: any frame size
/// (also narrower than the grid), and the reference the column version is tested against.
fn area_resize_reference(frame: &DepthFrame<'_>, max_m: f32, out: &mut DepthImage) {
    let (w, h) = (frame.width, frame.height);
    let scale = frame.depth_scale_m;
    // Nearness of one raw sample (1 - d/max_m): no return (0) is far, i.e. exactly 0.
    let depth_m = |raw: u16| -> f64 {
        if raw == 0 {
            0.0
        } else {
            1.0 - (raw as f64 * scale as f64).min(max_m as f64) / max_m as f64
        }
    };
    // Exact area weights: output cell (oy, ox) covers source rows
    // [oy h/80, (oy+1) h/80) and columns [ox w/100, (ox+1) w/100), fractional at the edges.
    let sy = h as f64 / DEPTH_H as f64;
    let sx = w as f64 / DEPTH_W as f64;
    let mut row_acc = [0.0f64; DEPTH_W];
    for (oy, out_row) in out.chunks_exact_mut(DEPTH_W).enumerate() {
        row_acc.fill(0.0);
        for (y, wy) in rows_under(oy, sy, h) {
            let src = &frame.data[y * w..(y + 1) * w];
            for (ox, acc) in row_acc.iter_mut().enumerate() {
                let (x0, x1) = (ox as f64 * sx, (ox + 1) as f64 * sx);
                let mut x = x0.floor() as usize;
                let mut s = 0.0;
                while (x as f64) < x1 && x < w {
                    let wx = (x1.min(x as f64 + 1.0) - x0.max(x as f64)).max(0.0);
                    s += wx * depth_m(src[x]);
                    x += 1;
                }
                *acc += wy * s;
            }
        }
        let area = sy * sx;
        for (o, acc) in out_row.iter_mut().zip(&row_acc) {
            *o = (acc / area).clamp(0.0, 1.0) as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{DEPTH_H, DEPTH_LEN, DEPTH_W};

    fn frame(w: usize, h: usize, data: &[u16]) -> DepthFrame<'_> {
        DepthFrame {
            width: w,
            height: h,
            data,
            depth_scale_m: 0.001,
        }
    }

    #[test]
    fn native_resolution_maps_pixel_by_pixel() {
        let mut data = vec![0u16; DEPTH_LEN];
        data[0] = 5000; // 5 m -> 0.5
        data[1] = 20000; // beyond 10 m -> far = 0
        data[DEPTH_LEN - 1] = 1000; // 1 m -> 0.9
        let mut out = [0.5f32; DEPTH_LEN];
        let near = depth_to_input(&frame(DEPTH_W, DEPTH_H, &data), 10.0, &mut out).unwrap();
        assert!((near - 1.0).abs() < 1e-6);
        assert!((out[0] - 0.5).abs() < 1e-6);
        assert_eq!(out[1], 0.0);
        assert_eq!(out[2], 0.0, "no return counts as far");
        assert!((out[DEPTH_LEN - 1] - 0.9).abs() < 1e-6);
    }

    #[test]
    fn d435_848x480_area_average_is_exact_on_a_constant_and_on_halves() {
        let (w, h) = (848, 480);
        let mut data = vec![2000u16; w * h];
        let mut out = [0.0f32; DEPTH_LEN];
        depth_to_input(&frame(w, h, &data), 10.0, &mut out).unwrap();
        assert!(out.iter().all(|v| (v - 0.8).abs() < 1e-6));
        // Left half at 2 m, right half no return: output columns 0..50 are 0.8, 50.. are 0.
        for row in data.chunks_exact_mut(w) {
            row[w / 2..].fill(0);
        }
        depth_to_input(&frame(w, h, &data), 10.0, &mut out).unwrap();
        for row in out.chunks_exact(DEPTH_W) {
            assert!(
                row[..50].iter().all(|v| (v - 0.8).abs() < 1e-5),
                "{:?}",
                &row[45..55]
            );
            assert!(row[50..].iter().all(|v| v.abs() < 1e-5));
        }
    }

    #[test]
    fn a_fractional_source_pixel_is_split_by_area() {
        // 3 columns onto 100: each output column covers 0.03 of a source pixel.
        let (w, h) = (3, 80);
        let mut data = vec![0u16; w * h];
        for row in data.chunks_exact_mut(w) {
            row[0] = 4000;
        }
        let mut out = [0.0f32; DEPTH_LEN];
        let near = depth_to_input(&frame(w, h, &data), 10.0, &mut out).unwrap();
        assert!((near - 4.0).abs() < 1e-6);
        // Column 33 covers [0.99, 1.02): 1/3 of it at 4 m (0.6), 2/3 far (0).
        assert!((out[0] - 0.6).abs() < 1e-5);
        assert!((out[33] - 0.2).abs() < 1e-4, "{}", out[33]);
        assert!(out[34].abs() < 1e-6);
    }

    #[test]
    fn the_column_version_equals_the_reference_at_every_camera_size() {
        let mut seed = 0x2545_f491_4f6c_dd1du64;
        let mut rnd = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        for (w, h) in [
            (848, 480),
            (640, 480),
            (1280, 720),
            (424, 240),
            (212, 120),
            (100, 80),
            (101, 79),
            (333, 7),
        ] {
            // Depths up to 15 m (some beyond max_m = 10), a quarter without a return.
            let data: Vec<u16> = (0..w * h)
                .map(|_| {
                    let r = rnd();
                    if r % 4 == 0 {
                        0
                    } else {
                        (r >> 8) as u16 % 15000
                    }
                })
                .collect();
            let f = frame(w, h, &data);
            let mut fast = [0.0f32; DEPTH_LEN];
            let mut slow = [0.0f32; DEPTH_LEN];
            area_resize_by_columns(&f, 10.0, &mut fast);
            area_resize_reference(&f, 10.0, &mut slow);
            let worst = fast
                .iter()
                .zip(&slow)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(worst <= 1e-6, "{w}x{h}: differs by {worst}");
            let mut via = [0.0f32; DEPTH_LEN];
            depth_to_input(&f, 10.0, &mut via).unwrap();
            assert_eq!(
                via, fast,
                "{w}x{h}: depth_to_input takes the column version"
            );
        }
    }

    #[test]
    fn bad_frames_are_refused_without_touching_the_output() {
        let mut out = [0.25f32; DEPTH_LEN];
        assert_eq!(
            depth_to_input(&frame(10, 10, &[0; 99]), 10.0, &mut out),
            Err(PreprocessError::BadSize)
        );
        assert_eq!(
            depth_to_input(&frame(0, 0, &[]), 10.0, &mut out),
            Err(PreprocessError::BadSize)
        );
        assert_eq!(
            depth_to_input(&frame(1, 1, &[5]), f32::NAN, &mut out),
            Err(PreprocessError::BadScale)
        );
        assert!(out.iter().all(|v| *v == 0.25));
        let empty = vec![0u16; 64 * 48];
        let near = depth_to_input(&frame(64, 48, &empty), 10.0, &mut out).unwrap();
        assert!(near.is_infinite());
        assert!(out.iter().all(|v| *v == 0.0));
    }
}
