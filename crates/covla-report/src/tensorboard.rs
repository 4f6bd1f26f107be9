//! TensorBoard event files: scalars written without TensorFlow, protobuf or a TensorBoard crate.
//!
//! A file is a sequence of TFRecords (u64 LE length, masked CRC32C of the length bytes, the
//! data, masked CRC32C of the data), each holding one serialised `tensorboard.Event`. The first
//! event carries only `wall_time` and `file_version = "brain.Event:2"`; every later one carries
//! `wall_time`, `step` and a `Summary` of `simple_value` scalars. Only the handful of protobuf
//! fields needed are encoded by hand:
//!
//! ```text
//! Event   { double wall_time = 1; int64 step = 2; string file_version = 3; Summary summary = 5; }
//! Summary { repeated Value value = 1; }
//! Value   { string tag = 1; float simple_value = 2; }
//! ```
//!
//! Manual check against TensorBoard itself (not part of the tests, it needs Python's
//! `tensorboard` package; `tests/data/tb_golden.tfevents` was framed by TensorBoard's own
//! `RecordWriter` and is compared byte for byte in the tests):
//!
//! ```text
//! python -c "import sys; from tensorboard.backend.event_processing.event_accumulator import \
//!   EventAccumulator as A; a = A(sys.argv[1]); a.Reload(); \
//!   [print(t, [(s.step, s.value) for s in a.Scalars(t)]) for t in a.Tags()['scalars']]" LOGDIR
//! ```

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// Errors while writing or reading an event file.
#[derive(Debug, thiserror::Error)]
pub enum EventError {
    /// A file operation failed.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// Underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A step does not fit the protobuf's int64.
    #[error("step {0} does not fit in an int64")]
    StepOverflow(u64),
    /// The file is not a valid event file.
    #[error("{path}: record at byte {offset}: {message}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// Byte offset of the record's start.
        offset: usize,
        /// What is wrong.
        message: String,
    },
}

/// One scalar read back from an event file.
#[derive(Debug, Clone, PartialEq)]
pub struct ScalarEvent {
    /// The event's step.
    pub step: i64,
    /// Seconds since the Unix epoch when the event was written.
    pub wall_time: f64,
    /// Series name.
    pub tag: String,
    /// The value (TensorBoard stores scalars as f32).
    pub value: f32,
}

/// Appends scalar events to one TensorBoard event file.
#[derive(Debug)]
pub struct EventWriter {
    path: PathBuf,
    out: BufWriter<File>,
}

impl EventWriter {
    /// Creates `log_dir` if needed and a new `events.out.tfevents.<unix_secs>.<host>` in it.
    pub fn create(log_dir: &Path) -> Result<Self, EventError> {
        std::fs::create_dir_all(log_dir)
            .map_err(|source| EventError::Io { path: log_dir.to_path_buf(), source })?;
        let wall = now();
        // Truncation to whole seconds is the file-name convention; sub-second order is in events.
        let base = format!("events.out.tfevents.{}.{}", wall as u64, hostname());
        let (path, file) = create_unique(log_dir, &base)?;
        let mut writer = Self { path, out: BufWriter::new(file) };
        writer.write_record(&encode_file_version(wall))?;
        writer.flush()?;
        Ok(writer)
    }

    /// The event file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes one scalar at `step`, stamped with the current time (narrowed to f32).
    pub fn add_scalar(&mut self, tag: &str, value: f64, step: u64) -> Result<(), EventError> {
        self.add_scalars(step, &[(tag, value)])
    }

    /// Writes one event holding several scalars at `step` (values narrowed to f32).
    pub fn add_scalars(&mut self, step: u64, values: &[(&str, f64)]) -> Result<(), EventError> {
        let step = i64::try_from(step).map_err(|_| EventError::StepOverflow(step))?;
        let narrowed: Vec<(&str, f32)> = values.iter().map(|&(t, v)| (t, v as f32)).collect();
        self.write_record(&encode_scalar_event(now(), step, &narrowed))
    }

    /// Pushes buffered events to the file so a running TensorBoard sees them.
    pub fn flush(&mut self) -> Result<(), EventError> {
        self.out.flush().map_err(|source| EventError::Io { path: self.path.clone(), source })
    }

    fn write_record(&mut self, data: &[u8]) -> Result<(), EventError> {
        let framed = frame_record(data);
        self.out
            .write_all(&framed)
            .map_err(|source| EventError::Io { path: self.path.clone(), source })
    }
}

impl Drop for EventWriter {
    fn drop(&mut self) {
        // Best effort: a caller that cares about the error calls flush() itself.
        let _ = self.out.flush();
    }
}

/// Reads every scalar (`simple_value`) from an event file, verifying both CRCs of each record.
pub fn read_events(path: &Path) -> Result<Vec<ScalarEvent>, EventError> {
    let bytes = std::fs::read(path)
        .map_err(|source| EventError::Io { path: path.to_path_buf(), source })?;
    let corrupt =
        |offset, message: String| EventError::Corrupt { path: path.to_path_buf(), offset, message };
    let mut out = Vec::new();
    let mut pos = 0;
    while pos < bytes.len() {
        let start = pos;
        let header =
            bytes.get(pos..pos + 12).ok_or_else(|| corrupt(start, "truncated header".into()))?;
        let (len_bytes, len_crc) = header.split_at(8);
        if masked_crc32c(len_bytes) != le_u32(len_crc) {
            return Err(corrupt(start, "length CRC mismatch".into()));
        }
        let len = usize::try_from(u64::from_le_bytes(fixed(len_bytes)))
            .map_err(|_| corrupt(start, "length does not fit in memory".into()))?;
        pos += 12;
        let end = pos
            .checked_add(len)
            .filter(|&e| e + 4 <= bytes.len())
            .ok_or_else(|| corrupt(start, format!("truncated data (length {len})")))?;
        let data = &bytes[pos..end];
        if masked_crc32c(data) != le_u32(&bytes[end..end + 4]) {
            return Err(corrupt(start, "data CRC mismatch".into()));
        }
        decode_event(data, &mut out).map_err(|m| corrupt(start, m))?;
        pos = end + 4;
    }
    Ok(out)
}

fn now() -> f64 {
    // A clock before 1970 is a broken machine; 0 keeps the file readable rather than failing.
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// The host name, reduced to file-name-safe characters, or "covla" when there is none.
fn hostname() -> String {
    let raw = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .or_else(|_| std::fs::read_to_string("/etc/hostname"))
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .or_else(|| std::env::var("COMPUTERNAME").ok())
        .unwrap_or_default();
    let clean: String = raw
        .trim()
        .chars()
        .filter(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
        .collect();
    if clean.is_empty() { "covla".into() } else { clean }
}

/// Opens `base` in `dir` exclusively; two writers started in the same second get `.1`, `.2`, ...
/// (TensorBoard picks up any file whose name contains "tfevents").
fn create_unique(dir: &Path, base: &str) -> Result<(PathBuf, File), EventError> {
    let mut n = 0u32;
    loop {
        let name = if n == 0 { base.to_string() } else { format!("{base}.{n}") };
        let path = dir.join(name);
        match OpenOptions::new().write(true).create_new(true).open(&path) {
            Ok(file) => return Ok((path, file)),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && n < 1000 => n += 1,
            Err(source) => return Err(EventError::Io { path, source }),
        }
    }
}

// ---- CRC32C (Castagnoli, reflected polynomial 0x82F63B78) ----

const CRC_TABLE: [u32; 256] = {
    let mut table = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 { (c >> 1) ^ 0x82F6_3B78 } else { c >> 1 };
            k += 1;
        }
        table[i] = c;
        i += 1;
    }
    table
};

/// CRC32C of `data`.
pub fn crc32c(data: &[u8]) -> u32 {
    !data.iter().fold(!0u32, |c, &b| CRC_TABLE[((c ^ u32::from(b)) & 0xff) as usize] ^ (c >> 8))
}

/// TFRecord's masked CRC32C: a CRC stored next to data containing CRCs would otherwise be weak.
pub fn masked_crc32c(data: &[u8]) -> u32 {
    let crc = crc32c(data);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

// ---- TFRecord framing and protobuf encoding ----

fn frame_record(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc32c(data).to_le_bytes());
    out
}

fn put_varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn put_bytes(out: &mut Vec<u8>, field: u32, bytes: &[u8]) {
    put_varint(out, u64::from(field << 3 | 2));
    put_varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

fn put_wall_time(out: &mut Vec<u8>, wall_time: f64) {
    out.push(1 << 3 | 1);
    out.extend_from_slice(&wall_time.to_le_bytes());
}

fn encode_file_version(wall_time: f64) -> Vec<u8> {
    let mut out = Vec::new();
    put_wall_time(&mut out, wall_time);
    put_bytes(&mut out, 3, b"brain.Event:2");
    out
}

/// One serialised Event (without TFRecord framing) holding `values` at `step`.
fn encode_scalar_event(wall_time: f64, step: i64, values: &[(&str, f32)]) -> Vec<u8> {
    let mut summary = Vec::new();
    for &(tag, value) in values {
        let mut v = Vec::with_capacity(tag.len() + 8);
        put_bytes(&mut v, 1, tag.as_bytes());
        v.push(2 << 3 | 5);
        v.extend_from_slice(&value.to_le_bytes());
        put_bytes(&mut summary, 1, &v);
    }
    let mut out = Vec::with_capacity(summary.len() + 24);
    put_wall_time(&mut out, wall_time);
    out.push(2 << 3);
    // int64 is encoded as the varint of its two's-complement bits.
    put_varint(&mut out, step as u64);
    put_bytes(&mut out, 5, &summary);
    out
}

// ---- decoding ----

fn fixed<const N: usize>(b: &[u8]) -> [u8; N] {
    let mut a = [0u8; N];
    a.copy_from_slice(&b[..N]);
    a
}

fn le_u32(b: &[u8]) -> u32 {
    u32::from_le_bytes(fixed(b))
}

/// A protobuf field's payload, by wire type.
enum Field<'a> {
    Varint(u64),
    Fixed64([u8; 8]),
    Bytes(&'a [u8]),
    Fixed32([u8; 4]),
}

/// Iterates over the fields of one protobuf message.
struct Fields<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Fields<'a> {
    fn new(buf: &'a [u8]) -> Self {
        Self { buf, pos: 0 }
    }

    fn varint(&mut self) -> Result<u64, String> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let b = *self.buf.get(self.pos).ok_or("truncated varint")?;
            self.pos += 1;
            v |= u64::from(b & 0x7f) << shift;
            if b < 0x80 {
                return Ok(v);
            }
        }
        Err("varint longer than 10 bytes".into())
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end =
            self.pos.checked_add(n).filter(|&e| e <= self.buf.len()).ok_or("truncated field")?;
        let s = &self.buf[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn next_field(&mut self) -> Result<Option<(u64, Field<'a>)>, String> {
        if self.pos >= self.buf.len() {
            return Ok(None);
        }
        let key = self.varint()?;
        let field = match key & 7 {
            0 => Field::Varint(self.varint()?),
            1 => Field::Fixed64(fixed(self.take(8)?)),
            2 => {
                let n = usize::try_from(self.varint()?).map_err(|_| "length overflow")?;
                Field::Bytes(self.take(n)?)
            }
            5 => Field::Fixed32(fixed(self.take(4)?)),
            w => return Err(format!("unsupported wire type {w} for field {}", key >> 3)),
        };
        Ok(Some((key >> 3, field)))
    }
}

fn decode_event(data: &[u8], out: &mut Vec<ScalarEvent>) -> Result<(), String> {
    let (mut wall_time, mut step) = (0.0, 0i64);
    let mut values = Vec::new();
    let mut fields = Fields::new(data);
    while let Some((number, field)) = fields.next_field()? {
        match (number, field) {
            (1, Field::Fixed64(b)) => wall_time = f64::from_le_bytes(b),
            // Reinterpreting the varint's bits is how protobuf encodes negative int64s.
            (2, Field::Varint(v)) => step = v as i64,
            (5, Field::Bytes(summary)) => decode_summary(summary, &mut values)?,
            _ => {}
        }
    }
    out.extend(values.into_iter().map(|(tag, value)| ScalarEvent { step, wall_time, tag, value }));
    Ok(())
}

fn decode_summary(data: &[u8], values: &mut Vec<(String, f32)>) -> Result<(), String> {
    let mut fields = Fields::new(data);
    while let Some((number, field)) = fields.next_field()? {
        let (1, Field::Bytes(value)) = (number, field) else { continue };
        let (mut tag, mut simple) = (String::new(), None);
        let mut inner = Fields::new(value);
        while let Some((n, f)) = inner.next_field()? {
            match (n, f) {
                (1, Field::Bytes(t)) => {
                    tag = String::from_utf8(t.to_vec()).map_err(|_| "tag is not UTF-8")?;
                }
                (2, Field::Fixed32(b)) => simple = Some(f32::from_le_bytes(b)),
                _ => {}
            }
        }
        // Values of other kinds (images, histograms, tensors) are not scalars; skip them.
        if let Some(v) = simple {
            values.push((tag, v));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp_dir(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("covla-tb-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    #[test]
    fn crc32c_known_vectors() {
        // The standard check value, and RFC 3720 (iSCSI) appendix B.4 vectors.
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(&[0u8; 32]), 0x8A91_36AA);
        assert_eq!(crc32c(&[0xffu8; 32]), 0x62A8_AB43);
        let inc: Vec<u8> = (0..32).collect();
        assert_eq!(crc32c(&inc), 0x46DD_794E);
        let dec: Vec<u8> = (0..32).rev().collect();
        assert_eq!(crc32c(&dec), 0x113F_DB5C);
        assert_eq!(crc32c(b""), 0);
    }

    #[test]
    fn mask_matches_hand_computation() {
        // crc = 0xE3069283; crc >> 15 = 0x0001C60D; crc << 17 (mod 2^32) = 0x25060000;
        // OR = 0x2507C60D; + 0xA282EAD8 = 0xC78AB0E5 (no carry out of 32 bits).
        assert_eq!(masked_crc32c(b"123456789"), 0xC78A_B0E5);
    }

    #[test]
    fn scalar_event_is_byte_exact() {
        // Event { wall_time: 1.5, step: 3, summary { value { tag: "loss", simple_value: 0.5 } } }
        // Value:   0x0A (field 1, wire 2) 0x04 "loss"         -> 6 bytes
        //          0x15 (field 2, wire 5) 0.5f32 LE = 00 00 00 3F -> 5 bytes; Value = 11 bytes
        // Summary: 0x0A (field 1, wire 2) 0x0B + Value       -> 13 bytes
        // Event:   0x09 (field 1, wire 1) 1.5f64 LE = 00 00 00 00 00 00 F8 3F
        //          0x10 (field 2, wire 0) 0x03
        //          0x2A (field 5, wire 2) 0x0D + Summary      -> 9 + 2 + 15 = 26 bytes
        let expected: &[u8] = &[
            0x09, 0, 0, 0, 0, 0, 0, 0xF8, 0x3F, //
            0x10, 0x03, //
            0x2A, 0x0D, 0x0A, 0x0B, 0x0A, 0x04, b'l', b'o', b's', b's', 0x15, 0, 0, 0, 0x3F,
        ];
        assert_eq!(encode_scalar_event(1.5, 3, &[("loss", 0.5)]), expected);
        // Steps past 127 need a second varint byte: 300 = 0b10_0101100 -> AC 02.
        let e = encode_scalar_event(1.5, 300, &[("loss", 0.5)]);
        assert_eq!(&e[9..12], &[0x10, 0xAC, 0x02]);
    }

    #[test]
    fn matches_tensorboards_own_record_writer() {
        // tests/data/tb_golden.tfevents was written by TensorBoard's RecordWriter from its own
        // Event protos (tests/data/make_tb_golden.py), so this is an independent transcription.
        let golden = include_bytes!("../tests/data/tb_golden.tfevents");
        let mut ours = frame_record(&encode_file_version(1_700_000_000.25));
        ours.extend(frame_record(&encode_scalar_event(1_700_000_001.5, 3, &[("loss", 0.5)])));
        ours.extend(frame_record(&encode_scalar_event(
            1_700_000_002.75,
            300,
            &[("train/loss", -1.25), ("eval/success", 0.875)],
        )));
        assert_eq!(ours, golden.as_slice());
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/tb_golden.tfevents");
        let events = read_events(&path).unwrap();
        let expect = |step, wall_time, tag: &str, value| ScalarEvent {
            step,
            wall_time,
            tag: tag.into(),
            value,
        };
        assert_eq!(
            events,
            vec![
                expect(3, 1_700_000_001.5, "loss", 0.5),
                expect(300, 1_700_000_002.75, "train/loss", -1.25),
                expect(300, 1_700_000_002.75, "eval/success", 0.875),
            ]
        );
    }

    #[test]
    fn framing_matches_hand_layout() {
        let framed = frame_record(b"abc");
        assert_eq!(&framed[..8], &3u64.to_le_bytes());
        assert_eq!(&framed[12..15], b"abc");
        assert_eq!(framed.len(), 8 + 4 + 3 + 4);
        assert_eq!(le_u32(&framed[15..]), masked_crc32c(b"abc"));
    }

    #[test]
    fn writes_and_reads_back() {
        let dir = tmp_dir("rw");
        let mut w = EventWriter::create(&dir).unwrap();
        let name = w.path().file_name().unwrap().to_string_lossy().to_string();
        assert!(name.starts_with("events.out.tfevents."), "{name}");
        w.add_scalar("loss", 0.25, 1).unwrap();
        w.add_scalars(2, &[("loss", 0.125), ("acc", 0.75)]).unwrap();
        w.add_scalar("big_step", -1.0, 1 << 40).unwrap();
        assert!(matches!(w.add_scalar("x", 1.0, u64::MAX), Err(EventError::StepOverflow(_))));
        w.flush().unwrap();
        let path = w.path().to_path_buf();
        let second = EventWriter::create(&dir).unwrap();
        assert_ne!(second.path(), path, "same-second writers must not share a file");
        let events = read_events(&path).unwrap();
        let got: Vec<(i64, &str, f32)> =
            events.iter().map(|e| (e.step, e.tag.as_str(), e.value)).collect();
        assert_eq!(
            got,
            vec![
                (1, "loss", 0.25),
                (2, "loss", 0.125),
                (2, "acc", 0.75),
                (1 << 40, "big_step", -1.0)
            ]
        );
        assert!(events.iter().all(|e| e.wall_time > 1.6e9));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn reader_rejects_corruption() {
        let dir = tmp_dir("bad");
        let mut w = EventWriter::create(&dir).unwrap();
        w.add_scalar("loss", 0.5, 7).unwrap();
        w.flush().unwrap();
        let path = w.path().to_path_buf();
        drop(w);
        let good = std::fs::read(&path).unwrap();
        let bad = dir.join("bad.tfevents");
        // Flip one byte of the last record's payload: the data CRC must catch it.
        let mut flipped = good.clone();
        let at = flipped.len() - 6;
        flipped[at] ^= 1;
        std::fs::write(&bad, &flipped).unwrap();
        let err = read_events(&bad).unwrap_err().to_string();
        assert!(err.contains("data CRC mismatch") && err.contains("bad.tfevents"), "{err}");
        // Corrupt the first length field: the length CRC must catch it.
        let mut len_bad = good.clone();
        len_bad[0] ^= 1;
        std::fs::write(&bad, &len_bad).unwrap();
        assert!(read_events(&bad).unwrap_err().to_string().contains("length CRC"));
        // A crash mid-record leaves a truncated tail.
        std::fs::write(&bad, &good[..good.len() - 2]).unwrap();
        assert!(read_events(&bad).unwrap_err().to_string().contains("truncated"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
