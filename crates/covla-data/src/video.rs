//! MP4 video frames: demux with `re_mp4`, AV1 decode with `re_rav1d`, YUV to RGB by the BT.601 /
//! BT.709 formula ([`crate::yuv`]), frame lookup by timestamp with LeRobot's tolerance rule,
//! keyframe seek and a bounded frame cache.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard};

use crate::error::{DataError, Result};
use crate::yuv::yuv_to_rgb;

/// One decoded frame, RGB u8 in HWC order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbFrame {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `height * width * 3` bytes.
    pub data: Vec<u8>,
}

/// The codec of a video track.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Codec {
    /// AV1, decoded in pure Rust.
    Av1,
    /// H.264 / AVC.
    H264,
    /// H.265 / HEVC.
    H265,
    /// Anything else.
    Other,
}

#[derive(Debug, Clone, Copy)]
struct SampleInfo {
    offset: u64,
    size: u64,
    is_sync: bool,
    cts: i64,
    duration: u64,
}

/// Bounds on a track's frame size and sample timestamps, checked before anything is sized or
/// summed from them: sides up to [`crate::meta::MAX_FRAME_SIDE`], timestamps and durations
/// within 2^53 ticks (they are used as f64 seconds and summed, which must neither lose
/// precision nor overflow).
fn check_track(path: &Path, width: usize, height: usize, samples: &[SampleInfo]) -> Result<()> {
    let side = crate::meta::MAX_FRAME_SIDE;
    if width > side || height > side {
        return Err(DataError::video(
            path,
            format!("{width}x{height} frames exceed {side} pixels a side"),
        ));
    }
    const MAX_TICKS: i64 = 1 << 53;
    for (i, s) in samples.iter().enumerate() {
        if !(-MAX_TICKS..=MAX_TICKS).contains(&s.cts) || s.duration > MAX_TICKS as u64 {
            return Err(DataError::video(
                path,
                format!(
                    "sample {i} has timestamp {} and duration {} (ticks), beyond 2^53",
                    s.cts, s.duration
                ),
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod bound_tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn crafted_sizes_and_timestamps_are_refused() {
        let p = Path::new("videos/cam/file-000.mp4");
        let s = |cts: i64, duration: u64| SampleInfo {
            offset: 0,
            size: 1,
            is_sync: true,
            cts,
            duration,
        };
        assert!(check_track(p, 64, 64, &[s(0, 512), s(512, 512)]).is_ok());
        let e = check_track(p, 65535, 65535, &[s(0, 1)]).unwrap_err().to_string();
        assert!(e.contains("65535x65535") && e.contains("file-000.mp4"), "{e}");
        for bad in [s(i64::MAX, 1), s(i64::MIN, 1), s(0, u64::MAX)] {
            let e = check_track(p, 64, 64, &[s(0, 1), bad]).unwrap_err().to_string();
            assert!(e.contains("sample 1") && e.contains("2^53"), "{e}");
        }
    }

    /// Finds box `kind`'s payload offset in `bytes` (a plain scan: the fixture is small).
    fn find_box(bytes: &[u8], kind: &[u8; 4]) -> usize {
        bytes.windows(4).position(|w| w == kind).unwrap() + 4
    }

    /// The reproduced crash: `covla dataset frames` on a file whose `stsz` says every sample
    /// has one size and that there are 2^32 − 1 of them aborted with "memory allocation of
    /// 3758096384 bytes failed" inside the demuxer. Now each sample table is checked against
    /// its box before the demuxer reads it; so are runs of `stts` adding up past the bound.
    #[test]
    fn sample_tables_larger_than_their_boxes_are_refused_before_the_demuxer_allocates() {
        let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join(
            "tests/data/lerobot_v30_video/videos/observation.images.front/chunk-000/file-000.mp4",
        );
        let good = std::fs::read(&fixture).unwrap();
        let dir = std::env::temp_dir().join(format!("covla-stsz-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        assert!(VideoIndex::open(&fixture, 0).is_ok());
        let patched = |f: &dyn Fn(&mut Vec<u8>)| {
            let mut b = good.clone();
            f(&mut b);
            let p = dir.join("crafted.mp4");
            std::fs::write(&p, &b).unwrap();
            VideoIndex::open(&p, 1).unwrap_err().to_string()
        };
        let e = patched(&|b| {
            let at = find_box(b, b"stsz");
            b[at + 4..at + 8].copy_from_slice(&100u32.to_be_bytes());
            b[at + 8..at + 12].copy_from_slice(&u32::MAX.to_be_bytes());
        });
        assert!(e.contains("`stsz`") && e.contains("4294967295 samples"), "{e}");
        let e = patched(&|b| {
            let at = find_box(b, b"stts");
            // The first run's sample count.
            b[at + 8..at + 12].copy_from_slice(&u32::MAX.to_be_bytes());
        });
        assert!(e.contains("`stts`") && e.contains("more than"), "{e}");
        let e = patched(&|b| {
            let at = find_box(b, b"stco");
            b[at + 4..at + 8].copy_from_slice(&u32::MAX.to_be_bytes());
        });
        assert!(e.contains("`stco`") && e.contains("entries"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

/// Boxes whose payload is a sequence of boxes, with the bytes before the first child.
fn container(kind: &[u8; 4]) -> Option<u64> {
    match kind {
        b"moov" | b"trak" | b"mdia" | b"minf" | b"stbl" | b"edts" | b"dinf" | b"udta" | b"mvex"
        | b"moof" | b"traf" | b"mfra" => Some(0),
        // Version and flags, then the entry count.
        b"stsd" | b"dref" => Some(8),
        // A visual sample entry: 78 bytes of fields, then its configuration boxes.
        b"av01" | b"avc1" | b"avc3" | b"hev1" | b"hvc1" => Some(78),
        _ => None,
    }
}

/// Deepest box nesting accepted (real files nest 7 deep).
const MAX_BOX_DEPTH: usize = 16;

/// Most samples one track may declare (2^24: over 150 hours at 30 fps). The demuxer builds a
/// record per declared sample before covla sees the track, so a count is bounded here first.
pub const MAX_TRACK_SAMPLES: u64 = 1 << 24;

/// Checks a sample table's counts against its box before the demuxer allocates by them:
/// `stsz`/`stz2` (a sample count that, with a constant sample size, no table backs: 2^32 − 1
/// of them made re_mp4 ask for 256 GiB), `stts`/`ctts` (runs whose sample counts add up),
/// `stsc` (samples per chunk), and the entry counts of `stco`, `co64` and `stss`, each of
/// which must fit in the box. Tables are read in 64 KiB pieces, whatever they declare.
fn check_table(file: &mut File, path: &Path, kind: &[u8; 4], start: u64, len: u64) -> Result<()> {
    use std::io::{Read, Seek, SeekFrom};
    // (bytes before the entries, bytes per entry, which u32 of an entry counts samples).
    let (head, entry, counted): (u64, u64, Option<usize>) = match kind {
        b"stsz" | b"stz2" => (12, 0, None),
        b"stts" | b"ctts" => (8, 8, Some(0)),
        b"stsc" => (8, 12, Some(1)),
        b"stco" | b"stss" => (8, 4, None),
        b"co64" => (8, 8, None),
        _ => return Ok(()),
    };
    let name = String::from_utf8_lossy(kind).to_string();
    let bad = |m: String| DataError::video(path, format!("malformed MP4: box `{name}` {m}"));
    if len < head {
        return Err(bad(format!("has {len} bytes, its fields need {head}")));
    }
    let mut fields = [0u8; 12];
    file.seek(SeekFrom::Start(start)).map_err(|e| DataError::io(path, e))?;
    file.read_exact(&mut fields[..head as usize]).map_err(|e| DataError::io(path, e))?;
    let word = |i: usize| {
        u64::from(u32::from_be_bytes([fields[i], fields[i + 1], fields[i + 2], fields[i + 3]]))
    };
    if matches!(kind, b"stsz" | b"stz2") {
        let count = word(8);
        if count > MAX_TRACK_SAMPLES {
            return Err(bad(format!("declares {count} samples, more than {MAX_TRACK_SAMPLES}")));
        }
        // stsz: a size per sample unless all share one; stz2: field_size bits per sample.
        let table = if kind == b"stsz" {
            if word(4) == 0 { count * 4 } else { 0 }
        } else {
            (count * (word(4) & 0xff)).div_ceil(8)
        };
        if head + table > len {
            return Err(bad(format!("declares {count} samples; its {len} bytes hold fewer")));
        }
        return Ok(());
    }
    let entries = word(4);
    if head + entries * entry > len {
        return Err(bad(format!("declares {entries} entries; its {len} bytes hold fewer")));
    }
    let Some(at) = counted else { return Ok(()) };
    let mut samples = 0u64;
    let mut piece = vec![0u8; (entry as usize) * 8192];
    let mut left = entries;
    while left > 0 {
        let n = left.min(8192);
        let bytes = &mut piece[..(n * entry) as usize];
        file.read_exact(bytes).map_err(|e| DataError::io(path, e))?;
        for e in bytes.chunks_exact(entry as usize) {
            let c = u64::from(u32::from_be_bytes([
                e[at * 4],
                e[at * 4 + 1],
                e[at * 4 + 2],
                e[at * 4 + 3],
            ]));
            // stsc's samples per chunk repeat over chunks, so each is bounded; stts and
            // ctts runs add up to the track's samples.
            samples = if kind == b"stsc" { samples.max(c) } else { samples + c };
        }
        if samples > MAX_TRACK_SAMPLES {
            return Err(bad(format!("counts more than {MAX_TRACK_SAMPLES} samples")));
        }
        left -= n;
    }
    Ok(())
}

/// Walks the ISO-BMFF box tree of a file before the demuxer does: every box header must be
/// complete, at least its own length and inside its parent (size 0, "to the end of the file",
/// only at the top level), and nesting bounded. The demuxer loops forever on a child box of
/// size 0 or smaller than its header (found by `tests/fuzz.rs`); this refuses such files with
/// an error naming the box instead.
fn check_box_tree(file: &mut File, path: &Path, len: u64) -> Result<()> {
    use std::io::{Read, Seek, SeekFrom};
    let bad = |m: String| DataError::video(path, format!("malformed MP4: {m}"));
    // (start, end, depth) of box sequences still to walk.
    let mut todo = vec![(0u64, len, 0usize)];
    let mut boxes = 0usize;
    while let Some((mut at, end, depth)) = todo.pop() {
        while at < end {
            boxes += 1;
            if boxes > 1 << 20 {
                return Err(bad("more than 2^20 boxes".into()));
            }
            if end - at < 8 {
                return Err(bad(format!("{} trailing bytes at offset {at}", end - at)));
            }
            let mut head = [0u8; 16];
            file.seek(SeekFrom::Start(at)).map_err(|e| DataError::io(path, e))?;
            let take = (end - at).min(16) as usize;
            file.read_exact(&mut head[..take]).map_err(|e| DataError::io(path, e))?;
            let kind: [u8; 4] = [head[4], head[5], head[6], head[7]];
            let name = String::from_utf8_lossy(&kind).to_string();
            let (size, header) = match u32::from_be_bytes([head[0], head[1], head[2], head[3]]) {
                0 if depth == 0 => (end - at, 8),
                0 => return Err(bad(format!("box `{name}` at offset {at} has size 0"))),
                1 => {
                    if take < 16 {
                        return Err(bad(format!("box `{name}` at offset {at} is cut short")));
                    }
                    let mut b = [0u8; 8];
                    b.copy_from_slice(&head[8..16]);
                    (u64::from_be_bytes(b), 16)
                }
                n => (u64::from(n), 8),
            };
            if size < header || size > end - at {
                return Err(bad(format!(
                    "box `{name}` at offset {at} declares {size} bytes; {} are left in its parent",
                    end - at
                )));
            }
            check_table(file, path, &kind, at + header, size - header)?;
            if let Some(skip) = container(&kind) {
                if depth + 1 > MAX_BOX_DEPTH {
                    return Err(bad(format!("boxes nest deeper than {MAX_BOX_DEPTH}")));
                }
                let first = at + header + skip;
                if first > at + size {
                    return Err(bad(format!("box `{name}` at offset {at} is too short")));
                }
                todo.push((first, at + size, depth + 1));
            }
            at += size;
        }
    }
    Ok(())
}

/// The sample table of one video file, parsed once and shared.
#[derive(Debug)]
pub struct VideoIndex {
    path: PathBuf,
    id: u64,
    codec: Codec,
    codec_string: String,
    /// Frame width.
    pub width: usize,
    /// Frame height.
    pub height: usize,
    timescale: u64,
    samples: Vec<SampleInfo>,
    /// Display index to decode index.
    display: Vec<usize>,
    /// Last sync sample at or before each decode index.
    keyframe_of: Vec<usize>,
    cts_to_display: HashMap<i64, usize>,
    average_fps: f64,
}

fn guard<T>(path: &Path, what: &str, f: impl FnOnce() -> Result<T>) -> Result<T> {
    // The demuxer and decoder must turn malformed files into errors, never take the process down.
    catch_unwind(AssertUnwindSafe(f)).unwrap_or_else(|_| {
        Err(DataError::video(path, format!("{what} panicked on malformed input")))
    })
}

impl VideoIndex {
    fn open(path: &Path, id: u64) -> Result<Self> {
        let file = File::open(path).map_err(|e| {
            if e.kind() == std::io::ErrorKind::NotFound {
                DataError::MissingFile { path: path.to_path_buf(), what: "video file".into() }
            } else {
                DataError::io(path, e)
            }
        })?;
        let size = file.metadata().map_err(|e| DataError::io(path, e))?.len();
        let mut file = file;
        check_box_tree(&mut file, path, size)?;
        std::io::Seek::rewind(&mut file).map_err(|e| DataError::io(path, e))?;
        let mp4 = guard(path, "MP4 demuxer", || {
            re_mp4::Mp4::read(BufReader::new(file), size)
                .map_err(|e| DataError::video(path, format!("cannot demux MP4: {e}")))
        })?;
        let track = mp4
            .tracks()
            .values()
            .find(|t| t.kind == Some(re_mp4::TrackKind::Video))
            .ok_or_else(|| DataError::video(path, "no video track"))?;
        let (codec, codec_string) = guard(path, "MP4 demuxer", || {
            let contents = &track.trak(&mp4).mdia.minf.stbl.stsd.contents;
            let codec = match contents {
                re_mp4::StsdBoxContent::Av01(_) => Codec::Av1,
                re_mp4::StsdBoxContent::Avc1(_) => Codec::H264,
                re_mp4::StsdBoxContent::Hev1(_) | re_mp4::StsdBoxContent::Hvc1(_) => Codec::H265,
                _ => Codec::Other,
            };
            Ok((codec, contents.codec_string().unwrap_or_else(|| "unknown".to_string())))
        })?;
        if track.timescale == 0 {
            return Err(DataError::video(path, "video track has timescale 0"));
        }
        let samples: Vec<SampleInfo> = track
            .samples
            .iter()
            .map(|s| SampleInfo {
                offset: s.offset,
                size: s.size,
                is_sync: s.is_sync,
                cts: s.composition_timestamp,
                duration: s.duration,
            })
            .collect();
        if samples.is_empty() {
            return Err(DataError::video(path, "video track has no samples"));
        }
        check_track(path, usize::from(track.width), usize::from(track.height), &samples)?;
        for (i, s) in samples.iter().enumerate() {
            if s.offset.saturating_add(s.size) > size {
                return Err(DataError::video(
                    path,
                    format!(
                        "truncated file: sample {i} ends at byte {} but the file has {size} bytes",
                        s.offset + s.size
                    ),
                ));
            }
        }
        let mut display: Vec<usize> = (0..samples.len()).collect();
        display.sort_by_key(|&d| samples[d].cts);
        let mut keyframe_of = Vec::with_capacity(samples.len());
        let mut last_key: Option<usize> = None;
        for (d, s) in samples.iter().enumerate() {
            if s.is_sync {
                last_key = Some(d);
            }
            // A stream that does not start with a sync sample is decoded from its first sample.
            keyframe_of.push(last_key.unwrap_or(0));
        }
        let cts_to_display =
            display.iter().enumerate().map(|(t, &d)| (samples[d].cts, t)).collect();
        let first = samples[display[0]].cts;
        let last = &samples[display[samples.len() - 1]];
        let span = (last.cts + last.duration as i64 - first) as f64 / track.timescale as f64;
        let average_fps = if span > 0.0 { samples.len() as f64 / span } else { 0.0 };
        Ok(Self {
            path: path.to_path_buf(),
            id,
            codec,
            codec_string,
            width: usize::from(track.width),
            height: usize::from(track.height),
            timescale: track.timescale,
            samples,
            display,
            keyframe_of,
            cts_to_display,
            average_fps,
        })
    }

    /// Number of frames.
    pub fn num_frames(&self) -> usize {
        self.samples.len()
    }

    /// Frames per second, as frame count over duration (torchcodec's `average_fps`).
    pub fn average_fps(&self) -> f64 {
        self.average_fps
    }

    /// Presentation time of display frame `t`, in seconds.
    pub fn pts_seconds(&self, t: usize) -> f64 {
        self.samples[self.display[t]].cts as f64 / self.timescale as f64
    }

    /// The codec of the track.
    pub fn codec(&self) -> Codec {
        self.codec
    }

    /// LeRobot's lookup: frame `round(ts * average_fps)`, accepted when its pts is within
    /// `tolerance_s` of `ts` (compared in float32, as torch does).
    pub fn frame_for_timestamp(&self, ts: f64, tolerance_s: f64) -> Result<usize> {
        let n = self.num_frames();
        let guess = round_half_even(ts * self.average_fps);
        let err = |closest: usize| DataError::FrameTimestamp {
            path: self.path.clone(),
            query_s: ts,
            closest_s: self.pts_seconds(closest),
            tolerance_s,
            num_frames: n,
        };
        if !guess.is_finite() || guess < 0.0 || guess >= n as f64 {
            let closest = if guess.is_finite() && guess > 0.0 { n - 1 } else { 0 };
            return Err(err(closest));
        }
        let t = guess as usize;
        let dist = ((self.pts_seconds(t) as f32) - (ts as f32)).abs();
        if f64::from(dist) < tolerance_s { Ok(t) } else { Err(err(t)) }
    }
}

/// Python's `round`: halves go to the even neighbour.
pub fn round_half_even(x: f64) -> f64 {
    let r = x.round();
    if (x - x.trunc()).abs() == 0.5 { 2.0 * (x / 2.0).round() } else { r }
}

/// A live AV1 decoder positioned in one file.
struct Av1Stream {
    index: Arc<VideoIndex>,
    file: File,
    decoder: re_rav1d::Decoder,
    /// Next decode index to send; `None` after a flush.
    next: Option<usize>,
}

impl Av1Stream {
    fn new(index: Arc<VideoIndex>) -> Result<Self> {
        let file = File::open(&index.path).map_err(|e| DataError::io(&index.path, e))?;
        let mut settings = re_rav1d::Settings::new();
        // One thread and no frame delay: a picture comes out per sample sent, and parallelism
        // comes from the sampler's worker threads instead.
        settings.set_n_threads(1);
        settings.set_max_frame_delay(1);
        // The track's checked size bounds every frame (a crafted sequence header could ask
        // for 65536 x 65536 pictures); a larger frame is a decode error.
        let pixels = (index.width * index.height).max(1);
        settings.set_frame_size_limit(u32::try_from(pixels).unwrap_or(u32::MAX));
        let decoder = re_rav1d::Decoder::with_settings(&settings)
            .map_err(|e| DataError::video(&index.path, format!("cannot start AV1 decoder: {e}")))?;
        Ok(Self { index, file, decoder, next: None })
    }

    fn read_sample(&mut self, d: usize) -> Result<Vec<u8>> {
        let s = self.index.samples[d];
        let mut buf = vec![0u8; s.size as usize];
        self.file
            .seek(SeekFrom::Start(s.offset))
            .and_then(|_| self.file.read_exact(&mut buf))
            .map_err(|e| DataError::io(&self.index.path, e))?;
        Ok(buf)
    }

    /// Decodes until display frame `t` comes out; every picture on the way goes to `sink`.
    fn decode_to(&mut self, t: usize, sink: &mut dyn FnMut(usize, RgbFrame)) -> Result<RgbFrame> {
        let path = self.index.path.clone();
        let d = self.index.display[t];
        let key = self.index.keyframe_of[d];
        let start = match self.next {
            Some(n) if n >= key && n <= d => n,
            _ => {
                self.decoder.flush();
                key
            }
        };
        let mut found: Option<RgbFrame> = None;
        let mut i = start;
        let verr = |e: re_rav1d::Error, i: usize| {
            DataError::video(&path, format!("AV1 decode error at sample {i}: {e}"))
        };
        while found.is_none() {
            if i >= self.index.samples.len() {
                break;
            }
            let data = self.read_sample(i)?;
            let cts = self.index.samples[i].cts;
            match self.decoder.send_data(data, None, Some(cts), None) {
                Ok(()) => {}
                Err(e) if e.is_again() => loop {
                    self.drain(t, &mut found, sink)?;
                    match self.decoder.send_pending_data() {
                        Ok(()) => break,
                        Err(e) if e.is_again() => continue,
                        Err(e) => return Err(verr(e, i)),
                    }
                },
                Err(e) => return Err(verr(e, i)),
            }
            self.drain(t, &mut found, sink)?;
            i += 1;
            self.next = Some(i);
        }
        found.ok_or_else(|| {
            DataError::video(&path, format!("decoder produced no picture for frame {t}"))
        })
    }

    fn drain(
        &mut self,
        target: usize,
        found: &mut Option<RgbFrame>,
        sink: &mut dyn FnMut(usize, RgbFrame),
    ) -> Result<()> {
        loop {
            match self.decoder.get_picture() {
                Ok(pic) => {
                    let t = pic
                        .timestamp()
                        .and_then(|ts| self.index.cts_to_display.get(&ts).copied())
                        .ok_or_else(|| {
                            DataError::video(
                                &self.index.path,
                                "decoded picture has an unknown timestamp",
                            )
                        })?;
                    let frame = picture_to_rgb(&self.index, &pic)?;
                    if t == target {
                        *found = Some(frame.clone());
                    }
                    sink(t, frame);
                }
                Err(e) if e.is_again() => return Ok(()),
                Err(e) => {
                    return Err(DataError::video(
                        &self.index.path,
                        format!("AV1 decode error: {e}"),
                    ));
                }
            }
        }
    }
}

fn picture_to_rgb(index: &VideoIndex, pic: &re_rav1d::Picture) -> Result<RgbFrame> {
    use re_rav1d::{PixelLayout, PlanarImageComponent as C};
    if pic.bit_depth() != 8 {
        return Err(DataError::video(
            &index.path,
            format!("{}-bit AV1 is not supported (8-bit only)", pic.bit_depth()),
        ));
    }
    let (w, h) = (pic.width() as usize, pic.height() as usize);
    let (sx, sy) = match pic.pixel_layout() {
        PixelLayout::I420 => (1, 1),
        PixelLayout::I422 => (1, 0),
        PixelLayout::I444 => (0, 0),
        PixelLayout::I400 => (usize::MAX, usize::MAX),
    };
    let y = pic.plane(C::Y);
    let ys = pic.stride(C::Y) as usize;
    let full = pic.color_range() == re_rav1d::pixel::YUVRange::Full;
    let bt709 = pic.matrix_coefficients() == re_rav1d::pixel::MatrixCoefficients::BT709;
    let mut out = vec![0u8; w * h * 3];
    if sx == usize::MAX {
        let grey: Vec<u8> = vec![128; 1];
        yuv_to_rgb(full, bt709, w, h, &y, ys, &grey, 0, &grey, 0, (31, 31), &mut out);
    } else {
        let u = pic.plane(C::U);
        let v = pic.plane(C::V);
        let cs = pic.stride(C::U) as usize;
        yuv_to_rgb(full, bt709, w, h, &y, ys, &u, cs, &v, cs, (sx, sy), &mut out);
    }
    Ok(RgbFrame { width: w, height: h, data: out })
}

/// An LRU of decoded frames bounded in bytes.
struct FrameCache {
    capacity_bytes: usize,
    used_bytes: usize,
    tick: u64,
    map: HashMap<(u64, usize), (Arc<RgbFrame>, u64)>,
    order: BTreeMap<u64, (u64, usize)>,
}

impl FrameCache {
    fn get(&mut self, key: (u64, usize)) -> Option<Arc<RgbFrame>> {
        self.tick += 1;
        let tick = self.tick;
        let (frame, old) = self.map.get_mut(&key)?;
        self.order.remove(old);
        *old = tick;
        self.order.insert(tick, key);
        Some(frame.clone())
    }

    fn put(&mut self, key: (u64, usize), frame: Arc<RgbFrame>) {
        let bytes = frame.data.len();
        if bytes > self.capacity_bytes {
            return;
        }
        self.tick += 1;
        if let Some((old, t)) = self.map.insert(key, (frame, self.tick)) {
            self.order.remove(&t);
            self.used_bytes -= old.data.len();
        }
        self.order.insert(self.tick, key);
        self.used_bytes += bytes;
        while self.used_bytes > self.capacity_bytes {
            let Some((_, k)) = self.order.pop_first() else { break };
            if let Some((f, _)) = self.map.remove(&k) {
                self.used_bytes -= f.data.len();
            }
        }
    }
}

/// Decodes frames of many MP4 files, sharing sample tables, idle decoders and a frame cache.
/// Safe to share between threads.
pub struct VideoReader {
    indexes: Mutex<HashMap<PathBuf, Arc<VideoIndex>>>,
    idle: Mutex<HashMap<u64, Vec<Av1Stream>>>,
    cache: Mutex<FrameCache>,
    max_idle_per_file: usize,
}

impl std::fmt::Debug for VideoReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VideoReader").finish_non_exhaustive()
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic while holding the lock leaves plain data (caches, pools) that stay valid.
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Most frames one `ffmpeg` run decodes ahead (feature `h264`).
#[cfg(feature = "h264")]
const FFMPEG_WINDOW_FRAMES: usize = 64;
/// Most bytes of RGB frames one `ffmpeg` run decodes ahead (feature `h264`).
#[cfg(feature = "h264")]
const FFMPEG_WINDOW_BYTES: usize = 64 << 20;

/// Default frame-cache budget: 256 MiB of RGB frames.
pub const DEFAULT_CACHE_BYTES: usize = 256 << 20;

impl Default for VideoReader {
    fn default() -> Self {
        Self::new(DEFAULT_CACHE_BYTES)
    }
}

impl VideoReader {
    /// A reader whose frame cache holds at most `cache_bytes` of RGB data.
    pub fn new(cache_bytes: usize) -> Self {
        Self {
            indexes: Mutex::new(HashMap::new()),
            idle: Mutex::new(HashMap::new()),
            cache: Mutex::new(FrameCache {
                capacity_bytes: cache_bytes,
                used_bytes: 0,
                tick: 0,
                map: HashMap::new(),
                order: BTreeMap::new(),
            }),
            max_idle_per_file: 4,
        }
    }

    /// Bytes of decoded frames held in the cache now.
    pub fn cached_bytes(&self) -> usize {
        lock(&self.cache).used_bytes
    }

    /// The parsed sample table of `path` (opened once, then shared).
    pub fn index(&self, path: &Path) -> Result<Arc<VideoIndex>> {
        let mut map = lock(&self.indexes);
        if let Some(ix) = map.get(path) {
            return Ok(ix.clone());
        }
        let ix = Arc::new(VideoIndex::open(path, map.len() as u64)?);
        map.insert(path.to_path_buf(), ix.clone());
        Ok(ix)
    }

    /// The frames at `timestamps` (seconds inside the file), found by LeRobot's rule.
    pub fn frames_at(
        &self,
        path: &Path,
        timestamps: &[f64],
        tolerance_s: f64,
    ) -> Result<Vec<Arc<RgbFrame>>> {
        let ix = self.index(path)?;
        let mut out = Vec::with_capacity(timestamps.len());
        for &ts in timestamps {
            let t = ix.frame_for_timestamp(ts, tolerance_s)?;
            out.push(self.frame(&ix, t)?);
        }
        Ok(out)
    }

    /// Display frame `t` of the file.
    pub fn frame(&self, ix: &Arc<VideoIndex>, t: usize) -> Result<Arc<RgbFrame>> {
        if t >= ix.num_frames() {
            return Err(DataError::video(
                &ix.path,
                format!("frame {t} requested but the video has {} frames", ix.num_frames()),
            ));
        }
        if let Some(f) = lock(&self.cache).get((ix.id, t)) {
            return Ok(f);
        }
        match ix.codec {
            Codec::Av1 => self.decode_av1(ix, t),
            // Any codec FFmpeg knows goes through the `ffmpeg` program (feature `h264`).
            Codec::H264 | Codec::H265 | Codec::Other => self.decode_with_ffmpeg(ix, t),
        }
    }

    fn decode_av1(&self, ix: &Arc<VideoIndex>, t: usize) -> Result<Arc<RgbFrame>> {
        let d = ix.display[t];
        let key = ix.keyframe_of[d];
        // Prefer an idle decoder already positioned inside the target's GOP.
        let stream = {
            let mut idle = lock(&self.idle);
            let pool = idle.entry(ix.id).or_default();
            let pos = pool.iter().position(|s| matches!(s.next, Some(n) if n >= key && n <= d));
            match pos {
                Some(p) => Some(pool.swap_remove(p)),
                None => pool.pop(),
            }
        };
        let mut stream = match stream {
            Some(s) => s,
            None => Av1Stream::new(ix.clone())?,
        };
        let result = guard(&ix.path, "AV1 decoder", || {
            let mut sink = |tt: usize, f: RgbFrame| {
                if tt != t {
                    lock(&self.cache).put((ix.id, tt), Arc::new(f));
                }
            };
            stream.decode_to(t, &mut sink)
        });
        match result {
            Ok(frame) => {
                let frame = Arc::new(frame);
                lock(&self.cache).put((ix.id, t), frame.clone());
                let mut idle = lock(&self.idle);
                let pool = idle.entry(ix.id).or_default();
                if pool.len() < self.max_idle_per_file {
                    pool.push(stream);
                }
                Ok(frame)
            }
            // A failed stream may hold pending data; drop it rather than reuse it.
            Err(e) => Err(e),
        }
    }

    #[cfg(feature = "h264")]
    fn decode_with_ffmpeg(&self, ix: &Arc<VideoIndex>, t: usize) -> Result<Arc<RgbFrame>> {
        // One process per window of frames from `t` on: readers move forward through an episode,
        // and a window bounded in bytes keeps a long file from being decoded into memory at once.
        let frame_bytes = (ix.width * ix.height * 3).max(1);
        let window = (FFMPEG_WINDOW_BYTES / frame_bytes).clamp(1, FFMPEG_WINDOW_FRAMES);
        let count = window.min(ix.num_frames() - t);
        let frame_s = if ix.average_fps > 0.0 { 1.0 / ix.average_fps } else { 0.0 };
        let first = ix.pts_seconds(t) - ix.pts_seconds(0);
        let frames = crate::ffmpeg::decode_range(
            &ix.path,
            ix.width,
            ix.height,
            if t == 0 { 0.0 } else { first },
            frame_s,
            Some(count),
        )?;
        if frames.len() != count {
            return Err(DataError::video(
                &ix.path,
                format!(
                    "ffmpeg returned {} frames of `{}` from frame {t} on, expected {count} (the sample table has {})",
                    frames.len(),
                    ix.codec_string,
                    ix.num_frames()
                ),
            ));
        }
        let mut found = None;
        let mut cache = lock(&self.cache);
        for (i, f) in frames.into_iter().enumerate() {
            let f = Arc::new(f);
            if i == 0 {
                found = Some(f.clone());
            }
            cache.put((ix.id, t + i), f);
        }
        found.ok_or_else(|| DataError::video(&ix.path, format!("ffmpeg returned no frame {t}")))
    }

    #[cfg(not(feature = "h264"))]
    fn decode_with_ffmpeg(&self, ix: &Arc<VideoIndex>, _t: usize) -> Result<Arc<RgbFrame>> {
        Err(DataError::UnsupportedCodec {
            path: ix.path.clone(),
            codec: ix.codec_string.clone(),
            hint: "only AV1 is decoded natively; rebuild covla-data with the cargo feature `h264` \
                   (decodes H.264, HEVC and other codecs through the `ffmpeg` program at run \
                   time), or re-encode the dataset to AV1"
                .into(),
        })
    }
}
