//! YUV to RGB conversion matching FFmpeg's swscale `yuv420p -> rgb24`, which is what LeRobot's
//! decoders (torchcodec, PyAV) return.

/// Which arithmetic turns YUV into RGB.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum YuvToRgb {
    /// FFmpeg swscale's unscaled x86 SIMD path (`yuv2rgb`, 13-bit coefficients, truncating
    /// multiplies, nearest-neighbour chroma). PyAV and torchcodec wheels take this path for
    /// yuv420p with an even height, so it reproduces LeRobot's pixels.
    FfmpegSimd,
    /// The textbook formula in floating point, rounded, nearest-neighbour chroma.
    Plain,
}

/// swscale's `ff_yuv2rgb_coeffs`: (crv, cbu, cgu, cgv) in 1/65536 units, chroma scaled for
/// limited range. Unspecified matrices get BT.601 (swscale's `SWS_CS_DEFAULT`).
const BT601: [i64; 4] = [104597, 132201, 25675, 53279];
const BT709: [i64; 4] = [117489, 138438, 13975, 34925];

fn round_to_i16(f: i64) -> i32 {
    ((f + (1 << 15)) >> 16).clamp(i64::from(i16::MIN), i64::from(i16::MAX)) as i32
}

/// Fixed-point coefficients as `ff_yuv2rgb_c_init_tables` sets them for the SIMD path.
#[derive(Debug, Clone, Copy)]
struct SimdCoeffs {
    y_coeff: i32,
    y_offset: i32,
    vr: i32,
    ub: i32,
    ug: i32,
    vg: i32,
}

fn simd_coeffs(full_range: bool, bt709: bool) -> SimdCoeffs {
    let t = if bt709 { BT709 } else { BT601 };
    let (mut crv, mut cbu, mut cgu, mut cgv) = (t[0], t[1], -t[2], -t[3]);
    let mut cy: i64 = 1 << 16;
    let mut oy: i64 = 0;
    if full_range {
        crv = crv * 224 / 255;
        cbu = cbu * 224 / 255;
        cgu = cgu * 224 / 255;
        cgv = cgv * 224 / 255;
    } else {
        cy = cy * 255 / 219;
        oy = 16 << 16;
    }
    SimdCoeffs {
        y_coeff: round_to_i16(cy * (1 << 13)),
        y_offset: round_to_i16(oy * (1 << 3)),
        vr: round_to_i16(crv * (1 << 13)),
        ub: round_to_i16(cbu * (1 << 13)),
        ug: round_to_i16(cgu * (1 << 13)),
        vg: round_to_i16(cgv * (1 << 13)),
    }
}

/// `pmulhw`: the high 16 bits of a signed 16x16 product.
#[inline]
fn mulhi(a: i32, b: i32) -> i32 {
    (a * b) >> 16
}

/// Converts one picture. Chroma sample of pixel (x, y) is at (x >> sub.0, y >> sub.1).
#[allow(clippy::too_many_arguments)]
pub fn yuv_to_rgb(
    conv: YuvToRgb,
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
    match conv {
        YuvToRgb::FfmpegSimd => {
            let c = simd_coeffs(full_range, bt709);
            for y in 0..height {
                let yrow = &y_plane[y * y_stride..];
                let urow = &u_plane[(y >> sub.1) * u_stride..];
                let vrow = &v_plane[(y >> sub.1) * v_stride..];
                let orow = &mut out[y * width * 3..(y + 1) * width * 3];
                for x in 0..width {
                    let u = (i32::from(urow[x >> sub.0]) << 3) - 0x400;
                    let v = (i32::from(vrow[x >> sub.0]) << 3) - 0x400;
                    let yy = mulhi((i32::from(yrow[x]) << 3) - c.y_offset, c.y_coeff);
                    let r = yy + mulhi(v, c.vr);
                    let g = yy + (mulhi(u, c.ug) + mulhi(v, c.vg));
                    let b = yy + mulhi(u, c.ub);
                    let o = &mut orow[x * 3..x * 3 + 3];
                    o[0] = r.clamp(0, 255) as u8;
                    o[1] = g.clamp(0, 255) as u8;
                    o[2] = b.clamp(0, 255) as u8;
                }
            }
        }
        YuvToRgb::Plain => {
            let t = if bt709 { BT709 } else { BT601 };
            let k = |i: usize| t[i] as f32 / 65536.0;
            let (ys, yo, cs) = if full_range {
                (1.0f32, 0.0f32, 224.0 / 255.0)
            } else {
                (255.0 / 219.0, 16.0, 1.0)
            };
            for y in 0..height {
                for x in 0..width {
                    let yy = (f32::from(y_plane[y * y_stride + x]) - yo) * ys;
                    let ci = (y >> sub.1) * u_stride + (x >> sub.0);
                    let u = (f32::from(u_plane[ci]) - 128.0) * cs;
                    let v =
                        (f32::from(v_plane[(y >> sub.1) * v_stride + (x >> sub.0)]) - 128.0) * cs;
                    let o = &mut out[(y * width + x) * 3..(y * width + x) * 3 + 3];
                    o[0] = (yy + k(0) * v).round().clamp(0.0, 255.0) as u8;
                    o[1] = (yy - k(2) * u - k(3) * v).round().clamp(0.0, 255.0) as u8;
                    o[2] = (yy + k(1) * u).round().clamp(0.0, 255.0) as u8;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn simd_coefficients_match_swscale_bt601_limited() {
        let c = simd_coeffs(false, false);
        assert_eq!(
            (c.y_coeff, c.y_offset, c.vr, c.ub, c.ug, c.vg),
            (9539, 128, 13075, 16525, -3209, -6660)
        );
    }

    #[test]
    fn black_and_white_limited_range() {
        for conv in [YuvToRgb::FfmpegSimd, YuvToRgb::Plain] {
            let mut out = [0u8; 6];
            yuv_to_rgb(
                conv,
                false,
                false,
                2,
                1,
                &[16, 235],
                2,
                &[128],
                1,
                &[128],
                1,
                (1, 1),
                &mut out,
            );
            assert_eq!(out[..3], [0, 0, 0], "{conv:?}");
            assert!(out[3..].iter().all(|&v| v >= 254), "{conv:?} {out:?}");
        }
    }
}
