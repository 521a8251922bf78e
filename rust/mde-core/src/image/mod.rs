//! PNG decode/encode for the two KITTI flavours: 8-bit RGB frames and 16-bit grey depth maps;
//! JPEG decode for the camera frames of folder datasets ([`jpeg`]).

mod jpeg;

pub use jpeg::{decode_jpeg_rgb8, read_image_rgb8};

use std::io::{BufWriter, Cursor, Write};
use std::path::Path;
use std::sync::OnceLock;

use crate::error::{CoreError, Result};

/// The environment variable that overrides [`DEFAULT_MAX_IMAGE_PIXELS`].
pub const MAX_IMAGE_PIXELS_ENV: &str = "MDE_MAX_IMAGE_PIXELS";
/// The most pixels (width × height) a decoded image may declare: 2^26, about 67 megapixels
/// (a KITTI frame has 0.47). A PNG's header is read before anything is allocated, so a tiny
/// file declaring 100000×100000 is refused instead of asking for 30 GB.
pub const DEFAULT_MAX_IMAGE_PIXELS: u64 = 1 << 26;

/// The pixel limit of every decoded image: `MDE_MAX_IMAGE_PIXELS` when set (read once per
/// process), else [`DEFAULT_MAX_IMAGE_PIXELS`]. A value that is not a positive integer is an
/// error, not a silent default.
pub fn max_image_pixels() -> Result<u64> {
    static LIMIT: OnceLock<std::result::Result<u64, String>> = OnceLock::new();
    LIMIT
        .get_or_init(|| parse_limit(std::env::var(MAX_IMAGE_PIXELS_ENV).ok().as_deref()))
        .clone()
        .map_err(CoreError::Invalid)
}

fn parse_limit(v: Option<&str>) -> std::result::Result<u64, String> {
    match v.map(str::trim) {
        None | Some("") => Ok(DEFAULT_MAX_IMAGE_PIXELS),
        Some(s) => match s.parse::<u64>() {
            Ok(n) if n > 0 => Ok(n),
            _ => Err(format!(
                "{MAX_IMAGE_PIXELS_ENV}={s:?}: expected a positive whole number of pixels"
            )),
        },
    }
}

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

pub(crate) fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| CoreError::io(path, e))
}

fn decode(path: &Path, bytes: &[u8]) -> Result<(png::OutputInfo, Vec<u8>)> {
    decode_limited(path, bytes, max_image_pixels()?)
}

/// The image's header-declared size against the pixel limit, before anything is allocated for
/// it (PNG and JPEG alike).
pub(crate) fn check_declared_pixels(path: &Path, kind: &str, w: u64, h: u64, max_pixels: u64) -> Result<()> {
    let pixels = w.saturating_mul(h);
    if pixels > max_pixels {
        return Err(CoreError::format(
            path,
            format!(
                "{kind} declares {w}x{h} = {pixels} pixels, over the limit of {max_pixels} \
                 (set {MAX_IMAGE_PIXELS_ENV} to allow larger images)"
            ),
        ));
    }
    Ok(())
}

/// [`decode`] with an explicit pixel limit, checked against the header's declared size before
/// the image buffer is allocated.
fn decode_limited(path: &Path, bytes: &[u8], max_pixels: u64) -> Result<(png::OutputInfo, Vec<u8>)> {
    let bad = |e: png::DecodingError| CoreError::format(path, format!("corrupt PNG: {e}"));
    let mut dec = png::Decoder::new(Cursor::new(bytes));
    // Keep 16-bit samples as they are; expand palettes and sub-byte grey to 8 bits.
    dec.set_transformations(png::Transformations::EXPAND);
    let mut reader = dec.read_info().map_err(bad)?;
    let (w, h) = (reader.info().width, reader.info().height);
    check_declared_pixels(path, "PNG", u64::from(w), u64::from(h), max_pixels)?;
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

    /// A tiny PNG whose IHDR declares `w`×`h` RGB8 and whose one IDAT holds an empty zlib
    /// stream (far too little data for that size), then IEND.
    fn header_only_png(w: u32, h: u32) -> Vec<u8> {
        let mut ihdr = w.to_be_bytes().to_vec();
        ihdr.extend(h.to_be_bytes());
        ihdr.extend([8, 2, 0, 0, 0]); // 8-bit RGB, deflate, adaptive filter, no interlace
        let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
        for (kind, data) in [
            (b"IHDR", ihdr),
            (b"IDAT", vec![0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01]),
            (b"IEND", vec![]),
        ] {
            png.extend((data.len() as u32).to_be_bytes());
            let mut chunk = kind.to_vec();
            chunk.extend(&data);
            png.extend(&chunk);
            png.extend(crc32(&chunk).to_be_bytes());
        }
        png
    }

    fn crc32(data: &[u8]) -> u32 {
        let mut c = !0u32;
        for &b in data {
            c ^= u32::from(b);
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0xEDB8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
        }
        !c
    }

    #[test]
    fn declared_size_over_the_limit_is_refused_before_allocating() {
        // 100000 x 100000 RGB8 would be a 30 GB buffer: refused from the header alone.
        let b = header_only_png(100_000, 100_000);
        let e = decode_limited(Path::new("bomb.png"), &b, DEFAULT_MAX_IMAGE_PIXELS).unwrap_err();
        assert!(matches!(e, CoreError::Format { .. }), "{e:?}");
        let m = e.to_string();
        assert!(
            m.contains("bomb.png") && m.contains("100000x100000") && m.contains(MAX_IMAGE_PIXELS_ENV),
            "{m}"
        );
        // At the limit the header passes (and the missing image data is the error).
        let edge = header_only_png(8, 8);
        let e = decode_limited(Path::new("edge.png"), &edge, 64).unwrap_err();
        assert!(e.to_string().contains("corrupt PNG"), "{e}");
        assert!(
            decode_limited(Path::new("edge.png"), &edge, 63)
                .unwrap_err()
                .to_string()
                .contains("limit")
        );
        // A lower limit refuses a real image, a higher one reads it.
        let img = encode_rgb8(&Rgb8 {
            width: 4,
            height: 3,
            data: vec![7; 36],
        })
        .unwrap();
        assert!(decode_limited(Path::new("a.png"), &img, 11).is_err());
        assert_eq!(decode_limited(Path::new("a.png"), &img, 12).unwrap().0.width, 4);
    }

    #[test]
    fn the_limit_variable_parses_or_is_an_error() {
        assert_eq!(parse_limit(None), Ok(DEFAULT_MAX_IMAGE_PIXELS));
        assert_eq!(parse_limit(Some("")), Ok(DEFAULT_MAX_IMAGE_PIXELS));
        assert_eq!(parse_limit(Some(" 1000 ")), Ok(1000));
        for bad in ["0", "-5", "1e9", "lots"] {
            assert!(
                parse_limit(Some(bad)).unwrap_err().contains(MAX_IMAGE_PIXELS_ENV),
                "{bad}"
            );
        }
    }
}
