//! A minimal MP4 (ISO BMFF) writer for one AV1 video track, as the AV1-in-ISOBMFF binding
//! describes it: `ftyp`, `mdat` streamed as samples arrive, then `moov` with an `av01` sample
//! entry and its `av1C` box, constant frame duration, sync-sample table, one chunk per sample.
//!
//! (`re_mp4`, the demuxer this crate reads with, has no writer.)

use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use crate::error::{DataError, Result};

/// Builds one box: 32-bit size, four-character type, payload.
fn mp4_box(kind: &[u8; 4], payload: &[u8]) -> Vec<u8> {
    let mut b = Vec::with_capacity(8 + payload.len());
    b.extend_from_slice(&((8 + payload.len()) as u32).to_be_bytes());
    b.extend_from_slice(kind);
    b.extend_from_slice(payload);
    b
}

/// A "full box": version and 24-bit flags before the payload.
fn full_box(kind: &[u8; 4], version: u8, flags: u32, payload: &[u8]) -> Vec<u8> {
    let mut p = Vec::with_capacity(4 + payload.len());
    p.push(version);
    p.extend_from_slice(&flags.to_be_bytes()[1..]);
    p.extend_from_slice(payload);
    mp4_box(kind, &p)
}

fn u16s(v: u16) -> [u8; 2] {
    v.to_be_bytes()
}

fn u32s(v: u32) -> [u8; 4] {
    v.to_be_bytes()
}

/// The identity transformation matrix of `mvhd` and `tkhd` (16.16 and 2.30 fixed point).
const MATRIX: [u32; 9] = [0x0001_0000, 0, 0, 0, 0x0001_0000, 0, 0, 0, 0x4000_0000];

/// Streams AV1 temporal units into an MP4 file; call [`Mp4Writer::finish`] at the end.
pub struct Mp4Writer {
    path: PathBuf,
    file: BufWriter<File>,
    width: u16,
    height: u16,
    timescale: u32,
    frame_duration: u32,
    av1c: Vec<u8>,
    mdat_start: u64,
    offset: u64,
    sizes: Vec<u32>,
    offsets: Vec<u64>,
    sync: Vec<u32>,
}

impl std::fmt::Debug for Mp4Writer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Mp4Writer")
            .field("path", &self.path)
            .field("samples", &self.sizes.len())
            .finish_non_exhaustive()
    }
}

impl Mp4Writer {
    /// Creates `path`; samples last `frame_duration` ticks of `timescale` each. `av1c` is the
    /// `AV1CodecConfigurationRecord` (4 bytes plus optional config OBUs).
    pub fn create(
        path: &Path,
        width: usize,
        height: usize,
        timescale: u32,
        frame_duration: u32,
        av1c: Vec<u8>,
    ) -> Result<Self> {
        let (Ok(w), Ok(h)) = (u16::try_from(width), u16::try_from(height)) else {
            return Err(DataError::InvalidArgument(format!(
                "{}: {width}x{height} is too large for an MP4 track",
                path.display()
            )));
        };
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
        }
        let file = File::create(path).map_err(|e| DataError::io(path, e))?;
        let mut file = BufWriter::new(file);
        let mut ftyp = Vec::new();
        ftyp.extend_from_slice(b"isom");
        ftyp.extend_from_slice(&u32s(0x200));
        for brand in [b"isom", b"iso6", b"av01", b"mp41"] {
            ftyp.extend_from_slice(brand);
        }
        let ftyp = mp4_box(b"ftyp", &ftyp);
        // `mdat` with a 64-bit size (patched in `finish`), so the file may exceed 4 GiB.
        let mut head = ftyp.clone();
        head.extend_from_slice(&u32s(1));
        head.extend_from_slice(b"mdat");
        head.extend_from_slice(&0u64.to_be_bytes());
        file.write_all(&head).map_err(|e| DataError::io(path, e))?;
        let mdat_start = ftyp.len() as u64;
        Ok(Self {
            path: path.to_path_buf(),
            file,
            width: w,
            height: h,
            timescale,
            frame_duration,
            av1c,
            mdat_start,
            offset: head.len() as u64,
            sizes: Vec::new(),
            offsets: Vec::new(),
            sync: Vec::new(),
        })
    }

    /// Sets the codec configuration record (e.g. once the first keyframe shows the sequence
    /// header); takes effect in [`Mp4Writer::finish`].
    pub fn set_av1c(&mut self, av1c: Vec<u8>) {
        self.av1c = av1c;
    }

    /// Samples written so far.
    pub fn samples(&self) -> usize {
        self.sizes.len()
    }

    /// Appends one temporal unit (without temporal delimiter OBUs) in presentation order.
    pub fn write_sample(&mut self, data: &[u8], is_sync: bool) -> Result<()> {
        let size = u32::try_from(data.len()).map_err(|_| {
            DataError::video(&self.path, format!("sample of {} bytes is too large", data.len()))
        })?;
        self.file.write_all(data).map_err(|e| DataError::io(&self.path, e))?;
        self.offsets.push(self.offset);
        self.sizes.push(size);
        if is_sync {
            self.sync.push(self.sizes.len() as u32);
        }
        self.offset += u64::from(size);
        Ok(())
    }

    /// Patches the `mdat` size, writes `moov` and closes the file.
    pub fn finish(mut self) -> Result<PathBuf> {
        let io = |e| DataError::io(&self.path, e);
        let moov = self.moov();
        self.file.write_all(&moov).map_err(io)?;
        let mdat_size = self.offset - self.mdat_start;
        self.file.seek(SeekFrom::Start(self.mdat_start + 8)).map_err(io)?;
        self.file.write_all(&mdat_size.to_be_bytes()).map_err(io)?;
        self.file.flush().map_err(io)?;
        Ok(self.path)
    }

    fn moov(&self) -> Vec<u8> {
        let n = self.sizes.len() as u32;
        let duration = u64::from(n) * u64::from(self.frame_duration);
        // Movie time in milliseconds; the track's own timescale is in `mdhd`.
        let movie_scale = 1000u32;
        let movie_duration =
            (duration * u64::from(movie_scale) / u64::from(self.timescale.max(1))) as u32;
        let mut mvhd = Vec::new();
        mvhd.extend_from_slice(&u32s(0)); // creation time
        mvhd.extend_from_slice(&u32s(0)); // modification time
        mvhd.extend_from_slice(&u32s(movie_scale));
        mvhd.extend_from_slice(&u32s(movie_duration));
        mvhd.extend_from_slice(&u32s(0x0001_0000)); // rate 1.0
        mvhd.extend_from_slice(&u16s(0x0100)); // volume 1.0
        mvhd.extend_from_slice(&[0; 10]);
        MATRIX.iter().for_each(|m| mvhd.extend_from_slice(&u32s(*m)));
        mvhd.extend_from_slice(&[0; 24]); // pre_defined
        mvhd.extend_from_slice(&u32s(2)); // next track id
        let mvhd = full_box(b"mvhd", 0, 0, &mvhd);

        let mut tkhd = Vec::new();
        tkhd.extend_from_slice(&u32s(0));
        tkhd.extend_from_slice(&u32s(0));
        tkhd.extend_from_slice(&u32s(1)); // track id
        tkhd.extend_from_slice(&u32s(0));
        tkhd.extend_from_slice(&u32s(movie_duration));
        tkhd.extend_from_slice(&[0; 8]);
        tkhd.extend_from_slice(&u16s(0)); // layer
        tkhd.extend_from_slice(&u16s(0)); // alternate group
        tkhd.extend_from_slice(&u16s(0)); // volume (video)
        tkhd.extend_from_slice(&u16s(0));
        MATRIX.iter().for_each(|m| tkhd.extend_from_slice(&u32s(*m)));
        tkhd.extend_from_slice(&u32s(u32::from(self.width) << 16));
        tkhd.extend_from_slice(&u32s(u32::from(self.height) << 16));
        // Flags: enabled, in movie, in preview.
        let tkhd = full_box(b"tkhd", 0, 3, &tkhd);

        let mut mdhd = Vec::new();
        mdhd.extend_from_slice(&u32s(0));
        mdhd.extend_from_slice(&u32s(0));
        mdhd.extend_from_slice(&u32s(self.timescale));
        mdhd.extend_from_slice(&u32s(duration as u32));
        mdhd.extend_from_slice(&u16s(0x55C4)); // language "und"
        mdhd.extend_from_slice(&u16s(0));
        let mdhd = full_box(b"mdhd", 0, 0, &mdhd);

        let mut hdlr = Vec::new();
        hdlr.extend_from_slice(&u32s(0));
        hdlr.extend_from_slice(b"vide");
        hdlr.extend_from_slice(&[0; 12]);
        hdlr.extend_from_slice(b"VideoHandler\0");
        let hdlr = full_box(b"hdlr", 0, 0, &hdlr);

        let vmhd = full_box(b"vmhd", 0, 1, &[0; 8]);
        let url = full_box(b"url ", 0, 1, &[]); // flag 1: data in this file
        let mut dref = u32s(1).to_vec();
        dref.extend_from_slice(&url);
        let dinf = mp4_box(b"dinf", &full_box(b"dref", 0, 0, &dref));

        let mut av01 = Vec::new();
        av01.extend_from_slice(&[0; 6]);
        av01.extend_from_slice(&u16s(1)); // data reference index
        av01.extend_from_slice(&[0; 16]);
        av01.extend_from_slice(&u16s(self.width));
        av01.extend_from_slice(&u16s(self.height));
        av01.extend_from_slice(&u32s(0x0048_0000)); // 72 dpi
        av01.extend_from_slice(&u32s(0x0048_0000));
        av01.extend_from_slice(&u32s(0));
        av01.extend_from_slice(&u16s(1)); // frame count
        let mut name = [0u8; 32];
        let label = b"covla AV1";
        name[0] = label.len() as u8;
        name[1..=label.len()].copy_from_slice(label);
        av01.extend_from_slice(&name);
        av01.extend_from_slice(&u16s(0x18)); // depth
        av01.extend_from_slice(&u16s(0xFFFF)); // pre_defined = -1
        av01.extend_from_slice(&mp4_box(b"av1C", &self.av1c));
        let av01 = mp4_box(b"av01", &av01);
        let mut stsd = u32s(1).to_vec();
        stsd.extend_from_slice(&av01);
        let stsd = full_box(b"stsd", 0, 0, &stsd);

        let mut stts = u32s(1).to_vec();
        stts.extend_from_slice(&u32s(n));
        stts.extend_from_slice(&u32s(self.frame_duration));
        let stts = full_box(b"stts", 0, 0, &stts);

        let mut stss = u32s(self.sync.len() as u32).to_vec();
        self.sync.iter().for_each(|s| stss.extend_from_slice(&u32s(*s)));
        let stss = full_box(b"stss", 0, 0, &stss);

        // One sample per chunk keeps the chunk-offset table a plain list of sample offsets.
        let mut stsc = u32s(1).to_vec();
        stsc.extend_from_slice(&u32s(1));
        stsc.extend_from_slice(&u32s(1));
        stsc.extend_from_slice(&u32s(1));
        let stsc = full_box(b"stsc", 0, 0, &stsc);

        let mut stsz = u32s(0).to_vec();
        stsz.extend_from_slice(&u32s(n));
        self.sizes.iter().for_each(|s| stsz.extend_from_slice(&u32s(*s)));
        let stsz = full_box(b"stsz", 0, 0, &stsz);

        let mut co = u32s(n).to_vec();
        let co = if self.offset <= u64::from(u32::MAX) {
            self.offsets.iter().for_each(|o| co.extend_from_slice(&u32s(*o as u32)));
            full_box(b"stco", 0, 0, &co)
        } else {
            self.offsets.iter().for_each(|o| co.extend_from_slice(&o.to_be_bytes()));
            full_box(b"co64", 0, 0, &co)
        };

        let stbl = mp4_box(b"stbl", &[stsd, stts, stss, stsc, stsz, co].concat());
        let minf = mp4_box(b"minf", &[vmhd, dinf, stbl].concat());
        let mdia = mp4_box(b"mdia", &[mdhd, hdlr, minf].concat());
        let trak = mp4_box(b"trak", &[tkhd, mdia].concat());
        mp4_box(b"moov", &[mvhd, trak].concat())
    }
}
