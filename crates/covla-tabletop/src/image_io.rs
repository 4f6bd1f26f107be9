//! Dependency-free PNG and animated-GIF writers for observations and rollouts.
//!
//! Both write valid but uncompressed streams (PNG: zlib "stored" blocks; GIF: LZW with a
//! clear code before the code table would grow). Files are a few times larger than a real
//! encoder's, which does not matter for README frames and a handful of rollout GIFs, and it
//! keeps the crate free of image dependencies.

use std::path::Path;

use crate::TabletopError;
use crate::render::Image;

fn crc32_table() -> [u32; 256] {
    let mut t = [0u32; 256];
    for (n, e) in t.iter_mut().enumerate() {
        let mut c = n as u32;
        for _ in 0..8 {
            c = if c & 1 == 1 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
        }
        *e = c;
    }
    t
}

fn crc32(table: &[u32; 256], bytes: &[u8]) -> u32 {
    !bytes.iter().fold(!0u32, |c, &b| table[((c ^ u32::from(b)) & 0xFF) as usize] ^ (c >> 8))
}

fn adler32(bytes: &[u8]) -> u32 {
    let (mut a, mut b) = (1u32, 0u32);
    for chunk in bytes.chunks(5552) {
        for &x in chunk {
            a += u32::from(x);
            b += a;
        }
        a %= 65_521;
        b %= 65_521;
    }
    (b << 16) | a
}

fn png_chunk(out: &mut Vec<u8>, table: &[u32; 256], kind: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    let start = out.len();
    out.extend_from_slice(kind);
    out.extend_from_slice(data);
    let crc = crc32(table, &out[start..]);
    out.extend_from_slice(&crc.to_be_bytes());
}

/// Encodes an image as an 8-bit RGB PNG.
pub fn encode_png(image: &Image) -> Result<Vec<u8>, TabletopError> {
    let (w, h) = (image.width(), image.height());
    let (Ok(w32), Ok(h32)) = (u32::try_from(w), u32::try_from(h)) else {
        return Err(TabletopError::Encode(format!("{w}x{h} is too large for PNG")));
    };
    let table = crc32_table();
    let mut raw = Vec::with_capacity((w * 3 + 1) * h);
    for row in image.data().chunks(w * 3).take(h) {
        raw.push(0); // filter type "none"
        raw.extend_from_slice(row);
    }
    let mut z = vec![0x78, 0x01];
    let blocks: Vec<&[u8]> = raw.chunks(65_535).collect();
    for (i, block) in blocks.iter().enumerate() {
        z.push(u8::from(i + 1 == blocks.len()));
        let len = block.len() as u16;
        z.extend_from_slice(&len.to_le_bytes());
        z.extend_from_slice(&(!len).to_le_bytes());
        z.extend_from_slice(block);
    }
    if blocks.is_empty() {
        z.extend_from_slice(&[1, 0, 0, 0xFF, 0xFF]);
    }
    z.extend_from_slice(&adler32(&raw).to_be_bytes());
    let mut out = vec![0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A];
    let mut ihdr = Vec::with_capacity(13);
    ihdr.extend_from_slice(&w32.to_be_bytes());
    ihdr.extend_from_slice(&h32.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]); // 8 bit, RGB, deflate, no filter, no interlace
    png_chunk(&mut out, &table, b"IHDR", &ihdr);
    png_chunk(&mut out, &table, b"IDAT", &z);
    png_chunk(&mut out, &table, b"IEND", &[]);
    Ok(out)
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), TabletopError> {
    std::fs::write(path, bytes)
        .map_err(|source| TabletopError::Io { path: path.to_owned(), source })
}

/// Writes an image as a PNG file.
pub fn write_png(path: &Path, image: &Image) -> Result<(), TabletopError> {
    write_file(path, &encode_png(image)?)
}

/// The GIF palette: a 6x6x6 colour cube (indices 0..216) and a 40-step grey ramp (216..256).
fn palette() -> Vec<u8> {
    let mut p = Vec::with_capacity(768);
    for i in 0..216u32 {
        p.extend([i / 36, (i / 6) % 6, i % 6].map(|c| (c * 51) as u8));
    }
    for i in 0..40u32 {
        let v = ((i * 255 + 19) / 39) as u8;
        p.extend([v, v, v]);
    }
    p
}

/// Nearest palette index of an RGB colour (cube or grey ramp, whichever is closer).
fn palette_index(px: [u8; 3]) -> u8 {
    let q = |v: u8| (u32::from(v) * 5 + 127) / 255;
    let cube = px.map(q);
    let cube_err: i32 = (0..3).map(|c| (i32::from(px[c]) - (cube[c] * 51) as i32).pow(2)).sum();
    let grey = (px.iter().map(|&v| u32::from(v)).sum::<u32>() * 39 + 382) / 765;
    let gv = ((grey * 255 + 19) / 39) as i32;
    let grey_err: i32 = px.iter().map(|&v| (i32::from(v) - gv).pow(2)).sum();
    if grey_err < cube_err {
        (216 + grey) as u8
    } else {
        (cube[0] * 36 + cube[1] * 6 + cube[2]) as u8
    }
}

/// LSB-first bit packer for GIF's LZW stream.
struct Bits {
    out: Vec<u8>,
    acc: u32,
    n: u32,
}

impl Bits {
    fn put(&mut self, code: u32, width: u32) {
        self.acc |= code << self.n;
        self.n += width;
        while self.n >= 8 {
            self.out.push((self.acc & 0xFF) as u8);
            self.acc >>= 8;
            self.n -= 8;
        }
    }

    fn finish(mut self) -> Vec<u8> {
        if self.n > 0 {
            self.out.push((self.acc & 0xFF) as u8);
        }
        self.out
    }
}

/// Encodes frames (all the same size) as a looping animated GIF at `fps` frames per second.
pub fn encode_gif(frames: &[Image], fps: u32) -> Result<Vec<u8>, TabletopError> {
    let first = frames.first().ok_or_else(|| TabletopError::Encode("no frames".into()))?;
    let (w, h) = (first.width(), first.height());
    let (Ok(w16), Ok(h16)) = (u16::try_from(w), u16::try_from(h)) else {
        return Err(TabletopError::Encode(format!("{w}x{h} is too large for GIF")));
    };
    if frames.iter().any(|f| f.width() != w || f.height() != h) {
        return Err(TabletopError::Encode("frames differ in size".into()));
    }
    let delay = u16::try_from(100 / fps.max(1)).unwrap_or(10);
    let mut out = b"GIF89a".to_vec();
    out.extend_from_slice(&w16.to_le_bytes());
    out.extend_from_slice(&h16.to_le_bytes());
    out.extend_from_slice(&[0xF7, 0, 0]); // global 256-colour table, 8-bit resolution
    out.extend_from_slice(&palette());
    out.extend_from_slice(&[0x21, 0xFF, 0x0B]);
    out.extend_from_slice(b"NETSCAPE2.0");
    out.extend_from_slice(&[3, 1, 0, 0, 0]); // loop forever
    const CLEAR: u32 = 256;
    const END: u32 = 257;
    for frame in frames {
        out.extend_from_slice(&[0x21, 0xF9, 4, 0]);
        out.extend_from_slice(&delay.to_le_bytes());
        out.extend_from_slice(&[0, 0, 0x2C, 0, 0, 0, 0]);
        out.extend_from_slice(&w16.to_le_bytes());
        out.extend_from_slice(&h16.to_le_bytes());
        out.extend_from_slice(&[0, 8]); // no local table; LZW minimum code size 8
        let mut bits = Bits { out: Vec::new(), acc: 0, n: 0 };
        // Decoders add one table entry per code after a clear; clearing every 254 literals
        // keeps the table below 512 entries, so every code stays 9 bits wide.
        for (i, px) in frame.data().chunks_exact(3).enumerate() {
            if i % 254 == 0 {
                bits.put(CLEAR, 9);
            }
            bits.put(u32::from(palette_index([px[0], px[1], px[2]])), 9);
        }
        bits.put(END, 9);
        for block in bits.finish().chunks(255) {
            out.push(block.len() as u8);
            out.extend_from_slice(block);
        }
        out.push(0);
    }
    out.push(0x3B);
    Ok(out)
}

/// Writes frames as a looping animated GIF file.
pub fn write_gif(path: &Path, frames: &[Image], fps: u32) -> Result<(), TabletopError> {
    write_file(path, &encode_gif(frames, fps)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn test_image() -> Image {
        let data = (0..7 * 5 * 3).map(|i| (i * 37 % 256) as u8).collect();
        Image::from_raw(7, 5, data).unwrap()
    }

    #[test]
    fn png_structure_and_checksums() {
        let img = test_image();
        let png = encode_png(&img).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
        let table = crc32_table();
        // Walk the chunks, checking every CRC, and collect IDAT.
        let mut pos = 8;
        let mut kinds = Vec::new();
        let mut idat = Vec::new();
        while pos < png.len() {
            let len = u32::from_be_bytes(png[pos..pos + 4].try_into().unwrap()) as usize;
            let body = &png[pos + 4..pos + 8 + len];
            let crc = u32::from_be_bytes(png[pos + 8 + len..pos + 12 + len].try_into().unwrap());
            assert_eq!(crc32(&table, body), crc);
            kinds.push(String::from_utf8(body[..4].to_vec()).unwrap());
            if &body[..4] == b"IDAT" {
                idat.extend_from_slice(&body[4..]);
            }
            pos += 12 + len;
        }
        assert_eq!(kinds, ["IHDR", "IDAT", "IEND"]);
        // Stored deflate: header, one final block, the raw scanlines, adler32.
        let raw = &idat[7..idat.len() - 4];
        assert_eq!(raw.len(), 5 * (7 * 3 + 1));
        for (row, line) in raw.chunks(22).enumerate() {
            assert_eq!(line[0], 0);
            assert_eq!(&line[1..], &img.data()[row * 21..(row + 1) * 21]);
        }
        assert_eq!(adler32(raw).to_be_bytes(), idat[idat.len() - 4..]);
        assert_eq!(crc32(&table, b"123456789"), 0xCBF4_3926);
    }

    /// A minimal GIF LZW decoder, enough to check that the encoder's output round-trips.
    fn decode_lzw(data: &[u8], min: u32) -> Vec<u8> {
        let (clear, end) = (1u32 << min, (1u32 << min) + 1);
        let mut dict: Vec<Vec<u8>> = Vec::new();
        let reset = |d: &mut Vec<Vec<u8>>| {
            *d = (0..(1u32 << min) + 2).map(|i| vec![i as u8]).collect();
        };
        reset(&mut dict);
        let (mut width, mut acc, mut n, mut out) = (min + 1, 0u32, 0u32, Vec::new());
        let mut prev: Option<Vec<u8>> = None;
        let mut bytes = data.iter();
        loop {
            while n < width {
                acc |= u32::from(*bytes.next().unwrap()) << n;
                n += 8;
            }
            let code = acc & ((1 << width) - 1);
            acc >>= width;
            n -= width;
            if code == clear {
                reset(&mut dict);
                width = min + 1;
                prev = None;
                continue;
            }
            if code == end {
                return out;
            }
            let entry = if (code as usize) < dict.len() {
                dict[code as usize].clone()
            } else {
                let p = prev.clone().unwrap();
                let mut e = p.clone();
                e.push(p[0]);
                e
            };
            if let Some(p) = prev {
                let mut e = p;
                e.push(entry[0]);
                dict.push(e);
                if dict.len() == 1 << width && width < 12 {
                    width += 1;
                }
            }
            out.extend_from_slice(&entry);
            prev = Some(entry);
        }
    }

    #[test]
    fn gif_round_trips_through_a_decoder() {
        // Large enough that several clear codes occur.
        let data: Vec<u8> = (0..40 * 30 * 3).map(|i| ((i * 7919) % 256) as u8).collect();
        let img = Image::from_raw(40, 30, data).unwrap();
        let gif = encode_gif(&[img.clone(), img.clone()], 10).unwrap();
        assert_eq!(&gif[..6], b"GIF89a");
        assert_eq!(*gif.last().unwrap(), 0x3B);
        let pal = palette();
        // First frame data starts after header(13) + palette(768) + netscape(19) + gce(8) + desc(10).
        let mut pos = 13 + 768 + 19 + 8 + 10;
        assert_eq!(gif[pos], 8);
        pos += 1;
        let mut lzw = Vec::new();
        while gif[pos] != 0 {
            let len = gif[pos] as usize;
            lzw.extend_from_slice(&gif[pos + 1..pos + 1 + len]);
            pos += 1 + len;
        }
        let indices = decode_lzw(&lzw, 8);
        assert_eq!(indices.len(), 40 * 30);
        for (i, &k) in indices.iter().enumerate() {
            let want =
                palette_index([img.data()[i * 3], img.data()[i * 3 + 1], img.data()[i * 3 + 2]]);
            assert_eq!(k, want);
            for c in 0..3 {
                let err =
                    (i32::from(pal[k as usize * 3 + c]) - i32::from(img.data()[i * 3 + c])).abs();
                assert!(err <= 60, "palette error {err}");
            }
        }
        assert!(encode_gif(&[], 10).is_err());
        assert!(encode_gif(&[img, Image::new(3, 3)], 10).is_err());
    }
}
