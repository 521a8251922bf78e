//! PNG decode/encode for the two KITTI flavours: 8-bit RGB frames and 16-bit grey depth maps.

use std::io::{BufWriter, Cursor, Write};
use std::path::Path;

use crate::error::{CoreError, Result};

/// An interleaved RGB8 image.
#[derive(Debug, Clone, PartialEq)]
pub struct Rgb8 {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

/// A single-channel 16-bit map (KITTI depth: metres × 256, 0 = no measurement).
#[derive(Debug, Clone, PartialEq)]
pub struct Gray16 {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u16>,
}

fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| CoreError::io(path, e))
}

fn decode(path: &Path, bytes: &[u8]) -> Result<(png::OutputInfo, Vec<u8>)> {
    let bad = |e: png::DecodingError| CoreError::format(path, format!("corrupt PNG: {e}"));
    let mut dec = png::Decoder::new(Cursor::new(bytes));
    // Keep 16-bit samples as they are; expand palettes and sub-byte grey to 8 bits.
    dec.set_transformations(png::Transformations::EXPAND);
    let mut reader = dec.read_info().map_err(bad)?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| CoreError::format(path, "PNG too large"))?;
    let mut buf = vec![0u8; size];
    let info = reader.next_frame(&mut buf).map_err(bad)?;
    buf.truncate(info.buffer_size());
    Ok((info, buf))
}

/// Decode any 8-bit PNG to RGB8 (grey is replicated, alpha dropped).
pub fn decode_rgb8(path: &Path, bytes: &[u8]) -> Result<Rgb8> {
    let (info, buf) = decode(path, bytes)?;
    if info.bit_depth != png::BitDepth::Eight {
        return Err(CoreError::format(
            path,
            format!("expected an 8-bit colour image, found {:?}-bit", info.bit_depth),
        ));
    }
    let n = (info.width * info.height) as usize;
    let data = match info.color_type {
        png::ColorType::Rgb => buf,
        png::ColorType::Rgba => buf.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect(),
        png::ColorType::Grayscale => buf.iter().flat_map(|&g| [g, g, g]).collect(),
        png::ColorType::GrayscaleAlpha => buf.chunks_exact(2).flat_map(|p| [p[0], p[0], p[0]]).collect(),
        png::ColorType::Indexed => {
            return Err(CoreError::format(path, "palette PNG was not expanded"));
        }
    };
    debug_assert_eq!(data.len(), 3 * n);
    Ok(Rgb8 {
        width: info.width,
        height: info.height,
        data,
    })
}

pub fn read_rgb8(path: &Path) -> Result<Rgb8> {
    decode_rgb8(path, &read_bytes(path)?)
}

/// Decode a 16-bit single-channel PNG (KITTI depth / disparity maps).
pub fn decode_gray16(path: &Path, bytes: &[u8]) -> Result<Gray16> {
    let (info, buf) = decode(path, bytes)?;
    if info.color_type != png::ColorType::Grayscale || info.bit_depth != png::BitDepth::Sixteen {
        return Err(CoreError::format(
            path,
            format!(
                "expected a 16-bit greyscale PNG, found {:?} {:?}-bit",
                info.color_type, info.bit_depth
            ),
        ));
    }
    // PNG stores 16-bit samples big-endian.
    let data = buf
        .chunks_exact(2)
        .map(|b| u16::from_be_bytes([b[0], b[1]]))
        .collect();
    Ok(Gray16 {
        width: info.width,
        height: info.height,
        data,
    })
}

pub fn read_gray16(path: &Path) -> Result<Gray16> {
    decode_gray16(path, &read_bytes(path)?)
}

fn encode(
    w: impl Write,
    width: u32,
    height: u32,
    color: png::ColorType,
    depth: png::BitDepth,
    data: &[u8],
    fast: bool,
) -> std::result::Result<(), png::EncodingError> {
    let mut enc = png::Encoder::new(w, width, height);
    enc.set_color(color);
    enc.set_depth(depth);
    if fast {
        enc.set_compression(png::Compression::Fast);
    }
    let mut wr = enc.write_header()?;
    wr.write_image_data(data)?;
    wr.finish()
}

pub fn encode_rgb8(img: &Rgb8) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    encode(
        &mut out,
        img.width,
        img.height,
        png::ColorType::Rgb,
        png::BitDepth::Eight,
        &img.data,
        true,
    )
    .map_err(|e| CoreError::Invalid(format!("PNG encode failed: {e}")))?;
    Ok(out)
}

pub fn encode_gray16(img: &Gray16) -> Result<Vec<u8>> {
    let be: Vec<u8> = img.data.iter().flat_map(|v| v.to_be_bytes()).collect();
    let mut out = Vec::new();
    encode(
        &mut out,
        img.width,
        img.height,
        png::ColorType::Grayscale,
        png::BitDepth::Sixteen,
        &be,
        true,
    )
    .map_err(|e| CoreError::Invalid(format!("PNG encode failed: {e}")))?;
    Ok(out)
}

/// Write `bytes` to `path` so that a crash never leaves a partial file under the final name:
/// temp name in the same directory, fsync, rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = tmp_name(path);
    let res = (|| -> std::io::Result<()> {
        let f = std::fs::File::create(&tmp)?;
        let mut w = BufWriter::new(f);
        w.write_all(bytes)?;
        let f = w.into_inner().map_err(|e| e.into_error())?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = res {
        let _ = std::fs::remove_file(&tmp);
        return Err(CoreError::io(path, e));
    }
    Ok(())
}

pub fn tmp_name(path: &Path) -> std::path::PathBuf {
    let mut name = path.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(format!(".tmp-{}", std::process::id()));
    path.with_file_name(name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roundtrip_and_corruption() {
        let img = Rgb8 {
            width: 3,
            height: 2,
            data: (0..18).collect(),
        };
        let b = encode_rgb8(&img).unwrap();
        assert_eq!(decode_rgb8(Path::new("a.png"), &b).unwrap(), img);
        let d = Gray16 {
            width: 2,
            height: 2,
            data: vec![0, 256, 65535, 4321],
        };
        let b16 = encode_gray16(&d).unwrap();
        assert_eq!(decode_gray16(Path::new("d.png"), &b16).unwrap(), d);
        // Wrong flavour and truncated data are both named errors.
        assert!(
            decode_gray16(Path::new("a.png"), &b)
                .unwrap_err()
                .to_string()
                .contains("16-bit")
        );
        let e = decode_rgb8(Path::new("bad.png"), &b[..b.len() / 2])
            .unwrap_err()
            .to_string();
        assert!(e.contains("bad.png") && e.contains("corrupt PNG"), "{e}");
    }
}
