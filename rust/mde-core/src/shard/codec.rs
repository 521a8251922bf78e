//! The cell codecs of pseudo-label shards: how a depth map (metres → KITTI units) and a
//! confidence map become the bytes of one `depth` / `confidence` cell, and back. Writers
//! ([`crate::pseudo`]) and readers (the loader, [`crate::pseudo::read_pseudo`]) both come here,
//! so the byte layout has one definition. Which encoding a file uses is named in its schema
//! metadata ([`DEPTH_ENCODING_KEY`], [`CONFIDENCE_ENCODING_KEY`]).

use crate::error::{CoreError, Result};
use crate::shard::Compression;
pub use crate::shard::schema::{CONFIDENCE_ENCODING_KEY, DEPTH_ENCODING_KEY, IMAGE_ENCODING_KEY};

/// Metres → KITTI units: `round(d·256)` (half away from zero) clamped to [1, 65535] for finite
/// d > 0, else 0. Branch-free and without libm (`round` is a call on baseline x86_64), so a
/// whole map vectorises. That equals `floor(clamp(d·256, 1, 65535) + 0.5)`: d·256 is exact,
/// and below 65536 so is adding 0.5, so truncation gives exactly the floor.
#[inline]
pub fn quantize_depth(d: f32) -> u16 {
    let ok = (d > 0.0) & (d < f32::INFINITY); // false for NaN too
    let x = if ok { (d * 256.0).clamp(1.0, 65535.0) } else { 0.0 } + 0.5;
    // SAFETY: x is finite and in [0.5, 65535.5] for every input, so the conversion is exact
    // truncation (a checked `as` cast would keep the loop from vectorising).
    unsafe { x.to_int_unchecked::<i32>() as u16 }
}

/// Confidence in [0, 1] → `round(c·255)` (clamped); non-finite → 0.
#[inline]
pub fn quantize_confidence(c: f32) -> u8 {
    if c.is_finite() {
        (c.clamp(0.0, 1.0) as f64 * 255.0).round() as u8
    } else {
        0
    }
}

/// H·W uint16 little-endian, as in prepared shards (files written before encodings existed).
pub const RAW: &str = "raw";
/// Each row minus the row above (wrapping; the first row as is), stored as two byte planes
/// (all low bytes, then all high bytes). Written by earlier versions; still read.
pub const VDELTA_BYTEPLANES: &str = "vdelta_byteplanes";
/// The H·W uint16 map `q` as the residual of the planar predictor,
/// `r = q[i,j] − q[i−1,j] − q[i,j−1] + q[i−1,j−1]` (wrapping, outside pixels 0), zigzag-mapped
/// (`z = (r << 1) ^ (r >> 15)` with `r` as i16, so small residuals of either sign are small
/// numbers), stored as two byte planes: all low bytes, then all high bytes. A smooth map is
/// nearly a plane locally, so its residuals are ±1 quantisation steps: the high plane is zeros
/// and the low plane a few bits per pixel. Written when a shard is not zstd-compressed.
pub const DXDY_ZIGZAG_BYTEPLANES: &str = "dxdy_zigzag_byteplanes";
/// [`DXDY_ZIGZAG_BYTEPLANES`] with every cell one zstd frame (level [`PSEUDO_ZSTD_LEVEL`]), in
/// a shard without Arrow-level compression. What zstd shards hold: per-cell frames let a
/// reader decode one map without its batch (the loader's shuffled reads), and let the writer
/// compress maps in parallel, which Arrow's IPC writer cannot. The frames are plain zstd:
/// `pyarrow.Codec("zstd").decompress(cell, decompressed_size=2·H·W)` opens them.
pub const DXDY_ZIGZAG_BYTEPLANES_ZSTD: &str = "dxdy_zigzag_byteplanes_zstd";
/// A `confidence` (or `image`) cell that is one zstd frame of its raw bytes.
pub const ZSTD: &str = "zstd";
/// [`RAW`] in one zstd frame per cell: sparse GT depth, which the planar predictor does not
/// suit. Read by the loader only; no mde writer produces it (the per-cell candidate of
/// `tools/bench_loader.py`).
pub const RAW_ZSTD: &str = "raw_zstd";

/// zstd level of per-cell frames: on the planar residuals level 1 is both smaller and faster
/// than the default 3 on noisy maps, and within 6 % of its size on smooth ones.
pub const PSEUDO_ZSTD_LEVEL: i32 = 1;

/// The layout of a shard's `depth` cells, from its [`DEPTH_ENCODING_KEY`] metadata.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DepthEncoding {
    Raw,
    RawZstd,
    VDelta,
    DxDyZigzag,
    DxDyZigzagZstd,
}

impl DepthEncoding {
    /// The encoding new pseudo-label shards are written with, given their compression.
    pub fn written(compression: Compression) -> Self {
        match compression {
            Compression::Zstd => Self::DxDyZigzagZstd,
            _ => Self::DxDyZigzag,
        }
    }

    /// An unknown name is an error: a newer mde wrote the file.
    pub fn from_metadata(value: Option<&str>) -> std::result::Result<Self, String> {
        match value {
            None | Some(RAW) => Ok(Self::Raw),
            Some(RAW_ZSTD) => Ok(Self::RawZstd),
            Some(VDELTA_BYTEPLANES) => Ok(Self::VDelta),
            Some(DXDY_ZIGZAG_BYTEPLANES) => Ok(Self::DxDyZigzag),
            Some(DXDY_ZIGZAG_BYTEPLANES_ZSTD) => Ok(Self::DxDyZigzagZstd),
            Some(other) => Err(format!(
                "unknown depth encoding {other:?} (written by a newer mde?)"
            )),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Raw => RAW,
            Self::RawZstd => RAW_ZSTD,
            Self::VDelta => VDELTA_BYTEPLANES,
            Self::DxDyZigzag => DXDY_ZIGZAG_BYTEPLANES,
            Self::DxDyZigzagZstd => DXDY_ZIGZAG_BYTEPLANES_ZSTD,
        }
    }

    /// Decode one cell of an H·W map into `out` (resized to H·W); `scratch` holds the
    /// decompressed planes of a zstd cell.
    pub fn decode(
        self,
        bytes: &[u8],
        height: usize,
        width: usize,
        out: &mut Vec<u16>,
        scratch: &mut Vec<u8>,
    ) -> Result<()> {
        let n = height * width;
        let bytes = if matches!(self, Self::DxDyZigzagZstd | Self::RawZstd) {
            unzstd(bytes, 2 * n, scratch)?;
            &scratch[..]
        } else {
            bytes
        };
        if bytes.len() != 2 * n {
            return Err(CoreError::Invalid(format!(
                "depth cell has {} bytes for {height}x{width} (expected {})",
                bytes.len(),
                2 * n
            )));
        }
        out.resize(n, 0); // every value is written below: no clearing pass
        match self {
            Self::Raw | Self::RawZstd => {
                for (o, c) in out.iter_mut().zip(bytes.chunks_exact(2)) {
                    *o = u16::from_le_bytes([c[0], c[1]]);
                }
            }
            Self::VDelta => decode_vdelta_planes(bytes, width, out),
            Self::DxDyZigzag | Self::DxDyZigzagZstd => decode_dxdy_planes(bytes, width, out),
        }
        Ok(())
    }
}

/// Whether `confidence` cells are zstd frames, from a shard's [`CONFIDENCE_ENCODING_KEY`]
/// metadata (absent: raw bytes). An unknown name is an error: a newer mde wrote the file.
pub fn confidence_is_zstd(value: Option<&str>) -> std::result::Result<bool, String> {
    match value {
        None => Ok(false),
        Some(ZSTD) => Ok(true),
        Some(other) => Err(format!(
            "unknown confidence encoding {other:?} (written by a newer mde?)"
        )),
    }
}

/// Whether `image` cells are zstd frames, from a shard's [`IMAGE_ENCODING_KEY`] metadata.
pub fn image_is_zstd(value: Option<&str>) -> std::result::Result<bool, String> {
    match value {
        None => Ok(false),
        Some(ZSTD) => Ok(true),
        Some(other) => Err(format!(
            "unknown image encoding {other:?} (written by a newer mde?)"
        )),
    }
}

thread_local! {
    static DECOMPRESSOR: std::cell::RefCell<Option<zstd::bulk::Decompressor<'static>>> =
        const { std::cell::RefCell::new(None) };
}

/// Runs `f` with this thread's zstd decompression context. One per thread, made once: a fresh
/// context per call (what `zstd::bulk::decompress` does) allocates and initialises its
/// workspace every time, and the loader decompresses several buffers per sample.
pub(crate) fn with_decompressor<R>(
    f: impl FnOnce(&mut zstd::bulk::Decompressor<'static>) -> std::io::Result<R>,
) -> std::io::Result<R> {
    DECOMPRESSOR.with(|cell| {
        let mut slot = cell.borrow_mut();
        if slot.is_none() {
            *slot = Some(zstd::bulk::Decompressor::new()?);
        }
        f(slot.as_mut().expect("just made"))
    })
}

/// Decompress one zstd frame that must hold exactly `len` bytes into `out`. The frame's header
/// is checked before `len` bytes are allocated: `len` comes from a row's height and width,
/// which a corrupt file can make absurd.
pub fn unzstd(frame: &[u8], len: usize, out: &mut Vec<u8>) -> Result<()> {
    // Our writers record the content size; without one, no frame of this length can hold
    // more than a block (128 KiB) per 3 input bytes.
    let plausible = match zstd::zstd_safe::get_frame_content_size(frame) {
        Ok(Some(n)) => n == len as u64,
        Ok(None) => (len as u64) <= (frame.len() as u64).saturating_mul(1 << 16),
        Err(_) => false,
    };
    if !plausible {
        return Err(CoreError::Invalid(format!(
            "zstd cell: not a frame of {len} bytes (corrupt)"
        )));
    }
    out.resize(len, 0); // overwritten by the frame (or an error): no clearing pass
    let got = with_decompressor(|d| d.decompress_to_buffer(frame, &mut out[..]))
        .map_err(|e| CoreError::Invalid(format!("zstd cell: {e} (corrupt, or not {len} bytes)")))?;
    if got != len {
        return Err(CoreError::Invalid(format!(
            "zstd cell holds {got} bytes, expected {len} (corrupt)"
        )));
    }
    Ok(())
}

#[inline(always)]
fn zigzag(r: u16) -> u16 {
    (r << 1) ^ (((r as i16) >> 15) as u16)
}

#[inline(always)]
fn unzigzag(z: u16) -> u16 {
    (z >> 1) ^ 0u16.wrapping_sub(z & 1)
}

/// Encode one H·W map as [`DXDY_ZIGZAG_BYTEPLANES`] into `out` (exactly 2·H·W bytes), its rows
/// produced by `fill_row(i, row)`. Row-at-a-time keeps the work in cache and lets quantisation
/// feed the encoder without an intermediate map; every inner loop is element-wise (vectorises).
pub fn encode_dxdy_rows(
    height: usize,
    width: usize,
    out: &mut [u8],
    mut fill_row: impl FnMut(usize, &mut [u16]),
) {
    let n = height * width;
    assert_eq!(out.len(), 2 * n, "encoded cell size");
    let (lo, hi) = out.split_at_mut(n);
    let (mut prev, mut cur, mut v) = (vec![0u16; width], vec![0u16; width], vec![0u16; width]);
    for (i, (lo, hi)) in lo
        .chunks_exact_mut(width)
        .zip(hi.chunks_exact_mut(width))
        .enumerate()
    {
        fill_row(i, &mut cur);
        for ((v, c), p) in v.iter_mut().zip(&cur).zip(&prev) {
            *v = c.wrapping_sub(*p);
        }
        let z = zigzag(v[0]);
        (lo[0], hi[0]) = (z as u8, (z >> 8) as u8);
        for (((l, h), a), b) in lo[1..].iter_mut().zip(&mut hi[1..]).zip(&v[1..]).zip(&v[..]) {
            let z = zigzag(a.wrapping_sub(*b));
            (*l, *h) = (z as u8, (z >> 8) as u8);
        }
        std::mem::swap(&mut prev, &mut cur);
    }
}

/// Encode a quantised H·W map as [`DXDY_ZIGZAG_BYTEPLANES`].
pub fn encode_dxdy_planes(q: &[u16], width: usize, out: &mut [u8]) {
    encode_dxdy_rows(q.len() / width.max(1), width, out, |i, row| {
        row.copy_from_slice(&q[i * width..(i + 1) * width])
    });
}

/// Quantise ([`quantize_depth`]) and encode an H·W map of metres in one pass.
pub fn quantize_encode(depth: &[f32], width: usize, out: &mut [u8]) {
    encode_dxdy_rows(depth.len() / width.max(1), width, out, |i, row| {
        for (o, d) in row.iter_mut().zip(&depth[i * width..(i + 1) * width]) {
            *o = quantize_depth(*d);
        }
    });
}

fn decode_dxdy_planes(bytes: &[u8], width: usize, out: &mut [u16]) {
    let n = out.len();
    let (lo, hi) = bytes.split_at(n);
    // An empty map (a zero side, as a corrupt row can claim) has no rows to decode.
    for i in 0..n.checked_div(width).unwrap_or(0) {
        let (done, rest) = out.split_at_mut(i * width);
        let row = &mut rest[..width];
        for ((o, l), h) in row.iter_mut().zip(&lo[i * width..]).zip(&hi[i * width..]) {
            *o = unzigzag(*l as u16 | (*h as u16) << 8);
        }
        // The horizontal prefix sum is the one serial step; the vertical one is element-wise.
        let mut acc = 0u16;
        for o in row.iter_mut() {
            acc = acc.wrapping_add(*o);
            *o = acc;
        }
        if i > 0 {
            for (o, p) in row.iter_mut().zip(&done[(i - 1) * width..]) {
                *o = o.wrapping_add(*p);
            }
        }
    }
}

fn decode_vdelta_planes(bytes: &[u8], width: usize, out: &mut [u16]) {
    let n = out.len();
    let (lo, hi) = bytes.split_at(n);
    for i in 0..n {
        let d = lo[i] as u16 | (hi[i] as u16) << 8;
        out[i] = d.wrapping_add(if i >= width { out[i - width] } else { 0 });
    }
}

/// Maps handed to [`encode_cells`]: float metres or uint16 KITTI units, N·H·W values.
#[derive(Clone, Copy)]
pub enum Maps<'a> {
    Metres(&'a [f32]),
    Units(&'a [u16]),
}

impl Maps<'_> {
    /// Values over all maps (N·H·W).
    #[allow(clippy::len_without_is_empty)]
    pub fn len(&self) -> usize {
        match self {
            Maps::Metres(d) => d.len(),
            Maps::Units(q) => q.len(),
        }
    }
}

/// N maps of H·W (`plane` = H·W) → N `depth` cells in `encoding` ([`DepthEncoding::written`]),
/// quantising metres on the way. The maps are independent cells, so they are encoded (and
/// zstd-compressed) in parallel.
pub fn encode_cells(
    maps: Maps<'_>,
    width: usize,
    plane: usize,
    encoding: DepthEncoding,
) -> Result<Vec<Vec<u8>>> {
    let zstd = match encoding {
        DepthEncoding::DxDyZigzag => false,
        DepthEncoding::DxDyZigzagZstd => true,
        other => {
            return Err(CoreError::Invalid(format!(
                "pseudo-labels are written as {DXDY_ZIGZAG_BYTEPLANES} or {DXDY_ZIGZAG_BYTEPLANES_ZSTD}, not {}",
                other.name()
            )));
        }
    };
    crate::parallel::map(
        whole_maps(maps.len(), plane, "depth")?,
        || {
            (
                vec![0u8; 2 * plane],
                Vec::new(),
                None::<zstd::bulk::Compressor<'static>>,
            )
        },
        |(planes, frame, comp), i| {
            let r = i * plane..(i + 1) * plane;
            match maps {
                Maps::Metres(d) => quantize_encode(&d[r], width, planes),
                Maps::Units(q) => encode_dxdy_planes(&q[r], width, planes),
            }
            if !zstd {
                return Ok(planes.clone());
            }
            let zerr = |e: std::io::Error| CoreError::Invalid(format!("zstd: {e}"));
            if comp.is_none() {
                *comp = Some(zstd::bulk::Compressor::new(PSEUDO_ZSTD_LEVEL).map_err(zerr)?);
                // Worst case once per thread; reused, it spares the page faults of a fresh
                // 2·H·W output buffer per map. The cell is then copied out at its size.
                frame.reserve(zstd::zstd_safe::compress_bound(planes.len()));
            }
            frame.clear();
            let c = comp.as_mut().expect("just created");
            c.compress_to_buffer(planes.as_slice(), frame).map_err(zerr)?;
            Ok(frame.clone())
        },
    )
}

/// How many maps of `plane` values `len` values are; an error unless whole.
fn whole_maps(len: usize, plane: usize, what: &str) -> Result<usize> {
    if plane == 0 || !len.is_multiple_of(plane) {
        return Err(CoreError::Invalid(format!(
            "{len} {what} values are not whole maps of {plane}"
        )));
    }
    Ok(len / plane)
}

/// N quantised confidence maps (N·`plane` bytes) → N `confidence` cells, each one zstd frame
/// when `zstd` (see [`CONFIDENCE_ENCODING_KEY`]), else the raw bytes.
pub fn encode_confidence_cells(conf: &[u8], plane: usize, zstd: bool) -> Result<Vec<Vec<u8>>> {
    crate::parallel::map(
        whole_maps(conf.len(), plane, "confidence")?,
        || (),
        |_, i| {
            let c = &conf[i * plane..(i + 1) * plane];
            if zstd {
                zstd::bulk::compress(c, PSEUDO_ZSTD_LEVEL)
                    .map_err(|e| CoreError::Invalid(format!("zstd: {e}")))
            } else {
                Ok(c.to_vec())
            }
        },
    )
}

#[cfg(test)]
mod tests;
