//! PNG decoding and encoding for image features embedded in the data parquet.

use std::io::Cursor;

/// A decoded image: u8 samples in HWC order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HwcImage {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// Channels (1 grey, 2 grey+alpha, 3 RGB, 4 RGBA).
    pub channels: usize,
    /// `height * width * channels` bytes.
    pub data: Vec<u8>,
}

/// Decodes PNG bytes (palette images are expanded to RGB; 16-bit images are refused).
pub fn decode_png(bytes: &[u8]) -> Result<HwcImage, String> {
    let mut decoder = png::Decoder::new(Cursor::new(bytes));
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder.read_info().map_err(|e| format!("bad PNG: {e}"))?;
    let size = reader.output_buffer_size().ok_or("PNG too large")?;
    let mut buf = vec![0u8; size];
    let info = reader.next_frame(&mut buf).map_err(|e| format!("bad PNG data: {e}"))?;
    if info.bit_depth != png::BitDepth::Eight {
        return Err(format!("{:?}-bit PNG is not supported (8-bit only)", info.bit_depth));
    }
    let channels = match info.color_type {
        png::ColorType::Grayscale => 1,
        png::ColorType::GrayscaleAlpha => 2,
        png::ColorType::Rgb | png::ColorType::Indexed => 3,
        png::ColorType::Rgba => 4,
    };
    buf.truncate(info.buffer_size());
    let (width, height) = (info.width as usize, info.height as usize);
    if buf.len() != width * height * channels {
        return Err(format!(
            "PNG buffer has {} bytes, expected {}",
            buf.len(),
            width * height * channels
        ));
    }
    Ok(HwcImage { height, width, channels, data: buf })
}

/// Encodes an 8-bit HWC image with 1, 3 or 4 channels as PNG.
pub fn encode_png(img: &HwcImage) -> Result<Vec<u8>, String> {
    let color = match img.channels {
        1 => png::ColorType::Grayscale,
        2 => png::ColorType::GrayscaleAlpha,
        3 => png::ColorType::Rgb,
        4 => png::ColorType::Rgba,
        c => return Err(format!("cannot write a {c}-channel PNG")),
    };
    if img.data.len() != img.width * img.height * img.channels {
        return Err(format!(
            "image has {} bytes, expected {}x{}x{}",
            img.data.len(),
            img.height,
            img.width,
            img.channels
        ));
    }
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, img.width as u32, img.height as u32);
        enc.set_color(color);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().map_err(|e| e.to_string())?;
        w.write_image_data(&img.data).map_err(|e| e.to_string())?;
        w.finish().map_err(|e| e.to_string())?;
    }
    Ok(out)
}
