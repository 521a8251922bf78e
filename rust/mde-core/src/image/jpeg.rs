//! JPEG camera frames (folder datasets, `mde prepare-folder`): decoded by zune-jpeg to RGB8,
//! with the pixel limit of every decoded image checked on the frame header first.

use std::path::Path;

use super::{Rgb8, check_declared_pixels, decode_rgb8, max_image_pixels, read_bytes};
use crate::error::{CoreError, Result};

/// Decode a baseline or progressive JPEG to RGB8 (grey is replicated, CMYK converted), with
/// the pixel limit checked on the frame header before the image buffer is allocated.
pub fn decode_jpeg_rgb8(path: &Path, bytes: &[u8]) -> Result<Rgb8> {
    decode_jpeg_limited(path, bytes, max_image_pixels()?)
}

fn decode_jpeg_limited(path: &Path, bytes: &[u8], max_pixels: u64) -> Result<Rgb8> {
    use zune_core::bytestream::ZCursor;
    use zune_core::colorspace::ColorSpace;
    use zune_core::options::DecoderOptions;

    let bad = |e: zune_jpeg::errors::DecodeErrors| CoreError::format(path, format!("corrupt JPEG: {e}"));
    let opts = DecoderOptions::default()
        .jpeg_set_out_colorspace(ColorSpace::RGB)
        .set_max_width(usize::from(u16::MAX))
        .set_max_height(usize::from(u16::MAX));
    let mut dec = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), opts);
    dec.decode_headers().map_err(bad)?;
    let (w, h) = dec
        .dimensions()
        .ok_or_else(|| CoreError::format(path, "corrupt JPEG: no frame header"))?;
    check_declared_pixels(path, "JPEG", w as u64, h as u64, max_pixels)?;
    let data = dec.decode().map_err(bad)?;
    if data.len() != 3 * w * h {
        return Err(CoreError::format(
            path,
            format!("corrupt JPEG: decoded {} bytes for {w}x{h} RGB", data.len()),
        ));
    }
    Ok(Rgb8 {
        width: w as u32,
        height: h as u32,
        data,
    })
}

/// An 8-bit camera frame, PNG or JPEG, told apart by its first bytes (not its name).
pub fn read_image_rgb8(path: &Path) -> Result<Rgb8> {
    let bytes = read_bytes(path)?;
    if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        decode_jpeg_rgb8(path, &bytes)
    } else {
        decode_rgb8(path, &bytes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::encode_rgb8;

    #[test]
    fn jpeg_limits_and_corruption_are_named() {
        // SOI, SOF0 declaring 40000x40000 with 3 components, SOS, EOI: the header alone.
        let mut j = vec![
            0xFF, 0xD8, 0xFF, 0xC0, 0x00, 0x11, 0x08, 0x9C, 0x40, 0x9C, 0x40, 0x03,
        ];
        j.extend([1, 0x11, 0, 2, 0x11, 0, 3, 0x11, 0]);
        j.extend([
            0xFF, 0xDA, 0x00, 0x0C, 0x03, 1, 0, 2, 0, 3, 0, 0, 63, 0, 0xFF, 0xD9,
        ]);
        let e = decode_jpeg_limited(Path::new("big.jpg"), &j, 1 << 26)
            .unwrap_err()
            .to_string();
        assert!(e.contains("big.jpg") && e.contains("over the limit"), "{e}");
        let e = decode_jpeg_rgb8(Path::new("cut.jpg"), &j[..9])
            .unwrap_err()
            .to_string();
        assert!(e.contains("cut.jpg") && e.contains("corrupt JPEG"), "{e}");
        // read_image_rgb8 tells the formats apart by content: PNG bytes under a .jpg name work.
        let dir = crate::scratch::ScratchDir::new();
        let f = dir.path().join("frame.jpg");
        let img = Rgb8 {
            width: 2,
            height: 1,
            data: vec![1, 2, 3, 4, 5, 6],
        };
        std::fs::write(&f, encode_rgb8(&img).unwrap()).unwrap();
        assert_eq!(read_image_rgb8(&f).unwrap(), img);
    }
}
