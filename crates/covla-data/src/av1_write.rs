//! AV1 video writing in pure Rust: RGB frames to BT.601 limited-range yuv420p, encoded by
//! `rav1e` (no assembly, so no `nasm`), muxed by [`crate::mp4_write`].
//!
//! Settings follow LeRobot's defaults where they have a meaning for rav1e: a keyframe at least
//! every `g` = 2 frames and at every episode start, no frame reordering, yuv420p, limited range,
//! no colour matrix (readers then assume BT.601, as FFmpeg does). LeRobot's `crf` 30 is on
//! SVT-AV1's 0..=63 scale; rav1e takes a quantizer index on 0..=255, so crf maps to
//! `round(crf * 255 / 63)`. The bitstream differs from SVT-AV1's; any AV1 decoder reads it.

use std::path::{Path, PathBuf};

use rav1e::prelude::{
    ChromaSampling, Config, Context, EncoderConfig, EncoderStatus, FrameParameters, FrameType,
    FrameTypeOverride, PixelRange, Rational, SpeedSettings,
};

use crate::error::{DataError, Result};
use crate::mp4_write::Mp4Writer;

/// Encoder settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Av1Settings {
    /// GOP length: a keyframe at least every `g` frames (LeRobot: 2).
    pub g: u32,
    /// Constant rate factor on SVT-AV1's 0..=63 scale (LeRobot: 30).
    pub crf: u32,
    /// rav1e speed preset, 0 (slowest) ..= 10 (fastest).
    pub speed: u8,
}

impl Default for Av1Settings {
    fn default() -> Self {
        Self { g: 2, crf: 30, speed: 10 }
    }
}

impl Av1Settings {
    /// rav1e's quantizer index for `crf`.
    pub fn quantizer(&self) -> usize {
        (f64::from(self.crf.min(63)) * 255.0 / 63.0).round() as usize
    }
}

/// Ticks per second of the MP4 track: 1024 per frame, as LeRobot's files (1/10240 at 10 fps).
pub fn timescale(fps: u32) -> u32 {
    1024 * fps
}

/// RGB (HWC u8) to planar yuv420p with the BT.601 studio-swing equations
/// (Kr = 0.299, Kb = 0.114; Y in 16..=235, Cb/Cr in 16..=240). Chroma is the mean of each 2x2
/// block's RGB (edge blocks of odd sizes use the pixels they have).
pub fn rgb_to_yuv420(rgb: &[u8], width: usize, height: usize) -> [Vec<u8>; 3] {
    const KR: f32 = 0.299;
    const KB: f32 = 0.114;
    let luma = |r: f32, g: f32, b: f32| KR * r + (1.0 - KR - KB) * g + KB * b;
    let (cw, ch) = (width.div_ceil(2), height.div_ceil(2));
    let mut y = vec![0u8; width * height];
    let mut u = vec![0u8; cw * ch];
    let mut v = vec![0u8; cw * ch];
    for (i, px) in rgb.chunks_exact(3).enumerate().take(width * height) {
        let (r, g, b) = (f32::from(px[0]), f32::from(px[1]), f32::from(px[2]));
        y[i] = (16.0 + 219.0 / 255.0 * luma(r, g, b)).round().clamp(0.0, 255.0) as u8;
    }
    for cy in 0..ch {
        for cx in 0..cw {
            let (mut r, mut g, mut b, mut n) = (0f32, 0f32, 0f32, 0f32);
            for yy in 2 * cy..(2 * cy + 2).min(height) {
                for xx in 2 * cx..(2 * cx + 2).min(width) {
                    let p = (yy * width + xx) * 3;
                    r += f32::from(rgb[p]);
                    g += f32::from(rgb[p + 1]);
                    b += f32::from(rgb[p + 2]);
                    n += 1.0;
                }
            }
            let (r, g, b) = (r / n, g / n, b / n);
            let l = luma(r, g, b);
            let cb = 128.0 + 224.0 / 255.0 * (b - l) / (2.0 * (1.0 - KB));
            let cr = 128.0 + 224.0 / 255.0 * (r - l) / (2.0 * (1.0 - KR));
            u[cy * cw + cx] = cb.round().clamp(0.0, 255.0) as u8;
            v[cy * cw + cx] = cr.round().clamp(0.0, 255.0) as u8;
        }
    }
    [y, u, v]
}

/// Splits a low-overhead AV1 bitstream into OBUs: (obu_type, bytes of the whole OBU).
fn obus(data: &[u8]) -> Option<Vec<(u8, &[u8])>> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < data.len() {
        let header = data[i];
        let kind = (header >> 3) & 0x0F;
        let ext = header & 0x04 != 0;
        let has_size = header & 0x02 != 0;
        let mut j = i + 1 + usize::from(ext);
        let size = if has_size {
            // leb128
            let mut value = 0usize;
            let mut shift = 0;
            loop {
                let byte = *data.get(j)?;
                j += 1;
                value |= usize::from(byte & 0x7F) << shift;
                if byte & 0x80 == 0 {
                    break;
                }
                shift += 7;
                if shift > 56 {
                    return None;
                }
            }
            value
        } else {
            data.len().checked_sub(j)?
        };
        let end = j.checked_add(size)?;
        out.push((kind, data.get(i..end)?));
        i = end;
    }
    Some(out)
}

const OBU_SEQUENCE_HEADER: u8 = 1;
const OBU_TEMPORAL_DELIMITER: u8 = 2;

/// Writes RGB frames of one camera to an AV1 MP4 file, frame by frame.
pub struct Av1VideoWriter {
    path: PathBuf,
    ctx: Context<u8>,
    mux: Mp4Writer,
    width: usize,
    height: usize,
    sent: u64,
    av1c_head: Vec<u8>,
    has_config_obu: bool,
}

impl std::fmt::Debug for Av1VideoWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Av1VideoWriter")
            .field("path", &self.path)
            .field("frames", &self.sent)
            .finish_non_exhaustive()
    }
}

impl Av1VideoWriter {
    /// Starts `path` for `width x height` frames at `fps`.
    pub fn create(
        path: &Path,
        width: usize,
        height: usize,
        fps: u32,
        settings: Av1Settings,
    ) -> Result<Self> {
        if width == 0 || height == 0 || fps == 0 || settings.g == 0 {
            return Err(DataError::InvalidArgument(format!(
                "{}: cannot encode {width}x{height} at {fps} fps with g = {}",
                path.display(),
                settings.g
            )));
        }
        let enc = EncoderConfig {
            width,
            height,
            time_base: Rational::new(1, u64::from(fps)),
            bit_depth: 8,
            chroma_sampling: ChromaSampling::Cs420,
            pixel_range: PixelRange::Limited,
            min_key_frame_interval: 1,
            max_key_frame_interval: u64::from(settings.g),
            // No reordering: every frame sent comes out as one shown frame, in order.
            low_latency: true,
            quantizer: settings.quantizer(),
            speed_settings: SpeedSettings::from_preset(settings.speed),
            ..EncoderConfig::default()
        };
        let ctx: Context<u8> = Config::new()
            .with_encoder_config(enc)
            .with_threads(1)
            .new_context()
            .map_err(|e| DataError::video(path, format!("rav1e refused the settings: {e}")))?;
        let av1c_head = ctx.container_sequence_header();
        let mux = Mp4Writer::create(path, width, height, timescale(fps), 1024, av1c_head.clone())?;
        Ok(Self {
            path: path.to_path_buf(),
            ctx,
            mux,
            width,
            height,
            sent: 0,
            av1c_head,
            has_config_obu: false,
        })
    }

    /// Frames sent so far.
    pub fn frames(&self) -> u64 {
        self.sent
    }

    /// Encodes one HWC RGB frame; `keyframe` forces a keyframe (e.g. at an episode start).
    pub fn push(&mut self, rgb: &[u8], keyframe: bool) -> Result<()> {
        if rgb.len() != self.width * self.height * 3 {
            return Err(DataError::InvalidArgument(format!(
                "{}: frame of {} bytes, expected {}x{}x3",
                self.path.display(),
                rgb.len(),
                self.width,
                self.height
            )));
        }
        let [y, u, v] = rgb_to_yuv420(rgb, self.width, self.height);
        let cw = self.width.div_ceil(2);
        let mut frame = self.ctx.new_frame();
        frame.planes[0].copy_from_raw_u8(&y, self.width, 1);
        frame.planes[1].copy_from_raw_u8(&u, cw, 1);
        frame.planes[2].copy_from_raw_u8(&v, cw, 1);
        let params = FrameParameters {
            frame_type_override: if keyframe {
                FrameTypeOverride::Key
            } else {
                FrameTypeOverride::No
            },
            ..FrameParameters::default()
        };
        self.ctx
            .send_frame((frame, params))
            .map_err(|e| DataError::video(&self.path, format!("rav1e send_frame: {e}")))?;
        self.sent += 1;
        self.drain()
    }

    fn drain(&mut self) -> Result<()> {
        loop {
            match self.ctx.receive_packet() {
                Ok(packet) => {
                    let expected = self.mux.samples() as u64;
                    if packet.input_frameno != expected {
                        return Err(DataError::video(
                            &self.path,
                            format!(
                                "rav1e returned frame {} where frame {expected} was due",
                                packet.input_frameno
                            ),
                        ));
                    }
                    let parts = obus(&packet.data).ok_or_else(|| {
                        DataError::video(&self.path, "rav1e produced a malformed OBU stream")
                    })?;
                    // ISO BMFF samples carry no temporal delimiters; the first sequence header
                    // also goes into av1C's configOBUs.
                    let mut sample = Vec::with_capacity(packet.data.len());
                    for (kind, bytes) in parts {
                        if kind == OBU_TEMPORAL_DELIMITER {
                            continue;
                        }
                        if kind == OBU_SEQUENCE_HEADER && !self.has_config_obu {
                            let mut av1c = self.av1c_head.clone();
                            av1c.extend_from_slice(bytes);
                            self.mux.set_av1c(av1c);
                            self.has_config_obu = true;
                        }
                        sample.extend_from_slice(bytes);
                    }
                    self.mux.write_sample(&sample, packet.frame_type == FrameType::KEY)?;
                }
                Err(EncoderStatus::Encoded) => continue,
                Err(EncoderStatus::NeedMoreData | EncoderStatus::LimitReached) => return Ok(()),
                Err(e) => {
                    return Err(DataError::video(&self.path, format!("rav1e: {e}")));
                }
            }
        }
    }

    /// Flushes the encoder and closes the MP4; returns its path.
    pub fn finish(mut self) -> Result<PathBuf> {
        self.ctx.flush();
        self.drain()?;
        if self.mux.samples() as u64 != self.sent {
            return Err(DataError::video(
                &self.path,
                format!("{} frames sent but {} encoded", self.sent, self.mux.samples()),
            ));
        }
        self.mux.finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bt601_limited_range_of_primaries() {
        // Studio swing: black 16, white 235, neutral chroma 128; pure red has Cr = 240.
        let px = |r, g, b| rgb_to_yuv420(&[r, g, b], 1, 1);
        assert_eq!(px(0, 0, 0), [vec![16], vec![128], vec![128]]);
        assert_eq!(px(255, 255, 255), [vec![235], vec![128], vec![128]]);
        let red = px(255, 0, 0);
        assert_eq!((red[0][0], red[2][0]), (81, 240));
        assert_eq!(px(0, 0, 255)[1][0], 240);
    }

    #[test]
    fn obu_split_skips_nothing_and_rejects_truncation() {
        // A temporal delimiter (type 2, size 0) then a padding OBU (type 15) of 2 bytes.
        let data = [0x12, 0x00, 0x7A, 0x02, 0xAA, 0xBB];
        let parts = obus(&data).unwrap_or_default();
        assert_eq!(parts.len(), 2);
        assert_eq!(parts[0], (2, &data[..2]));
        assert_eq!(parts[1], (15, &data[2..]));
        assert!(obus(&data[..5]).is_none());
    }
}
