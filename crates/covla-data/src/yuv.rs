//! YUV (Y'CbCr) to RGB conversion, written from the ITU-R BT.601 / BT.709 definitions.
//!
//! # Formula
//!
//! A matrix is defined by its luma weights `Kr` and `Kb` (`Kg = 1 - Kr - Kb`):
//!
//! | matrix | `Kr` | `Kb` |
//! |---|---|---|
//! | ITU-R BT.601 (default, also when the stream names no matrix) | 0.299 | 0.114 |
//! | ITU-R BT.709 (when the stream says so) | 0.2126 | 0.0722 |
//!
//! The 8-bit code values are first normalised to `E'Y` in `[0, 1]` and `E'Cb`, `E'Cr` in
//! `[-0.5, 0.5]`:
//!
//! * limited ("tv", studio) range, the default: `E'Y = (Y - 16) / 219` (luma 16..=235),
//!   `E'Cb = (Cb - 128) / 224`, `E'Cr = (Cr - 128) / 224` (chroma 16..=240);
//! * full ("pc") range, when the stream's colour info says so: `E'Y = Y / 255`,
//!   `E'Cb = (Cb - 128) / 255`, `E'Cr = (Cr - 128) / 255`.
//!
//! Then, inverting `E'Y = Kr E'R + Kg E'G + Kb E'B`, `E'Cb = (E'B - E'Y) / (2 (1 - Kb))` and
//! `E'Cr = (E'R - E'Y) / (2 (1 - Kr))`:
//!
//! ```text
//! E'R = E'Y + 2 (1 - Kr) E'Cr
//! E'G = E'Y - (2 Kb (1 - Kb) / Kg) E'Cb - (2 Kr (1 - Kr) / Kg) E'Cr
//! E'B = E'Y + 2 (1 - Kb) E'Cb
//! ```
//!
//! and each output value is `round(255 E')` clamped to `0..=255`. The arithmetic is `f32`.
//!
//! Chroma is upsampled by nearest neighbour: pixel `(x, y)` takes the chroma sample at
//! `(x >> sub.0, y >> sub.1)` (4:2:0 is `sub = (1, 1)`).
//!
//! LeRobot's decoders return FFmpeg's rgb24 output, whose fixed-point arithmetic rounds
//! differently; on the AV1 fixture this conversion stays within 3/255 of it per value.

/// The luma weights `(Kr, Kb)` of BT.601 or BT.709.
fn weights(bt709: bool) -> (f32, f32) {
    if bt709 { (0.2126, 0.0722) } else { (0.299, 0.114) }
}

/// Multipliers applied to the normalised `E'Cb` / `E'Cr`: (r_cr, g_cb, g_cr, b_cb), with
/// `E'G = E'Y - g_cb E'Cb - g_cr E'Cr`.
fn matrix(bt709: bool) -> [f32; 4] {
    let (kr, kb) = weights(bt709);
    let kg = 1.0 - kr - kb;
    [2.0 * (1.0 - kr), 2.0 * kb * (1.0 - kb) / kg, 2.0 * kr * (1.0 - kr) / kg, 2.0 * (1.0 - kb)]
}

fn to_u8(v: f32) -> u8 {
    (v * 255.0).round().clamp(0.0, 255.0) as u8
}

/// Converts one 8-bit picture to RGB (HWC, `width * height * 3` bytes in `out`).
///
/// `full_range` selects full ("pc") range, otherwise limited ("tv") range; `bt709` selects the
/// BT.709 matrix, otherwise BT.601. The chroma sample of pixel (x, y) is at
/// (x >> sub.0, y >> sub.1). See the module documentation for the formula.
#[allow(clippy::too_many_arguments)]
pub fn yuv_to_rgb(
    full_range: bool,
    bt709: bool,
    width: usize,
    height: usize,
    y_plane: &[u8],
    y_stride: usize,
    u_plane: &[u8],
    u_stride: usize,
    v_plane: &[u8],
    v_stride: usize,
    sub: (usize, usize),
    out: &mut [u8],
) {
    let [r_cr, g_cb, g_cr, b_cb] = matrix(bt709);
    let (y_off, y_div, c_div) = if full_range { (0.0, 255.0, 255.0) } else { (16.0, 219.0, 224.0) };
    for y in 0..height {
        let yrow = &y_plane[y * y_stride..];
        let urow = &u_plane[(y >> sub.1) * u_stride..];
        let vrow = &v_plane[(y >> sub.1) * v_stride..];
        let orow = &mut out[y * width * 3..(y + 1) * width * 3];
        for x in 0..width {
            let ey = (f32::from(yrow[x]) - y_off) / y_div;
            let cb = (f32::from(urow[x >> sub.0]) - 128.0) / c_div;
            let cr = (f32::from(vrow[x >> sub.0]) - 128.0) / c_div;
            let o = &mut orow[x * 3..x * 3 + 3];
            o[0] = to_u8(ey + r_cr * cr);
            o[1] = to_u8(ey - g_cb * cb - g_cr * cr);
            o[2] = to_u8(ey + b_cb * cb);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn one(full: bool, bt709: bool, y: u8, cb: u8, cr: u8) -> [u8; 3] {
        let mut out = [0u8; 3];
        yuv_to_rgb(full, bt709, 1, 1, &[y], 1, &[cb], 1, &[cr], 1, (0, 0), &mut out);
        out
    }

    /// RGB -> Y'CbCr by the standard's forward equations, for round trips.
    fn forward(full: bool, bt709: bool, rgb: [u8; 3]) -> [u8; 3] {
        let (kr, kb) = weights(bt709);
        let [r, g, b] = rgb.map(|v| f64::from(v) / 255.0);
        let (kr, kb) = (f64::from(kr), f64::from(kb));
        let ey = kr * r + (1.0 - kr - kb) * g + kb * b;
        let cb = (b - ey) / (2.0 * (1.0 - kb));
        let cr = (r - ey) / (2.0 * (1.0 - kr));
        let (yo, ys, cs) = if full { (0.0, 255.0, 255.0) } else { (16.0, 219.0, 224.0) };
        [yo + ys * ey, 128.0 + cs * cb, 128.0 + cs * cr].map(|v| v.round().clamp(0.0, 255.0) as u8)
    }

    #[test]
    fn black_white_and_grey_in_both_ranges() {
        for bt709 in [false, true] {
            assert_eq!(one(false, bt709, 16, 128, 128), [0, 0, 0]);
            assert_eq!(one(false, bt709, 235, 128, 128), [255, 255, 255]);
            assert_eq!(one(false, bt709, 126, 128, 128), [128, 128, 128]); // 16 + 219 * 128/255
            assert_eq!(one(true, bt709, 0, 128, 128), [0, 0, 0]);
            assert_eq!(one(true, bt709, 255, 128, 128), [255, 255, 255]);
            assert_eq!(one(true, bt709, 77, 128, 128), [77, 77, 77]);
            // Below-black and above-white codes clamp.
            assert_eq!(one(false, bt709, 4, 128, 128), [0, 0, 0]);
            assert_eq!(one(false, bt709, 250, 128, 128), [255, 255, 255]);
        }
    }

    #[test]
    fn primaries_by_hand() {
        // BT.601 limited: red is Y = 16 + 219 * 0.299 = 81.5, Cr = 128 + 224 * 0.5 = 240,
        // Cb = 128 - 224 * 0.299 / (2 * 0.886) = 90.2.
        let red = one(false, false, 81, 90, 240);
        assert!(red[0] >= 253 && red[1] <= 2 && red[2] <= 2, "{red:?}");
        // BT.709 limited: red is Y = 16 + 219 * 0.2126 = 62.6, Cb = 128 - 224 * 0.2126 / 1.8556
        // = 102.3, Cr = 240. Read as BT.601 the same code is a visibly darker red.
        let red709 = one(false, true, 63, 102, 240);
        assert!(red709[0] >= 253 && red709[1] <= 2 && red709[2] <= 2, "{red709:?}");
        let as601 = one(false, false, 63, 102, 240);
        assert!(as601[0] <= 240, "{as601:?}");
    }

    #[test]
    fn round_trips_through_the_forward_equations() {
        // 8-bit Y'CbCr quantisation loses up to about 1.5 codes per channel on the way back.
        for full in [false, true] {
            for bt709 in [false, true] {
                let mut worst = 0u8;
                for r in (0..=255u8).step_by(15) {
                    for g in (0..=255u8).step_by(17) {
                        for b in (0..=255u8).step_by(51) {
                            let [y, cb, cr] = forward(full, bt709, [r, g, b]);
                            let back = one(full, bt709, y, cb, cr);
                            for c in 0..3 {
                                worst = worst.max(back[c].abs_diff([r, g, b][c]));
                            }
                        }
                    }
                }
                assert!(worst <= 2, "full={full} bt709={bt709}: round trip off by {worst}");
            }
        }
    }

    #[test]
    fn chroma_is_nearest_neighbour_with_strides() {
        // 4x2 picture, 4:2:0: two chroma samples per row pair; padded strides.
        let ys = [126u8, 126, 126, 126, 0, 0, 126, 126, 126, 126, 0, 0];
        let u = [128u8, 128, 0];
        let v = [128u8, 240, 0];
        let mut out = [0u8; 4 * 2 * 3];
        yuv_to_rgb(false, false, 4, 2, &ys, 6, &u, 3, &v, 3, (1, 1), &mut out);
        for row in 0..2 {
            for x in 0..4 {
                let p = &out[(row * 4 + x) * 3..(row * 4 + x) * 3 + 3];
                if x < 2 {
                    assert_eq!(p, [128, 128, 128], "{row},{x}");
                } else {
                    assert!(p[0] == 255 && p[1] < 128 && p[2] == 128, "{row},{x}: {p:?}");
                }
            }
        }
    }
}
