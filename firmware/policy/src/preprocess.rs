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
    let nearest_raw = nearest_raw_wide(frame.data);
    let nearest_m = nearest_raw.map_or(f32::INFINITY, |v| v as f32 * scale);
    if (DEPTH_W..=FAST_MAX_W).contains(&w) {
        area_resize_wide(frame, max_m, out);
    } else {
        area_resize_reference(frame, max_m, out);
    }
    Ok(nearest_m)
}

/// The nearest valid raw value of a frame (`None`: no return anywhere).
#[inline(always)]
fn nearest_raw(data: &[u16]) -> Option<u16> {
    // No return (0) as the largest value, so that the minimum vectorises; u16::MAX is a
    // real (65.5 m) reading only if the frame holds one.
    data.iter()
        .map(|&v| v.wrapping_sub(1))
        .min()
        .map(|v| v.wrapping_add(1))
        .filter(|&v| v != 0)
}

/// How many pixels of a row-major `width`-wide frame have no return (raw 0): in the whole
/// frame, and in its central third ([`centre_third`]). Read once per frame
/// by the daemon's blank-frame rule; here because it is a pass over the same raw pixels,
/// vectorised the same way. `data.len()` must be a multiple of `width` (else `None`).
pub fn no_return_counts(width: usize, data: &[u16]) -> Option<(usize, usize)> {
    if width == 0 || data.len() % width != 0 {
        return None;
    }
    Some(no_return_counts_wide(width, data))
}

/// The central third of a `width` x `height` frame, as (columns, rows): `[n/3, n - n/3)`.
/// The one definition the blank-frame rule and [`no_return_counts`] use.
pub fn centre_third(
    width: usize,
    height: usize,
) -> (std::ops::Range<usize>, std::ops::Range<usize>) {
    (
        width / 3..width - width / 3,
        height / 3..height - height / 3,
    )
}

#[inline(always)]
fn no_return_counts_in(width: usize, data: &[u16]) -> (usize, usize) {
    let (cols, rows) = centre_third(width, data.len() / width);
    let (x0, x1, y0, y1) = (cols.start, cols.end, rows.start, rows.end);
    // Counted as a sum of 0/1 in 32-bit lanes: a compare and an add per pixel (an
    // iterator `filter().count()` does not vectorise).
    let zeros = |s: &[u16]| s.iter().map(|&v| u32::from(v == 0)).sum::<u32>() as usize;
    let (mut all, mut mid) = (0usize, 0usize);
    for (y, row) in data.chunks_exact(width).enumerate() {
        all += zeros(row);
        if (y0..y1).contains(&y) {
            mid += zeros(&row[x0..x1]);
        }
    }
    (all, mid)
}

/// `fn $name(args) -> R` that runs `$inner` compiled for AVX2 where the CPU has it (x86-64;
/// the frame passes vectorise twice as wide), else as built. Only plain IEEE adds,
/// multiplies and compares happen in them (no fused multiply-add), in the same order, so
/// both give the same bits. (`$inner` is `#[inline(always)]`, so its body is what gets the
/// wider instructions.)
macro_rules! widened {
    ($(#[$m:meta])* fn $name:ident($($arg:ident: $ty:ty),*) -> $ret:ty = $inner:ident;) => {
        $(#[$m])*
        fn $name($($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2")]
                unsafe fn avx2($($arg: $ty),*) -> $ret {
                    $inner($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU was just found to have AVX2.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $inner($($arg),*)
        }
    };
}

widened! {
    /// [`nearest_raw`], widened.
    fn nearest_raw_wide(data: &[u16]) -> Option<u16> = nearest_raw;
}
widened! {
    /// [`area_resize_by_columns`], widened.
    #[allow(clippy::unused_unit)]
    fn area_resize_wide(frame: &DepthFrame<'_>, max_m: f32, out: &mut DepthImage) -> () = area_resize_by_columns;
}
widened! {
    /// [`no_return_counts_in`], widened.
    fn no_return_counts_wide(width: usize, data: &[u16]) -> (usize, usize) = no_return_counts_in;
}

/// Widest frame [`area_resize_by_columns`] takes (the D435 streams at most 1280 columns);
/// its column table lives on the stack.
const FAST_MAX_W: usize = 1280;

/// Most source columns one output column takes from: an output column is at most
/// `FAST_MAX_W / DEPTH_W` = 12.8 source columns wide, so it touches at most 14.
const MAX_SPAN: usize = FAST_MAX_W.div_ceil(DEPTH_W) + 1;

/// The area average with each output column's source columns and their shares worked out
/// once per frame instead of once per pixel: per pixel one nearness and one multiply-add
/// into its column's sum, then per output cell one short weighted sum of those column sums
/// (kept in a register: a fold that scatters into the output row instead waits on its own
/// stores, and took two thirds of a tick at 848x480). The same weights as
/// [`area_resize_reference`], summed in another order (equal to ~1e-7).
#[inline(always)]
fn area_resize_by_columns(frame: &DepthFrame<'_>, max_m: f32, out: &mut DepthImage) {
    let (w, h) = (frame.width, frame.height);
    let (scale, max_m) = (frame.depth_scale_m as f64, max_m as f64);
    let k = scale / max_m;
    let sy = h as f64 / DEPTH_H as f64;
    let sx = w as f64 / DEPTH_W as f64;
    // Output column ox takes `share[ox][j]` of source column `first[ox] + j`, j < `span[ox]`:
    // source column x covers [x, x + 1), `w0` of it falls into output column `ox`, the rest
    // (`w1`) into the next one. Zero shares are left out (adding +0 changes no sum).
    let mut first = [0usize; DEPTH_W];
    let mut span = [0usize; DEPTH_W];
    let mut share = [[0.0f64; MAX_SPAN]; DEPTH_W];
    let mut take = |ox: usize, x: usize, wx: f64| {
        if wx > 0.0 {
            if span[ox] == 0 {
                first[ox] = x;
            }
            // Contiguous and at most MAX_SPAN long by construction; `min` keeps a wrong
            // table from writing out of bounds.
            let j = (x - first[ox]).min(MAX_SPAN - 1);
            share[ox][j] = wx;
            span[ox] = j + 1;
        }
    };
    for x in 0..w {
        let ox = ((x as f64 / sx).floor() as usize).min(DEPTH_W - 1);
        let edge = (ox + 1) as f64 * sx;
        let (a, b) = (x as f64, x as f64 + 1.0);
        take(ox, x, (b.min(edge) - a.max(ox as f64 * sx)).max(0.0));
        if ox + 1 < DEPTH_W {
            take(ox + 1, x, (b - edge).max(0.0));
        }
    }
    // Per output row: the source rows' nearness, weighted by their share of the row,
    // summed column by column (contiguous: vectorises), then the columns folded into the
    // 100 output cells with the table above.
    // `widest` zero columns past the frame's last, for the padded terms of the last cells.
    let widest = span.iter().copied().max().unwrap_or(1);
    let mut col_acc = [0.0f32; FAST_MAX_W + MAX_SPAN];
    let area = sy * sx;
    for (oy, out_row) in out.chunks_exact_mut(DEPTH_W).enumerate() {
        col_acc[..w].fill(0.0);
        for (y, wy) in rows_under(oy, sy, h) {
            let src = &frame.data[y * w..(y + 1) * w];
            let (wy32, k32) = (wy as f32, k as f32);
            for (acc, &raw) in col_acc[..w].iter_mut().zip(src) {
                // Nearness 1 - min(d, max_m)/max_m = max(0, 1 - raw * scale/max_m); no
                // return (0) is far, i.e. exactly 0. Branch-free f32 (a few rows per
                // column: the sum stays within 1e-6 of the f64 one), so it vectorises.
                let near = (1.0 - f32::from(raw) * k32).max(0.0);
                let weight = if raw == 0 { 0.0 } else { wy32 };
                *acc += weight * near;
            }
        }
        // Every cell takes `widest` terms, the missing ones with share 0 (adding +0 changes
        // no sum): a trip count that changes from cell to cell cost a branch miss per cell,
        // most of the time of a small frame.
        for (ox, o) in out_row.iter_mut().enumerate() {
            let cols = &col_acc[first[ox]..first[ox] + widest];
            let mut acc = 0.0f64;
            for (wx, &c) in share[ox][..widest].iter().zip(cols) {
                acc += wx * f64::from(c);
            }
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

    /// The previous fold (scattering into the output row), kept to show the new one gives
    /// the same bits. The area average with each source column's share of its (at most two, as the frame is
    /// at least 100 wide) output columns worked out once per frame instead of once per pixel:
    /// per pixel one nearness and two multiply-adds. The same weights as
    /// [`area_resize_reference`], summed in another order (equal to ~1e-7).
    fn area_resize_scattered(frame: &DepthFrame<'_>, max_m: f32, out: &mut DepthImage) {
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

    #[test]
    fn the_gathering_fold_gives_the_same_bits_as_the_scattering_one() {
        let seed = 5u64;
        for (w, h) in [
            (100, 80),
            (101, 81),
            (212, 120),
            (424, 240),
            (640, 480),
            (848, 480),
            (1280, 720),
        ] {
            let data = noisy_frame(w, h, seed);
            let f = frame(w, h, &data);
            let mut old = [0.0f32; DEPTH_LEN];
            let mut new = [0.0f32; DEPTH_LEN];
            area_resize_scattered(&f, 10.0, &mut old);
            area_resize_by_columns(&f, 10.0, &mut new);
            assert!(
                old.iter()
                    .zip(&new)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{w}x{h}"
            );
        }
    }

    #[test]
    fn the_wide_build_gives_the_same_bits_as_the_plain_one() {
        let seed = 77u64;
        for (w, h) in [(212, 120), (848, 480)] {
            let data = noisy_frame(w, h, seed);
            let f = frame(w, h, &data);
            let mut plain = [0.0f32; DEPTH_LEN];
            let mut wide_out = [0.0f32; DEPTH_LEN];
            area_resize_by_columns(&f, 10.0, &mut plain);
            area_resize_wide(&f, 10.0, &mut wide_out);
            assert!(
                plain
                    .iter()
                    .zip(&wide_out)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{w}x{h}"
            );
            assert_eq!(nearest_raw_wide(&data), nearest_raw(&data));
        }
    }

    #[test]
    fn no_return_counts_equal_a_plain_count_at_every_size() {
        let seed = 0x9e37_79b9_7f4a_7c15u64;
        for (w, h) in [
            (1, 1),
            (3, 2),
            (7, 5),
            (100, 80),
            (212, 120),
            (424, 240),
            (848, 480),
            (1280, 720),
        ] {
            let data = noisy_frame(w, h, seed);
            let (x0, x1, y0, y1) = (w / 3, w - w / 3, h / 3, h - h / 3);
            let all = data.iter().filter(|&&v| v == 0).count();
            let mid = (y0..y1)
                .flat_map(|y| data[y * w + x0..y * w + x1].iter())
                .filter(|&&v| v == 0)
                .count();
            assert_eq!(no_return_counts(w, &data), Some((all, mid)), "{w}x{h}");
        }
        assert_eq!(no_return_counts(0, &[]), None);
        assert_eq!(no_return_counts(3, &[0; 4]), None, "not whole rows");
    }

    /// A `w` x `h` z16 frame of pseudo-random depths, about one pixel in eight without a
    /// return (xorshift from `seed`, so each size gets its own frame).
    fn noisy_frame(w: usize, h: usize, seed: u64) -> Vec<u16> {
        let mut x = seed ^ ((w as u64) << 32 | h as u64) | 1;
        (0..w * h)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                if x >> 61 == 0 {
                    0
                } else {
                    (x >> 48) as u16
                }
            })
            .collect()
    }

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
