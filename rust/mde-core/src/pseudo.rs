//! Pseudo-label shards: one row per image, keyed like the source rows.
//!
//! Schema: `key: utf8`, `height: int32`, `width: int32`, `depth: binary` (an H·W uint16 map,
//! metres·256, 0 = invalid, encoded as the metadata's [`DEPTH_ENCODING_KEY`] says) and, when
//! confidences are written, `confidence: binary` (H·W uint8, 0–255 for 0–1; a zstd frame of it
//! when [`CONFIDENCE_ENCODING_KEY`] is [`ZSTD`]). The caller's JSON provenance goes into the
//! schema metadata under `"mde"`. Files are written through [`ShardWriter`]: temporary name,
//! footer, fsync, rename.

use std::borrow::Cow;
use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{Array, ArrayRef, BinaryArray, Int32Array, RecordBatch, StringArray};
use arrow_ipc::reader::FileReader;
use arrow_schema::{DataType, Field, Schema, SchemaRef};

use crate::error::{CoreError, Result};
use crate::shard::{Compression, ShardWriter};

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

/// Schema-metadata key naming how `depth` cells are laid out; absent means [`RAW`].
pub const DEPTH_ENCODING_KEY: &str = "depth_encoding";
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
/// Schema-metadata key saying how `confidence` cells are stored; absent means raw H·W bytes.
pub const CONFIDENCE_ENCODING_KEY: &str = "confidence_encoding";
/// A `confidence` cell that is one zstd frame of the H·W bytes.
pub const ZSTD: &str = "zstd";

/// zstd level of per-cell frames: on the planar residuals level 1 is both smaller and faster
/// than the default 3 on noisy maps, and within 6 % of its size on smooth ones.
pub const PSEUDO_ZSTD_LEVEL: i32 = 1;

/// The layout of a shard's `depth` cells, from its [`DEPTH_ENCODING_KEY`] metadata.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DepthEncoding {
    Raw,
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
        let bytes = if self == Self::DxDyZigzagZstd {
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
            Self::Raw => {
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

/// Decompress one zstd frame that must hold exactly `len` bytes into `out`.
pub fn unzstd(frame: &[u8], len: usize, out: &mut Vec<u8>) -> Result<()> {
    out.resize(len, 0); // overwritten by the frame (or an error): no clearing pass
    let got = zstd::bulk::decompress_to_buffer(frame, &mut out[..])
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
    fn len(&self) -> usize {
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
    par_map(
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

/// `f(state, i)` for `i` in `0..n`, in order, on up to `available_parallelism` scoped threads,
/// each with its own `init()` state. The threads live for this call only, not in a global pool,
/// so a process that forks (DataLoader workers, multiprocessing) never inherits dead workers.
fn par_map<S, T: Send>(
    n: usize,
    init: impl Fn() -> S + Sync,
    f: impl Fn(&mut S, usize) -> Result<T> + Sync,
) -> Result<Vec<T>> {
    let threads = std::thread::available_parallelism().map_or(1, |t| t.get()).min(n);
    if threads <= 1 {
        let mut st = init();
        return (0..n).map(|i| f(&mut st, i)).collect();
    }
    let chunk = n.div_ceil(threads);
    std::thread::scope(|sc| {
        let (init, f) = (&init, &f);
        let workers: Vec<_> = (0..threads)
            .map(|t| {
                sc.spawn(move || {
                    let mut st = init();
                    (t * chunk..((t + 1) * chunk).min(n))
                        .map(|i| f(&mut st, i))
                        .collect::<Result<Vec<T>>>()
                })
            })
            .collect();
        let mut out = Vec::with_capacity(n);
        for w in workers {
            out.extend(w.join().expect("a pseudo-label codec thread panicked")?);
        }
        Ok(out)
    })
}

/// N quantised confidence maps (N·`plane` bytes) → N `confidence` cells, each one zstd frame
/// when `zstd` (see [`CONFIDENCE_ENCODING_KEY`]), else the raw bytes.
pub fn encode_confidence_cells(conf: &[u8], plane: usize, zstd: bool) -> Result<Vec<Vec<u8>>> {
    par_map(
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

/// Confidence in [0, 1] → `round(c·255)` (clamped); non-finite → 0.
#[inline]
pub fn quantize_confidence(c: f32) -> u8 {
    if c.is_finite() {
        (c.clamp(0.0, 1.0) as f64 * 255.0).round() as u8
    } else {
        0
    }
}

pub fn pseudo_schema(with_confidence: bool, metadata: HashMap<String, String>) -> Schema {
    let mut fields = vec![
        Field::new("key", DataType::Utf8, false),
        Field::new("height", DataType::Int32, false),
        Field::new("width", DataType::Int32, false),
        Field::new("depth", DataType::Binary, false),
    ];
    if with_confidence {
        fields.push(Field::new("confidence", DataType::Binary, false));
    }
    Schema::new_with_metadata(fields, metadata)
}

/// Writes one pseudo-label shard. The file (under a temporary name) is created by the first
/// `write`, whose confidence argument fixes the schema; nothing appears under `path` until
/// `finish` succeeds, and dropping an unfinished writer removes the temporary file.
///
/// `compression` zstd (the default everywhere) compresses every cell on its own
/// ([`DXDY_ZIGZAG_BYTEPLANES_ZSTD`], confidence cells too) and leaves the Arrow file itself
/// uncompressed; lz4 compresses the Arrow buffers of each batch; none stores plain cells.
pub struct PseudoWriter {
    path: PathBuf,
    height: usize,
    width: usize,
    compression: Compression,
    metadata: HashMap<String, String>,
    writer: Option<ShardWriter>,
    with_confidence: Option<bool>,
    schema: Option<SchemaRef>,
}

impl PseudoWriter {
    pub fn create(
        path: &Path,
        height: usize,
        width: usize,
        compression: Compression,
        metadata: HashMap<String, String>,
    ) -> Result<Self> {
        if height == 0 || width == 0 || height > i32::MAX as usize || width > i32::MAX as usize {
            return Err(CoreError::Invalid(format!(
                "pseudo-label size {height}x{width} must be positive"
            )));
        }
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty())
            && !dir.is_dir()
        {
            return Err(CoreError::NotFound {
                path: dir.to_path_buf(),
            });
        }
        Ok(Self {
            path: path.to_path_buf(),
            height,
            width,
            compression,
            metadata,
            writer: None,
            with_confidence: None,
            schema: None,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn rows(&self) -> usize {
        self.writer.as_ref().map_or(0, |w| w.rows())
    }

    /// How this writer's `depth` cells are encoded (what [`encode_cells`] must produce).
    pub fn encoding(&self) -> DepthEncoding {
        DepthEncoding::written(self.compression)
    }

    /// Whether confidence cells are zstd frames.
    pub fn confidence_zstd(&self) -> bool {
        self.compression == Compression::Zstd
    }

    fn ensure_writer(&mut self, with_confidence: bool) -> Result<()> {
        match self.with_confidence {
            Some(c) if c != with_confidence => Err(CoreError::Invalid(format!(
                "{}: confidence was {} in earlier writes; every write must {}",
                self.path.display(),
                if c { "given" } else { "absent" },
                if c {
                    "pass a confidence map"
                } else {
                    "omit the confidence map"
                }
            ))),
            Some(_) => Ok(()),
            None => {
                let mut md = self.metadata.clone();
                md.insert(DEPTH_ENCODING_KEY.into(), self.encoding().name().into());
                if with_confidence && self.confidence_zstd() {
                    md.insert(CONFIDENCE_ENCODING_KEY.into(), ZSTD.into());
                }
                let schema = pseudo_schema(with_confidence, md);
                // zstd shards carry compressed cells in an uncompressed Arrow file.
                let arrow = match self.compression {
                    Compression::Zstd => Compression::None,
                    c => c,
                };
                let w = ShardWriter::create(&self.path, schema, arrow)?;
                self.schema = Some(w.schema().clone());
                self.writer = Some(w);
                self.with_confidence = Some(with_confidence);
                Ok(())
            }
        }
    }

    fn check_maps(&self, values: usize, keys: usize, what: &str) -> Result<()> {
        if values != keys * self.height * self.width {
            return Err(CoreError::Invalid(format!(
                "{what} has {values} values for {keys} keys of {}x{}",
                self.height, self.width
            )));
        }
        Ok(())
    }

    /// Append `keys.len()` rows: `depth` is N·H·W quantised values, `confidence` N·H·W bytes.
    pub fn write_quantized(
        &mut self,
        keys: &[String],
        depth: &[u16],
        confidence: Option<&[u8]>,
    ) -> Result<()> {
        self.write_maps(keys, Maps::Units(depth), confidence.map(Cow::Borrowed))
    }

    /// Quantise metres (and confidences in [0, 1]) and append.
    pub fn write(&mut self, keys: &[String], depth: &[f32], confidence: Option<&[f32]>) -> Result<()> {
        let c = confidence.map(|c| Cow::Owned(c.iter().map(|&v| quantize_confidence(v)).collect()));
        self.write_maps(keys, Maps::Metres(depth), c)
    }

    fn write_maps(
        &mut self,
        keys: &[String],
        depth: Maps<'_>,
        confidence: Option<Cow<'_, [u8]>>,
    ) -> Result<()> {
        let plane = self.height * self.width;
        self.check_maps(depth.len(), keys.len(), "depth")?;
        if let Some(c) = &confidence {
            self.check_maps(c.len(), keys.len(), "confidence")?;
        }
        let cells = encode_cells(depth, self.width, plane, self.encoding())?;
        let conf = match confidence {
            Some(c) => Some(encode_confidence_cells(&c, plane, self.confidence_zstd())?),
            None => None,
        };
        self.write_cells(keys, &cells, conf.as_deref())
    }

    /// Append rows whose cells are already encoded: `depth` from [`encode_cells`] with
    /// [`Self::encoding`], `confidence` from [`encode_confidence_cells`] with
    /// [`Self::confidence_zstd`] (e.g. encoded on other threads). One record batch per call.
    pub fn write_cells(
        &mut self,
        keys: &[String],
        depth: &[Vec<u8>],
        confidence: Option<&[Vec<u8>]>,
    ) -> Result<()> {
        let n = keys.len();
        let plane = self.height * self.width;
        let fixed = (self.encoding() != DepthEncoding::DxDyZigzagZstd).then_some(2 * plane);
        if depth.len() != n || fixed.is_some_and(|len| depth.iter().any(|c| c.len() != len)) {
            return Err(CoreError::Invalid(format!(
                "{} depth cells for {n} keys (expected {})",
                depth.len(),
                fixed.map_or("zstd frames".into(), |l| format!("{l} bytes each"))
            )));
        }
        if let Some(c) = confidence
            && (c.len() != n || (!self.confidence_zstd() && c.iter().any(|c| c.len() != plane)))
        {
            return Err(CoreError::Invalid(format!(
                "{} confidence cells for {n} keys",
                c.len()
            )));
        }
        self.ensure_writer(confidence.is_some())?;
        if n == 0 {
            return Ok(());
        }
        let mut cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from_iter_values(keys.iter())),
            Arc::new(Int32Array::from_value(self.height as i32, n)),
            Arc::new(Int32Array::from_value(self.width as i32, n)),
            Arc::new(BinaryArray::from_iter_values(depth.iter())),
        ];
        if let Some(c) = confidence {
            cols.push(Arc::new(BinaryArray::from_iter_values(c.iter())));
        }
        let schema = self.schema.clone().expect("writer created");
        let batch = RecordBatch::try_new(schema, cols)
            .map_err(|e| CoreError::shard(&self.path, format!("building batch: {e}")))?;
        self.writer.as_mut().expect("writer created").write(&batch)
    }

    /// Footer, fsync, rename. A writer that never wrote produces an empty shard (no confidence).
    pub fn finish(mut self) -> Result<usize> {
        if self.writer.is_none() {
            self.ensure_writer(false)?;
        }
        self.writer.take().expect("writer created").finish()
    }

    /// Drop the temporary file; nothing is left under the final name.
    pub fn abort(mut self) {
        self.writer.take();
    }
}

/// One row of a pseudo-label shard.
#[derive(Debug, Clone, PartialEq)]
pub struct PseudoRow {
    pub key: String,
    pub height: usize,
    pub width: usize,
    pub depth: Vec<u16>,
    pub confidence: Option<Vec<u8>>,
}

/// Read every row (tests and tools; training reads through the loader).
pub fn read_pseudo(path: &Path) -> Result<Vec<PseudoRow>> {
    let f = File::open(path).map_err(|e| CoreError::io(path, e))?;
    let r = FileReader::try_new(f, None).map_err(|e| {
        CoreError::shard(
            path,
            format!("not a readable Arrow IPC file (truncated or corrupt?): {e}"),
        )
    })?;
    let encoding =
        DepthEncoding::from_metadata(r.schema().metadata().get(DEPTH_ENCODING_KEY).map(String::as_str))
            .map_err(|e| CoreError::shard(path, e))?;
    let conf_zstd = match r
        .schema()
        .metadata()
        .get(CONFIDENCE_ENCODING_KEY)
        .map(String::as_str)
    {
        None => false,
        Some(ZSTD) => true,
        Some(other) => {
            return Err(CoreError::shard(
                path,
                format!("unknown confidence encoding {other:?} (written by a newer mde?)"),
            ));
        }
    };
    let mut out = Vec::new();
    for b in r {
        let b = b.map_err(|e| CoreError::shard(path, format!("corrupt record batch: {e}")))?;
        let col = |n: &str| {
            b.column_by_name(n)
                .ok_or_else(|| CoreError::shard(path, format!("column {n} missing")))
        };
        let bad = |n: &str| CoreError::shard(path, format!("column {n} has the wrong type"));
        let key = col("key")?
            .as_any()
            .downcast_ref::<StringArray>()
            .ok_or_else(|| bad("key"))?;
        let h = col("height")?
            .as_any()
            .downcast_ref::<Int32Array>()
            .ok_or_else(|| bad("height"))?;
        let w = col("width")?
            .as_any()
            .downcast_ref::<Int32Array>()
            .ok_or_else(|| bad("width"))?;
        let d = col("depth")?
            .as_any()
            .downcast_ref::<BinaryArray>()
            .ok_or_else(|| bad("depth"))?;
        let conf = match b.column_by_name("confidence") {
            Some(c) => Some(
                c.as_any()
                    .downcast_ref::<BinaryArray>()
                    .ok_or_else(|| bad("confidence"))?,
            ),
            None => None,
        };
        // Rows decode independently (per-cell frames), so in parallel.
        let rows: Vec<PseudoRow> = par_map(b.num_rows(), Vec::new, |scratch, i| {
            let (hh, ww) = (h.value(i).max(0) as usize, w.value(i).max(0) as usize);
            let mut depth = Vec::new();
            encoding
                .decode(d.value(i), hh, ww, &mut depth, scratch)
                .map_err(|e| CoreError::shard(path, format!("row {i}: {e}")))?;
            let confidence = match conf.filter(|c| !c.is_null(i)) {
                None => None,
                Some(c) if conf_zstd => {
                    let mut v = Vec::new();
                    unzstd(c.value(i), hh * ww, &mut v)
                        .map_err(|e| CoreError::shard(path, format!("row {i}: confidence: {e}")))?;
                    Some(v)
                }
                Some(c) => Some(c.value(i).to_vec()),
            };
            Ok(PseudoRow {
                key: key.value(i).to_string(),
                height: hh,
                width: ww,
                depth,
                confidence,
            })
        })?;
        out.extend(rows);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn read_metadata_key(p: &Path) -> Option<String> {
        crate::shard::read_metadata(p)
            .unwrap()
            .get(DEPTH_ENCODING_KEY)
            .cloned()
    }

    #[test]
    fn empty_maps_decode_to_empty() {
        for enc in [
            DepthEncoding::Raw,
            DepthEncoding::VDelta,
            DepthEncoding::DxDyZigzag,
        ] {
            for (h, w) in [(0, 0), (3, 0), (0, 5)] {
                let mut out = vec![7u16; 4];
                enc.decode(&[], h, w, &mut out, &mut Vec::new()).unwrap();
                assert!(out.is_empty(), "{enc:?} {h}x{w}");
            }
        }
    }

    #[test]
    fn quantisation() {
        assert_eq!(quantize_depth(0.0), 0);
        assert_eq!(quantize_depth(-1.0), 0);
        assert_eq!(quantize_depth(f32::NAN), 0);
        assert_eq!(quantize_depth(f32::INFINITY), 0);
        assert_eq!(quantize_depth(1e-6), 1);
        assert_eq!(quantize_depth(1.0), 256);
        assert_eq!(quantize_depth(1000.0), 65535);
        for d in [0.01f32, 3.3, 12.345, 79.99] {
            assert!((quantize_depth(d) as f32 / 256.0 - d).abs() <= 1.0 / 512.0 + 1e-6);
        }
        assert_eq!(quantize_confidence(0.5), 128);
        assert_eq!(quantize_confidence(2.0), 255);
    }

    #[test]
    fn quantisation_matches_f64_rounding() {
        // The reference: floor(d·256 + 0.5) in f64, clamped (numpy's form in pseudo_io.py).
        use rand_core::Rng;
        let mut st = crate::augment::sample_rng(3, 0, 0);
        for i in 0..300_000u32 {
            let d = match i % 3 {
                0 => crate::augment::unit(&mut st) as f32 * 300.0,
                1 => (i / 3) as f32 / 512.0, // every half-unit tie up to ~195 m
                _ => f32::from_bits(st.next_u32()),
            };
            let want = if d.is_finite() && d > 0.0 {
                ((d as f64 * 256.0 + 0.5).floor()).clamp(1.0, 65535.0) as u16
            } else {
                0
            };
            assert_eq!(quantize_depth(d), want, "{d}");
        }
    }

    /// The planar residual written out literally (i32 arithmetic, then reduced), independent of
    /// the row-wise encoder.
    fn dxdy_reference(q: &[u16], h: usize, w: usize) -> Vec<u8> {
        let at = |i: isize, j: isize| -> i32 {
            if i < 0 || j < 0 {
                0
            } else {
                q[i as usize * w + j as usize] as i32
            }
        };
        let mut out = vec![0u8; 2 * h * w];
        for i in 0..h as isize {
            for j in 0..w as isize {
                let r = (at(i, j) - at(i - 1, j) - at(i, j - 1) + at(i - 1, j - 1)).rem_euclid(65536);
                let r = r as u16 as i16 as i32; // the residual as a signed 16-bit value
                let z = if r >= 0 { 2 * r } else { -2 * r - 1 } as u16;
                let k = i as usize * w + j as usize;
                (out[k], out[h * w + k]) = (z as u8, (z >> 8) as u8);
            }
        }
        out
    }

    fn test_map(h: usize, w: usize) -> Vec<u16> {
        (0..h * w)
            .map(|i| ((i * 7919) % 65536) as u16 ^ (i as u16).rotate_left(5))
            .collect()
    }

    #[test]
    fn dxdy_zigzag_matches_reference_and_roundtrips() {
        for (h, w) in [(1, 1), (1, 7), (5, 1), (4, 6), (256, 512)] {
            let mut maps = vec![test_map(h, w), vec![0; h * w], vec![65535; h * w]];
            maps.push(
                (0..h * w)
                    .map(|i| (1000 + i % w * 3 + i / w * 5) as u16)
                    .collect(),
            ); // a plane
            for q in maps {
                let mut enc = vec![0u8; 2 * h * w];
                encode_dxdy_planes(&q, w, &mut enc);
                assert_eq!(enc, dxdy_reference(&q, h, w), "{h}x{w}");
                let mut back = vec![9; 3];
                DepthEncoding::DxDyZigzag
                    .decode(&enc, h, w, &mut back, &mut Vec::new())
                    .unwrap();
                assert_eq!(back, q);
                assert!(
                    DepthEncoding::DxDyZigzag
                        .decode(&enc[1..], h, w, &mut back, &mut Vec::new())
                        .is_err()
                );
                // The same planes as one zstd frame.
                let z = zstd::bulk::compress(&enc, PSEUDO_ZSTD_LEVEL).unwrap();
                let mut scratch = Vec::new();
                DepthEncoding::DxDyZigzagZstd
                    .decode(&z, h, w, &mut back, &mut scratch)
                    .unwrap();
                assert_eq!(back, q);
                let short = zstd::bulk::compress(&enc[1..], PSEUDO_ZSTD_LEVEL).unwrap();
                assert!(
                    DepthEncoding::DxDyZigzagZstd
                        .decode(&short, h, w, &mut back, &mut scratch)
                        .is_err()
                );
                assert!(
                    DepthEncoding::DxDyZigzagZstd
                        .decode(&z[..z.len() / 2], h, w, &mut back, &mut scratch)
                        .is_err()
                );
            }
        }
        // A plane has zero residuals past the first row and column.
        let mut enc = vec![0u8; 8];
        encode_dxdy_planes(&[10, 13, 15, 18], 2, &mut enc);
        // r = [10, 3, 5, 0] → zigzag [20, 6, 10, 0]; high bytes 0.
        assert_eq!(enc, vec![20, 6, 10, 0, 0, 0, 0, 0]);
        encode_dxdy_planes(&[10, 9, 10, 9], 2, &mut enc); // r = [10, −1, 0, 0] → [20, 1, 0, 0]
        assert_eq!(enc, vec![20, 1, 0, 0, 0, 0, 0, 0]);
    }

    #[test]
    fn fused_quantize_encode_equals_two_steps() {
        let (h, w) = (37, 53);
        let mut st = crate::augment::sample_rng(5, 0, 0);
        let d: Vec<f32> = (0..h * w)
            .map(|i| match i % 7 {
                0 => 0.0,
                1 => f32::NAN,
                _ => crate::augment::unit(&mut st) as f32 * 90.0,
            })
            .collect();
        let q: Vec<u16> = d.iter().map(|&x| quantize_depth(x)).collect();
        let mut two = vec![0u8; 2 * h * w];
        encode_dxdy_planes(&q, w, &mut two);
        let mut fused = vec![0u8; 2 * h * w];
        quantize_encode(&d, w, &mut fused);
        assert_eq!(fused, two);
        // encode_cells: metres and units give the same cells, zstd ones decode to them.
        let plain = DepthEncoding::DxDyZigzag;
        assert_eq!(
            encode_cells(Maps::Metres(&d), w, h * w, plain).unwrap(),
            vec![two.clone()]
        );
        assert_eq!(
            encode_cells(Maps::Units(&q), w, h * w, plain).unwrap(),
            vec![two.clone()]
        );
        let z = encode_cells(Maps::Metres(&d), w, h * w, DepthEncoding::DxDyZigzagZstd).unwrap();
        let mut planes = Vec::new();
        unzstd(&z[0], 2 * h * w, &mut planes).unwrap();
        assert_eq!(planes, two);
        assert!(encode_cells(Maps::Units(&q[1..]), w, h * w, plain).is_err());
        assert!(encode_cells(Maps::Units(&q), w, h * w, DepthEncoding::Raw).is_err());
    }

    #[test]
    fn older_encodings_still_decode() {
        let (h, w) = (4, 6);
        let q = test_map(h, w);
        let raw: Vec<u8> = q.iter().flat_map(|v| v.to_le_bytes()).collect();
        // vdelta_byteplanes: row minus the row above, low bytes then high bytes.
        let mut vd = vec![0u8; 2 * h * w];
        for k in 0..h * w {
            let d = q[k].wrapping_sub(if k >= w { q[k - w] } else { 0 });
            (vd[k], vd[h * w + k]) = (d as u8, (d >> 8) as u8);
        }
        for (enc, cell) in [(DepthEncoding::Raw, &raw), (DepthEncoding::VDelta, &vd)] {
            let mut back = Vec::new();
            enc.decode(cell, h, w, &mut back, &mut Vec::new()).unwrap();
            assert_eq!(back, q, "{enc:?}");
            assert_eq!(DepthEncoding::from_metadata(Some(enc.name())), Ok(enc));
        }
        assert_eq!(DepthEncoding::from_metadata(None), Ok(DepthEncoding::Raw));
        assert!(
            DepthEncoding::from_metadata(Some("zfp"))
                .unwrap_err()
                .contains("newer mde")
        );
    }

    #[test]
    fn roundtrip_abort_and_schema_consistency() {
        let dir = tempfile::tempdir().unwrap();
        for (i, c) in [Compression::None, Compression::Lz4, Compression::Zstd]
            .into_iter()
            .enumerate()
        {
            let p = dir.path().join(format!("p{i}.arrow"));
            let md = HashMap::from([("mde".to_string(), "{\"generation\":1}".to_string())]);
            let mut w = PseudoWriter::create(&p, 2, 3, c, md).unwrap();
            let keys = vec!["a".to_string(), "b".to_string()];
            let depth: Vec<f32> = (0..12).map(|v| v as f32 * 0.7).collect();
            let conf: Vec<f32> = (0..12).map(|v| v as f32 / 11.0).collect();
            w.write(&keys, &depth, Some(&conf)).unwrap();
            assert!(
                w.write(&keys, &depth, None).is_err(),
                "schema is fixed by the first write"
            );
            assert!(!p.exists());
            assert_eq!(w.finish().unwrap(), 2);
            let rows = read_pseudo(&p).unwrap();
            assert_eq!(rows.len(), 2);
            assert_eq!(rows[1].key, "b");
            assert_eq!(rows[1].depth[0], quantize_depth(6.0 * 0.7));
            assert_eq!(
                rows[0].depth,
                depth[..6].iter().map(|&d| quantize_depth(d)).collect::<Vec<_>>()
            );
            let want = DepthEncoding::written(c).name().to_string();
            assert_eq!(read_metadata_key(&p), Some(want));
            let conf_md = crate::shard::read_metadata(&p)
                .unwrap()
                .get(CONFIDENCE_ENCODING_KEY)
                .cloned();
            assert_eq!(conf_md, (c == Compression::Zstd).then(|| ZSTD.to_string()));
            assert_eq!(rows[1].confidence.as_ref().unwrap()[5], 255);
            assert_eq!(rows[0].confidence.as_ref().unwrap()[0], 0);
        }
        let p = dir.path().join("aborted.arrow");
        let mut w = PseudoWriter::create(&p, 2, 2, Compression::Zstd, HashMap::new()).unwrap();
        w.write(&["k".to_string()], &[1.0; 4], None).unwrap();
        w.abort();
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 3);
    }
}
