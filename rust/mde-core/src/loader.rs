//! The training loader: shuffled, rank-sharded, augmented batches streamed from Arrow IPC shards.
//!
//! * **Index, not data.** Opening a loader reads only each shard's footer, the small metadata
//!   message of every record batch, and the `key`/`height`/`width` columns. Images and depth
//!   are read on demand, one row at a time: from an uncompressed shard by reading exactly the
//!   row's bytes (`pread`), from a compressed one by decompressing that batch's column into a
//!   small byte-bounded cache. Memory therefore stays flat however many shards there are.
//! * **Determinism.** An epoch's order is a pure function of `(seed, epoch)`; every sample's
//!   augmentation of `(seed, epoch, seed_index)` (see [`crate::augment`]). Neither depends on
//!   thread scheduling, prefetch depth or world size.
//! * **Rank sharding.** Every rank computes the same global order `perm` and takes
//!   `perm[rank::world_size]`, truncated to `len(perm) / world_size` samples, so all ranks run
//!   the same number of steps; the `len % world_size` samples at the end of the permutation are
//!   skipped in that epoch (a different few each epoch).
//! * **Threads and fork.** The rayon pool and the caches belong to the loader and are created
//!   lazily for the current process id; after a `fork` the child builds its own on first use
//!   and never touches the parent's (which do not exist in the child). An iterator created
//!   before a fork cannot be used in the child (its producer thread is not there).

use std::collections::HashMap;
use std::fs::File;
use std::io::Read;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use arrow_schema::{DataType, Schema};
use crossbeam_channel::{Receiver, RecvTimeoutError, Sender, bounded};
use rayon::prelude::*;

use crate::augment::{
    AugmentConfig, AugmentParams, Normalize, augment_depth_metres_with, augment_image_with, keyed_rng,
    sample_rng,
};
use crate::error::{CoreError, Result};
use crate::resize::{SparseResize, resize_sparse};

// ---------------------------------------------------------------------------------------------
// Random access into Arrow IPC files, one buffer (or one row) at a time.
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Codec {
    Lz4,
    Zstd,
}

/// A byte range in the file.
#[derive(Debug, Clone, Copy, Default)]
struct Range {
    off: u64,
    len: u64,
}

/// The columns the loader reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Col {
    Key = 0,
    Height = 1,
    Width = 2,
    Image = 3,
    Depth = 4,
}
const NCOL: usize = 5;
const COL_NAMES: [&str; NCOL] = ["key", "height", "width", "image", "depth"];

#[derive(Debug, Clone, Copy)]
enum Kind {
    /// utf8/binary: validity, offsets (i32, or i64 when `wide`), values.
    Var { wide: bool },
    /// A fixed-width primitive of `width` bytes: validity, values.
    Fixed { width: usize },
}

#[derive(Debug, Clone, Copy)]
struct ColLoc {
    kind: Kind,
    len: u64,
    nulls: u64,
    bufs: [Range; 3],
}

#[derive(Debug, Clone)]
struct BatchLoc {
    rows: u64,
    codec: Option<Codec>,
    cols: [Option<ColLoc>; NCOL],
}

/// The index of one shard file: where every record batch's column buffers are.
#[derive(Debug)]
struct ShardFile {
    path: PathBuf,
    batches: Vec<BatchLoc>,
    /// Cumulative row starts, `batches.len() + 1` entries.
    starts: Vec<u64>,
    has: [bool; NCOL],
    /// The layout of the `depth` cells (raw uint16 in prepared shards).
    depth_encoding: crate::pseudo::DepthEncoding,
}

impl ShardFile {
    fn rows(&self) -> u64 {
        *self.starts.last().unwrap_or(&0)
    }
    fn locate(&self, row: u64) -> (usize, usize) {
        let b = self.starts.partition_point(|&s| s <= row) - 1;
        (b, (row - self.starts[b]) as usize)
    }
}

fn sherr(path: &Path, msg: impl Into<String>) -> CoreError {
    CoreError::shard(path, msg)
}

fn read_at(f: &File, path: &Path, off: u64, len: u64) -> Result<Vec<u8>> {
    let mut v = vec![0u8; len as usize];
    f.read_exact_at(&mut v, off).map_err(|e| {
        sherr(
            path,
            format!("cannot read {len} bytes at offset {off} (truncated file?): {e}"),
        )
    })?;
    Ok(v)
}

/// (field nodes, buffers) a column of this type occupies in a record batch message.
fn layout(dt: &DataType) -> Option<(usize, usize)> {
    use DataType::*;
    Some(match dt {
        Null => (1, 0),
        Boolean
        | Int8
        | Int16
        | Int32
        | Int64
        | UInt8
        | UInt16
        | UInt32
        | UInt64
        | Float16
        | Float32
        | Float64
        | Timestamp(_, _)
        | Date32
        | Date64
        | Time32(_)
        | Time64(_)
        | Duration(_)
        | Interval(_)
        | Decimal32(_, _)
        | Decimal64(_, _)
        | Decimal128(_, _)
        | Decimal256(_, _)
        | FixedSizeBinary(_)
        | Dictionary(_, _) => (1, 2),
        Utf8 | Binary | LargeUtf8 | LargeBinary => (1, 3),
        List(f) | LargeList(f) | Map(f, _) => {
            let (n, b) = layout(f.data_type())?;
            (n + 1, b + 2)
        }
        FixedSizeList(f, _) => {
            let (n, b) = layout(f.data_type())?;
            (n + 1, b + 1)
        }
        Struct(fs) => {
            let mut acc = (1, 1);
            for f in fs {
                let (n, b) = layout(f.data_type())?;
                acc = (acc.0 + n, acc.1 + b);
            }
            acc
        }
        _ => return None,
    })
}

/// For each column the loader wants: (field node index, first buffer index, kind).
fn column_plan(schema: &Schema, path: &Path) -> Result<[Option<(usize, usize, Kind)>; NCOL]> {
    let mut plan = [None; NCOL];
    let (mut node, mut buf) = (0usize, 0usize);
    for field in schema.fields() {
        let want = COL_NAMES.iter().position(|n| *n == field.name());
        if let Some(i) = want {
            let kind = match (i, field.data_type()) {
                (0, DataType::Utf8) => Kind::Var { wide: false },
                (0, DataType::LargeUtf8) => Kind::Var { wide: true },
                (1 | 2, DataType::Int32) => Kind::Fixed { width: 4 },
                (3 | 4, DataType::Binary) => Kind::Var { wide: false },
                (3 | 4, DataType::LargeBinary) => Kind::Var { wide: true },
                (_, dt) => {
                    return Err(sherr(
                        path,
                        format!(
                            "column {} has type {dt}, which the loader cannot read",
                            field.name()
                        ),
                    ));
                }
            };
            plan[i] = Some((node, buf, kind));
        }
        match layout(field.data_type()) {
            Some((n, b)) => {
                node += n;
                buf += b;
            }
            None => {
                // Columns after an unsupported one cannot be located; fine if we need none of them.
                if plan.iter().filter(|p| p.is_some()).count()
                    < schema
                        .fields()
                        .iter()
                        .filter(|f| COL_NAMES.contains(&f.name().as_str()))
                        .count()
                {
                    return Err(sherr(
                        path,
                        format!(
                            "column {} has unsupported type {}",
                            field.name(),
                            field.data_type()
                        ),
                    ));
                }
                break;
            }
        }
    }
    Ok(plan)
}

fn parse_shard(path: &Path) -> Result<ShardFile> {
    let f = File::open(path).map_err(|e| CoreError::io(path, e))?;
    let size = f.metadata().map_err(|e| CoreError::io(path, e))?.len();
    if size < 18 {
        return Err(sherr(
            path,
            format!("not an Arrow IPC file: only {size} bytes (truncated?)"),
        ));
    }
    if read_at(&f, path, 0, 6)? != b"ARROW1" {
        return Err(sherr(path, "not an Arrow IPC file (bad leading magic)"));
    }
    let tail: [u8; 10] = read_at(&f, path, size - 10, 10)?.try_into().expect("10 bytes");
    let footer_len = arrow_ipc::reader::read_footer_length(tail).map_err(|e| {
        sherr(
            path,
            format!("no Arrow IPC footer (truncated or unfinished file?): {e}"),
        )
    })? as u64;
    if footer_len + 18 > size {
        return Err(sherr(
            path,
            format!("footer length {footer_len} exceeds the file size {size} (corrupt)"),
        ));
    }
    let data_end = size - 10 - footer_len;
    let fb = read_at(&f, path, data_end, footer_len)?;
    let footer = arrow_ipc::root_as_footer(&fb).map_err(|e| sherr(path, format!("corrupt footer: {e}")))?;
    let schema = footer
        .schema()
        .ok_or_else(|| sherr(path, "footer has no schema"))
        .and_then(|s| {
            arrow_ipc::convert::try_fb_to_schema(s).map_err(|e| sherr(path, format!("corrupt schema: {e}")))
        })?;
    let plan = column_plan(&schema, path)?;
    let depth_encoding = crate::pseudo::DepthEncoding::from_metadata(
        schema
            .metadata()
            .get(crate::pseudo::DEPTH_ENCODING_KEY)
            .map(String::as_str),
    )
    .map_err(|e| sherr(path, e))?;
    let blocks = footer
        .recordBatches()
        .ok_or_else(|| sherr(path, "footer lists no record batches"))?;
    let mut batches = Vec::with_capacity(blocks.len());
    let mut starts = vec![0u64];
    for (bi, block) in blocks.iter().enumerate() {
        let bad = |m: String| sherr(path, format!("record batch {bi}: {m}"));
        let (off, meta_len, body_len) = (block.offset(), block.metaDataLength() as i64, block.bodyLength());
        if off < 8 || meta_len < 8 || body_len < 0 || (off + meta_len + body_len) as u64 > data_end {
            return Err(bad(format!(
                "block at {off} (+{meta_len}+{body_len}) lies outside the data (truncated or corrupt)"
            )));
        }
        let meta = read_at(&f, path, off as u64, meta_len as u64)?;
        let (start, n) = if meta[..4] == [0xFF; 4] {
            (8usize, i32::from_le_bytes(meta[4..8].try_into().unwrap()))
        } else {
            (4usize, i32::from_le_bytes(meta[..4].try_into().unwrap()))
        };
        if n < 0 || start + n as usize > meta.len() {
            return Err(bad(format!("metadata length {n} is inconsistent (corrupt)")));
        }
        let msg = arrow_ipc::root_as_message(&meta[start..start + n as usize])
            .map_err(|e| bad(format!("corrupt message: {e}")))?;
        let rb = msg
            .header_as_record_batch()
            .ok_or_else(|| bad("block is not a record batch".into()))?;
        let codec = match rb.compression().map(|c| c.codec()) {
            None => None,
            Some(arrow_ipc::CompressionType::LZ4_FRAME) => Some(Codec::Lz4),
            Some(arrow_ipc::CompressionType::ZSTD) => Some(Codec::Zstd),
            Some(c) => return Err(bad(format!("unsupported compression {c:?}"))),
        };
        let nodes = rb.nodes().ok_or_else(|| bad("no field nodes".into()))?;
        let bufs = rb.buffers().ok_or_else(|| bad("no buffers".into()))?;
        let body = (off + meta_len) as u64;
        let mut cols = [None; NCOL];
        for (ci, p) in plan.iter().enumerate() {
            let Some((ni, b0, kind)) = *p else { continue };
            let nb = match kind {
                Kind::Var { .. } => 3,
                Kind::Fixed { .. } => 2,
            };
            if ni >= nodes.len() || b0 + nb > bufs.len() {
                return Err(bad(format!(
                    "column {} is missing from the message (corrupt)",
                    COL_NAMES[ci]
                )));
            }
            let node = nodes.get(ni);
            let mut r = [Range::default(); 3];
            for (k, slot) in r.iter_mut().enumerate().take(nb) {
                let b = bufs.get(b0 + k);
                if b.offset() < 0 || b.length() < 0 || b.offset() + b.length() > body_len {
                    return Err(bad(format!(
                        "column {} buffer {k} lies outside the batch body (corrupt)",
                        COL_NAMES[ci]
                    )));
                }
                *slot = Range {
                    off: body + b.offset() as u64,
                    len: b.length() as u64,
                };
            }
            if node.length() != rb.length() || node.null_count() < 0 {
                return Err(bad(format!(
                    "column {} has {} rows, the batch {}",
                    COL_NAMES[ci],
                    node.length(),
                    rb.length()
                )));
            }
            cols[ci] = Some(ColLoc {
                kind,
                len: node.length() as u64,
                nulls: node.null_count() as u64,
                bufs: r,
            });
        }
        if rb.length() < 0 {
            return Err(bad("negative row count".into()));
        }
        starts.push(starts.last().unwrap() + rb.length() as u64);
        batches.push(BatchLoc {
            rows: rb.length() as u64,
            codec,
            cols,
        });
    }
    let mut has = [false; NCOL];
    for (i, p) in plan.iter().enumerate() {
        has[i] = p.is_some();
    }
    Ok(ShardFile {
        path: path.to_path_buf(),
        batches,
        starts,
        has,
        depth_encoding,
    })
}

fn decompress(path: &Path, raw: Vec<u8>, codec: Option<Codec>) -> Result<Vec<u8>> {
    let Some(codec) = codec else { return Ok(raw) };
    if raw.is_empty() {
        return Ok(raw);
    }
    if raw.len() < 8 {
        return Err(sherr(
            path,
            "compressed buffer shorter than its length prefix (corrupt)",
        ));
    }
    let n = i64::from_le_bytes(raw[..8].try_into().unwrap());
    if n == -1 {
        let mut raw = raw;
        raw.drain(..8);
        return Ok(raw);
    }
    if n < 0 {
        return Err(sherr(path, format!("invalid uncompressed length {n} (corrupt)")));
    }
    let n = n as usize;
    let out = match codec {
        Codec::Zstd => {
            zstd::bulk::decompress(&raw[8..], n).map_err(|e| sherr(path, format!("zstd: {e} (corrupt)")))?
        }
        Codec::Lz4 => {
            let mut v = Vec::with_capacity(n);
            lz4_flex::frame::FrameDecoder::new(&raw[8..])
                .read_to_end(&mut v)
                .map_err(|e| sherr(path, format!("lz4: {e} (corrupt)")))?;
            v
        }
    };
    if out.len() != n {
        return Err(sherr(
            path,
            format!("decompressed {} bytes, expected {n} (corrupt)", out.len()),
        ));
    }
    Ok(out)
}

fn read_buffer(f: &File, path: &Path, r: Range, codec: Option<Codec>) -> Result<Vec<u8>> {
    if r.len == 0 {
        return Ok(Vec::new());
    }
    decompress(path, read_at(f, path, r.off, r.len)?, codec)
}

/// A whole decoded variable-width column of one batch.
struct VarCol {
    validity: Vec<u8>,
    offsets: Vec<u8>,
    values: Vec<u8>,
    wide: bool,
    nulls: u64,
    len: u64,
}

impl VarCol {
    fn read(f: &File, path: &Path, c: &ColLoc, codec: Option<Codec>) -> Result<Self> {
        let Kind::Var { wide } = c.kind else {
            unreachable!("VarCol of a fixed column")
        };
        Ok(Self {
            validity: if c.nulls > 0 {
                read_buffer(f, path, c.bufs[0], codec)?
            } else {
                Vec::new()
            },
            offsets: read_buffer(f, path, c.bufs[1], codec)?,
            values: read_buffer(f, path, c.bufs[2], codec)?,
            wide,
            nulls: c.nulls,
            len: c.len,
        })
    }
    fn bytes(&self) -> usize {
        self.validity.len() + self.offsets.len() + self.values.len()
    }
    fn offset(&self, i: usize) -> Option<i64> {
        if self.wide {
            self.offsets
                .get(i * 8..i * 8 + 8)
                .map(|b| i64::from_le_bytes(b.try_into().unwrap()))
        } else {
            self.offsets
                .get(i * 4..i * 4 + 4)
                .map(|b| i32::from_le_bytes(b.try_into().unwrap()) as i64)
        }
    }
    fn get(&self, path: &Path, r: usize) -> Result<Option<&[u8]>> {
        if r as u64 >= self.len {
            return Err(sherr(
                path,
                format!("row {r} beyond the batch ({} rows)", self.len),
            ));
        }
        if self.nulls > 0
            && !self.validity.is_empty()
            && self.validity.get(r / 8).is_some_and(|b| b & (1 << (r % 8)) == 0)
        {
            return Ok(None);
        }
        match (self.offset(r), self.offset(r + 1)) {
            (Some(a), Some(b)) if 0 <= a && a <= b && b as usize <= self.values.len() => {
                Ok(Some(&self.values[a as usize..b as usize]))
            }
            _ => Err(sherr(path, format!("row {r}: offsets out of range (corrupt)"))),
        }
    }
}

/// A reusable destination for one cell's bytes: raw bytes, or little-endian u16 values read
/// straight into their final buffer.
trait CellBuf {
    fn bytes_mut(&mut self, n: usize, path: &Path) -> Result<&mut [u8]>;
    fn finish(&mut self) {}
}

impl CellBuf for Vec<u8> {
    fn bytes_mut(&mut self, n: usize, _: &Path) -> Result<&mut [u8]> {
        // The caller overwrites every byte: only a change of length touches memory here (cells
        // of a split are usually all the same size, so this is free from the second on).
        self.resize(n, 0);
        Ok(self)
    }
}

impl CellBuf for Vec<u16> {
    fn bytes_mut(&mut self, n: usize, path: &Path) -> Result<&mut [u8]> {
        if !n.is_multiple_of(2) {
            return Err(sherr(
                path,
                format!("a uint16 map cannot have {n} bytes (corrupt)"),
            ));
        }
        self.resize(n / 2, 0);
        Ok(bytemuck::cast_slice_mut(self))
    }
    fn finish(&mut self) {
        if cfg!(target_endian = "big") {
            for v in self.iter_mut() {
                *v = u16::from_le(*v);
            }
        }
    }
}

/// Read row `r` of a variable-width column of an *uncompressed* batch into `buf`: exactly its
/// bytes. Returns false for a null.
fn read_var_row(f: &File, path: &Path, c: &ColLoc, r: usize, buf: &mut impl CellBuf) -> Result<bool> {
    let Kind::Var { wide } = c.kind else {
        unreachable!("var read of a fixed column")
    };
    if r as u64 >= c.len {
        return Err(sherr(path, format!("row {r} beyond the batch ({} rows)", c.len)));
    }
    if c.nulls > 0 && c.bufs[0].len > (r / 8) as u64 {
        let mut b = [0u8; 1];
        f.read_exact_at(&mut b, c.bufs[0].off + (r / 8) as u64)
            .map_err(|e| {
                sherr(
                    path,
                    format!("cannot read the validity bitmap (truncated file?): {e}"),
                )
            })?;
        if b[0] & (1 << (r % 8)) == 0 {
            return Ok(false);
        }
    }
    let ow: u64 = if wide { 8 } else { 4 };
    if (r as u64 + 2) * ow > c.bufs[1].len {
        return Err(sherr(
            path,
            format!("row {r}: offsets buffer too short (corrupt)"),
        ));
    }
    let mut o = [0u8; 16];
    let o = &mut o[..2 * ow as usize];
    f.read_exact_at(o, c.bufs[1].off + r as u64 * ow)
        .map_err(|e| sherr(path, format!("cannot read offsets (truncated file?): {e}")))?;
    let (a, b) = if wide {
        (
            i64::from_le_bytes(o[..8].try_into().unwrap()),
            i64::from_le_bytes(o[8..].try_into().unwrap()),
        )
    } else {
        (
            i32::from_le_bytes(o[..4].try_into().unwrap()) as i64,
            i32::from_le_bytes(o[4..].try_into().unwrap()) as i64,
        )
    };
    if a < 0 || a > b || b as u64 > c.bufs[2].len {
        return Err(sherr(
            path,
            format!("row {r}: value offsets {a}..{b} out of range (corrupt)"),
        ));
    }
    let n = (b - a) as usize;
    let dst = buf.bytes_mut(n, path)?;
    f.read_exact_at(dst, c.bufs[2].off + a as u64).map_err(|e| {
        sherr(
            path,
            format!(
                "cannot read {n} bytes at {} (truncated file?): {e}",
                c.bufs[2].off + a as u64
            ),
        )
    })?;
    buf.finish();
    Ok(true)
}

fn read_i32_col(f: &File, path: &Path, c: &ColLoc, codec: Option<Codec>) -> Result<Vec<i32>> {
    let Kind::Fixed { width: 4 } = c.kind else {
        unreachable!("i32 read of another column")
    };
    let v = read_buffer(f, path, c.bufs[1], codec)?;
    if (v.len() as u64) < c.len * 4 {
        return Err(sherr(path, "int32 column shorter than its row count (corrupt)"));
    }
    Ok(v.chunks_exact(4)
        .take(c.len as usize)
        .map(|b| i32::from_le_bytes(b.try_into().unwrap()))
        .collect())
}

// ---------------------------------------------------------------------------------------------
// Datasets: sources, their shards, the key join with pseudo-label generations.
// ---------------------------------------------------------------------------------------------

/// One source of rows: a split directory (manifest.json + shards), optionally taking its depth
/// from a pseudo-label generation (`depth_from`, joined by key).
#[derive(Debug, Clone)]
pub struct SourceSpec {
    pub path: PathBuf,
    pub depth_from: Option<PathBuf>,
    /// Relative sampling rate of this source's rows (1 = as often as any other row).
    pub weight: f64,
}

/// Shards of a split, in manifest order, with the row counts and sizes the manifest promises.
/// A shard file with the row count and byte size its manifest entry promises.
type ShardEntry = (PathBuf, Option<u64>, Option<u64>);

fn split_files(dir: &Path) -> Result<Vec<ShardEntry>> {
    if dir.is_file() {
        return Ok(vec![(dir.to_path_buf(), None, None)]);
    }
    if !dir.is_dir() {
        return Err(CoreError::NotFound {
            path: dir.to_path_buf(),
        });
    }
    let man = dir.join("manifest.json");
    if man.is_file() {
        let text = std::fs::read_to_string(&man).map_err(|e| CoreError::io(&man, e))?;
        let v: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| CoreError::shard(&man, format!("corrupt manifest: {e}")))?;
        if v.get("complete") == Some(&serde_json::Value::Bool(false)) {
            return Err(CoreError::shard(
                &man,
                "split is incomplete (an interrupted prepare or labelling run?)",
            ));
        }
        let shards = v
            .get("shards")
            .and_then(|s| s.as_array())
            .ok_or_else(|| CoreError::shard(&man, "manifest has no \"shards\" list"))?;
        let mut out = Vec::with_capacity(shards.len());
        for (i, e) in shards.iter().enumerate() {
            let file = e
                .get("file")
                .and_then(|f| f.as_str())
                .ok_or_else(|| CoreError::shard(&man, format!("shard entry {i} has no \"file\"")))?;
            out.push((
                dir.join(file),
                e.get("rows").and_then(|r| r.as_u64()),
                e.get("bytes").and_then(|b| b.as_u64()),
            ));
        }
        return Ok(out);
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| CoreError::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "arrow") && !p.to_string_lossy().contains(".tmp"))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(CoreError::NotFound { path: man });
    }
    Ok(files.into_iter().map(|p| (p, None, None)).collect())
}

/// Keys (one arena) and stored sizes of a run of rows.
#[derive(Default)]
struct RowMeta {
    arena: String,
    ends: Vec<u64>,
    sizes: Vec<[u32; 2]>,
}

impl RowMeta {
    fn key(&self, i: usize) -> &str {
        let a = if i == 0 { 0 } else { self.ends[i - 1] as usize };
        &self.arena[a..self.ends[i] as usize]
    }
    fn len(&self) -> usize {
        self.ends.len()
    }
}

/// Open and index a split's shards; read keys and sizes. Returns file indices into `files`.
fn index_split(
    dir: &Path,
    need: &[Col],
    files: &mut Vec<ShardFile>,
    meta: &mut RowMeta,
) -> Result<(Vec<usize>, Vec<u64>)> {
    let mut ids = Vec::new();
    let mut starts = vec![0u64];
    for (path, rows, bytes) in split_files(dir)? {
        if let Some(b) = bytes {
            let actual = std::fs::metadata(&path)
                .map_err(|e| CoreError::io(&path, e))?
                .len();
            if actual != b {
                return Err(sherr(
                    &path,
                    format!("{actual} bytes but the manifest says {b} (truncated or replaced?)"),
                ));
            }
        }
        let sf = parse_shard(&path)?;
        for c in need {
            if !sf.has[*c as usize] {
                return Err(sherr(&path, format!("column {} missing", COL_NAMES[*c as usize])));
            }
        }
        if let Some(r) = rows
            && r != sf.rows()
        {
            return Err(sherr(
                &path,
                format!("{} rows but the manifest says {r}", sf.rows()),
            ));
        }
        let f = File::open(&path).map_err(|e| CoreError::io(&path, e))?;
        for b in &sf.batches {
            let key = VarCol::read(&f, &path, b.cols[Col::Key as usize].as_ref().unwrap(), b.codec)?;
            let h = read_i32_col(&f, &path, b.cols[Col::Height as usize].as_ref().unwrap(), b.codec)?;
            let w = read_i32_col(&f, &path, b.cols[Col::Width as usize].as_ref().unwrap(), b.codec)?;
            for r in 0..b.rows as usize {
                let k = key.get(&path, r)?.ok_or_else(|| sherr(&path, "null key"))?;
                let k = std::str::from_utf8(k).map_err(|_| sherr(&path, "key is not UTF-8 (corrupt)"))?;
                if h[r] <= 0 || w[r] <= 0 {
                    return Err(sherr(&path, format!("row {k:?} has size {}x{}", h[r], w[r])));
                }
                meta.arena.push_str(k);
                meta.ends.push(meta.arena.len() as u64);
                meta.sizes.push([h[r] as u32, w[r] as u32]);
            }
        }
        starts.push(starts.last().unwrap() + sf.rows());
        ids.push(files.len());
        files.push(sf);
    }
    Ok((ids, starts))
}

struct Join {
    path: PathBuf,
    files: Vec<usize>,
    starts: Vec<u64>,
    sizes: Vec<[u32; 2]>,
    /// For each row of the source, its row in the pseudo-label generation.
    rows_for: Vec<u64>,
}

struct SourceIndex {
    path: PathBuf,
    files: Vec<usize>,
    starts: Vec<u64>,
    /// First global row id of this source.
    first: u64,
    rows: u64,
    weight: f64,
    depth_from: Option<Join>,
}

/// Where a global row lives.
struct Loc {
    source: usize,
    local: u64,
    file: usize,
    batch: usize,
    row: usize,
}

fn locate_in(files: &[ShardFile], ids: &[usize], starts: &[u64], local: u64) -> (usize, usize, usize) {
    let s = starts.partition_point(|&x| x <= local) - 1;
    let fid = ids[s];
    let (b, r) = files[fid].locate(local - starts[s]);
    (fid, b, r)
}

/// The immutable index of all sources. Shared by every thread; holds no locks.
pub struct Dataset {
    files: Vec<ShardFile>,
    sources: Vec<SourceIndex>,
    meta: RowMeta,
}

impl Dataset {
    pub fn open(specs: &[SourceSpec]) -> Result<Self> {
        if specs.is_empty() {
            return Err(CoreError::Invalid("the loader needs at least one source".into()));
        }
        let mut files = Vec::new();
        let mut meta = RowMeta::default();
        let mut sources = Vec::new();
        for s in specs {
            if !(s.weight.is_finite() && s.weight >= 0.0) {
                return Err(CoreError::Invalid(format!(
                    "{}: weight {} must be finite and >= 0",
                    s.path.display(),
                    s.weight
                )));
            }
            let first = meta.len() as u64;
            let (ids, starts) = index_split(
                &s.path,
                &[Col::Key, Col::Height, Col::Width, Col::Image],
                &mut files,
                &mut meta,
            )?;
            let rows = *starts.last().unwrap();
            let depth_from = match &s.depth_from {
                None => None,
                Some(dp) => {
                    let mut pm = RowMeta::default();
                    let (pids, pstarts) = index_split(
                        dp,
                        &[Col::Key, Col::Height, Col::Width, Col::Depth],
                        &mut files,
                        &mut pm,
                    )?;
                    let mut by_key: HashMap<&str, u64> = HashMap::with_capacity(pm.len());
                    for i in 0..pm.len() {
                        by_key.insert(pm.key(i), i as u64);
                    }
                    let mut rows_for = Vec::with_capacity(rows as usize);
                    let mut missing = Vec::new();
                    for i in first..first + rows {
                        match by_key.get(meta.key(i as usize)) {
                            Some(&r) => rows_for.push(r),
                            None => {
                                missing.push(meta.key(i as usize).to_string());
                                rows_for.push(0);
                            }
                        }
                    }
                    if !missing.is_empty() {
                        return Err(CoreError::shard(
                            dp,
                            format!(
                                "{} of the {rows} keys of {} have no pseudo-label here, e.g. {:?}",
                                missing.len(),
                                s.path.display(),
                                &missing[..missing.len().min(3)]
                            ),
                        ));
                    }
                    drop(by_key);
                    Some(Join {
                        path: dp.clone(),
                        files: pids,
                        starts: pstarts,
                        sizes: pm.sizes,
                        rows_for,
                    })
                }
            };
            sources.push(SourceIndex {
                path: s.path.clone(),
                files: ids,
                starts,
                first,
                rows,
                weight: s.weight,
                depth_from,
            });
        }
        Ok(Self { files, sources, meta })
    }

    pub fn num_rows(&self) -> u64 {
        self.meta.len() as u64
    }
    pub fn num_sources(&self) -> usize {
        self.sources.len()
    }
    pub fn source_rows(&self, s: usize) -> u64 {
        self.sources[s].rows
    }
    pub fn source_path(&self, s: usize) -> &Path {
        &self.sources[s].path
    }
    pub fn source_depth_from(&self, s: usize) -> Option<&Path> {
        self.sources[s].depth_from.as_ref().map(|j| j.path.as_path())
    }
    pub fn key(&self, row: u64) -> &str {
        self.meta.key(row as usize)
    }
    /// Stored (height, width) of a row.
    pub fn size(&self, row: u64) -> (usize, usize) {
        let [h, w] = self.meta.sizes[row as usize];
        (h as usize, w as usize)
    }
    pub fn source_of(&self, row: u64) -> usize {
        self.sources.partition_point(|s| s.first <= row) - 1
    }
    fn locate(&self, row: u64) -> Loc {
        let source = self.source_of(row);
        let s = &self.sources[source];
        let local = row - s.first;
        let (file, batch, r) = locate_in(&self.files, &s.files, &s.starts, local);
        Loc {
            source,
            local,
            file,
            batch,
            row: r,
        }
    }

    /// Bytes of a variable-width cell into `buf` (false = null).
    fn read_var(
        &self,
        rt: &Runtime,
        file: usize,
        batch: usize,
        row: usize,
        col: Col,
        buf: &mut impl CellBuf,
    ) -> Result<bool> {
        let sf = &self.files[file];
        let b = &sf.batches[batch];
        let c = b.cols[col as usize]
            .as_ref()
            .ok_or_else(|| sherr(&sf.path, format!("column {} missing", COL_NAMES[col as usize])))?;
        let f = rt.files.get(file, &sf.path)?;
        match b.codec {
            None => read_var_row(&f, &sf.path, c, row, buf),
            Some(_) => {
                let key = (file, batch, col as usize);
                let vc = match rt.cols.get(&key) {
                    Some(v) => v,
                    None => {
                        let v = Arc::new(VarCol::read(&f, &sf.path, c, b.codec)?);
                        rt.cols.insert(key, v.clone());
                        v
                    }
                };
                match vc.get(&sf.path, row)? {
                    None => Ok(false),
                    Some(v) => {
                        buf.bytes_mut(v.len(), &sf.path)?.copy_from_slice(v);
                        buf.finish();
                        Ok(true)
                    }
                }
            }
        }
    }

    /// The depth cell at (file, batch, row) as H·W KITTI units into `s.depth`, decoding it when
    /// the file stores an encoded layout. Returns false for a null.
    fn read_depth(
        &self,
        rt: &Runtime,
        (file, batch, row): (usize, usize, usize),
        (h, w): (usize, usize),
        s: &mut Scratch,
        key: &str,
    ) -> Result<bool> {
        let enc = self.files[file].depth_encoding;
        if enc == crate::pseudo::DepthEncoding::Raw {
            return self.read_var(rt, file, batch, row, Col::Depth, &mut s.depth);
        }
        if !self.read_var(rt, file, batch, row, Col::Depth, &mut s.encoded)? {
            return Ok(false);
        }
        enc.decode(&s.encoded, h, w, &mut s.depth, &mut s.planes)
            .map_err(|e| sherr(&self.files[file].path, format!("{key}: {e}")))?;
        Ok(true)
    }

    /// The stored image (H·W·3) and depth (H·W KITTI units) of a global row, into the scratch
    /// buffers. Returns whether the row has depth.
    fn read_row(&self, rt: &Runtime, row: u64, s: &mut Scratch) -> Result<bool> {
        let loc = self.locate(row);
        let (h, w) = self.size(row);
        let sf = &self.files[loc.file];
        let key = || self.key(row);
        if !self.read_var(rt, loc.file, loc.batch, loc.row, Col::Image, &mut s.image)? {
            return Err(sherr(&sf.path, format!("{}: image is null", key())));
        }
        if s.image.len() != h * w * 3 {
            return Err(sherr(
                &sf.path,
                format!("{}: image has {} bytes, expected {h}x{w}x3", key(), s.image.len()),
            ));
        }
        let src = &self.sources[loc.source];
        match &src.depth_from {
            Some(j) => {
                let prow = j.rows_for[loc.local as usize];
                let (pf, pb, pr) = locate_in(&self.files, &j.files, &j.starts, prow);
                let [ph, pw] = j.sizes[prow as usize];
                let (ph, pw) = (ph as usize, pw as usize);
                let ppath = &self.files[pf].path;
                let present = self.read_depth(rt, (pf, pb, pr), (ph, pw), s, key())?;
                if !present {
                    return Err(sherr(ppath, format!("{}: pseudo-label depth is null", key())));
                }
                if s.depth.len() != ph * pw {
                    return Err(sherr(
                        ppath,
                        format!("{}: depth has {} values for {ph}x{pw}", key(), s.depth.len()),
                    ));
                }
                if (ph, pw) != (h, w) {
                    s.depth = resize_sparse(&s.depth, pw, ph, w, h, SparseResize::Nearest)?;
                }
                Ok(true)
            }
            None if sf.has[Col::Depth as usize] => {
                if !self.read_depth(rt, (loc.file, loc.batch, loc.row), (h, w), s, key())? {
                    return Ok(false);
                }
                if s.depth.len() != h * w {
                    return Err(sherr(
                        &sf.path,
                        format!("{}: depth has {} values, expected {h}x{w}", key(), s.depth.len()),
                    ));
                }
                Ok(true)
            }
            None => Ok(false),
        }
    }
}

/// Per-thread buffers reused from sample to sample (no large allocation, no page faults).
#[derive(Default)]
struct Scratch {
    image: Vec<u8>,
    depth: Vec<u16>,
    /// An encoded pseudo-label cell before decoding.
    encoded: Vec<u8>,
    /// Its byte planes, when the cell is a zstd frame.
    planes: Vec<u8>,
    geo: Vec<u8>,
    dgeo: Vec<u16>,
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::new(Scratch::default());
}

// ---------------------------------------------------------------------------------------------
// Per-process runtime: the thread pool and the caches (rebuilt after fork).
// ---------------------------------------------------------------------------------------------

type FileMap = (HashMap<usize, (Arc<File>, u64)>, u64);

struct FileCache {
    cap: usize,
    /// id → (open file, last use), and the use counter.
    inner: Mutex<FileMap>,
}

impl FileCache {
    fn get(&self, id: usize, path: &Path) -> Result<Arc<File>> {
        {
            let mut g = self.inner.lock().unwrap();
            let (map, tick) = &mut *g;
            *tick += 1;
            let t = *tick;
            if let Some((f, last)) = map.get_mut(&id) {
                *last = t;
                return Ok(f.clone());
            }
        }
        let f = Arc::new(File::open(path).map_err(|e| CoreError::io(path, e))?);
        let mut g = self.inner.lock().unwrap();
        let (map, tick) = &mut *g;
        if map.len() >= self.cap
            && let Some(old) = map.iter().min_by_key(|(_, (_, t))| *t).map(|(k, _)| *k)
        {
            map.remove(&old);
        }
        map.insert(id, (f.clone(), *tick));
        Ok(f)
    }
}

type ColKey = (usize, usize, usize);

/// Decoded columns of compressed batches, bounded in bytes (least recently used goes first).
struct ColCache {
    budget: usize,
    inner: Mutex<ColCacheInner>,
}

#[derive(Default)]
struct ColCacheInner {
    map: HashMap<ColKey, (Arc<VarCol>, u64)>,
    tick: u64,
    bytes: usize,
}

impl ColCache {
    fn get(&self, k: &ColKey) -> Option<Arc<VarCol>> {
        let mut g = self.inner.lock().unwrap();
        g.tick += 1;
        let t = g.tick;
        g.map.get_mut(k).map(|(v, last)| {
            *last = t;
            v.clone()
        })
    }
    fn insert(&self, k: ColKey, v: Arc<VarCol>) {
        let mut g = self.inner.lock().unwrap();
        g.tick += 1;
        let t = g.tick;
        let n = v.bytes();
        if let Some((old, _)) = g.map.insert(k, (v, t)) {
            g.bytes -= old.bytes();
        }
        g.bytes += n;
        while g.bytes > self.budget && g.map.len() > 1 {
            let Some(old) = g
                .map
                .iter()
                .filter(|(kk, _)| **kk != k)
                .min_by_key(|(_, (_, t))| *t)
                .map(|(kk, _)| *kk)
            else {
                break;
            };
            if let Some((v, _)) = g.map.remove(&old) {
                g.bytes -= v.bytes();
            }
        }
    }
}

struct Runtime {
    pid: u32,
    pool: rayon::ThreadPool,
    files: FileCache,
    cols: ColCache,
}

// ---------------------------------------------------------------------------------------------
// The loader.
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Clone)]
pub struct LoaderOptions {
    pub batch_size: usize,
    pub seed: u64,
    pub rank: usize,
    pub world_size: usize,
    pub shuffle: bool,
    pub drop_last: bool,
    /// Worker threads of the loader's own rayon pool.
    pub threads: usize,
    /// Batches decoded ahead of the consumer (the bounded channel's capacity).
    pub prefetch: usize,
    pub normalize: Option<Normalize>,
    pub augment: AugmentConfig,
    /// Each source's share of an epoch (normalised); `None` = by row count × source weight.
    pub shares: Option<Vec<f64>>,
    /// Output (height, width); `None` = the stored size (which must then be the same for all rows).
    pub output_size: Option<(usize, usize)>,
    /// Byte budget for decoded columns of compressed shards.
    pub cache_bytes: usize,
}

impl Default for LoaderOptions {
    fn default() -> Self {
        Self {
            batch_size: 4,
            seed: 0,
            rank: 0,
            world_size: 1,
            shuffle: true,
            drop_last: true,
            threads: 2,
            prefetch: 2,
            normalize: Some(Normalize::IMAGENET),
            augment: AugmentConfig::none(),
            shares: None,
            output_size: None,
            cache_bytes: 256 << 20,
        }
    }
}

/// One sample of an epoch: the global row and the index that seeds its augmentation
/// (`row + repeat·num_rows` for the `repeat`-th draw of an oversampled row, else `row`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Draw {
    pub row: u64,
    pub seed_index: u64,
}

/// A decoded batch: images (n, 3, H, W) and depth (n, 1, H, W) metres, row-major.
#[derive(Debug)]
pub struct Batch {
    pub number: usize,
    pub len: usize,
    pub height: usize,
    pub width: usize,
    pub image: Vec<f32>,
    pub depth: Vec<f32>,
    pub keys: Vec<String>,
    pub rows: Vec<i64>,
    pub seed_index: Vec<i64>,
    pub source: Vec<i32>,
}

struct Shared {
    ds: Dataset,
    opts: LoaderOptions,
    out: (usize, usize),
    /// Samples each source contributes per epoch.
    counts: Vec<u64>,
    buffers: Arc<BufferPool>,
}

/// Batch buffers the consumer has finished with, for the next batches. A batch is megabytes of
/// f32: a fresh one costs a zeroing pass (or, from the kernel, a page fault per 4 KiB), which
/// is a sizeable share of the loader's work. Reuse is safe because a batch writes every value
/// of its buffers. Bounded, so a consumer that keeps its batches only stops the recycling.
///
/// The lock is only ever tried, never waited for: a busy (or, after a fork, orphaned) lock
/// costs one fresh allocation or one dropped buffer, never a deadlock.
#[derive(Debug)]
pub struct BufferPool {
    free: Mutex<Vec<Vec<f32>>>,
    cap: usize,
}

impl BufferPool {
    pub fn new(cap: usize) -> Self {
        Self {
            free: Mutex::new(Vec::new()),
            cap,
        }
    }

    /// A buffer of `n` values: the smallest returned one that can hold them, its old values
    /// still in it, or else a new zeroed one.
    pub fn take(&self, n: usize) -> Vec<f32> {
        let reused = self.free.try_lock().ok().and_then(|mut free| {
            let best = (0..free.len())
                .filter(|&i| free[i].capacity() >= n)
                .min_by_key(|&i| free[i].capacity());
            best.map(|i| free.swap_remove(i))
        });
        match reused {
            Some(mut v) => {
                v.resize(n, 0.0); // within capacity: no allocation
                v
            }
            None => vec![0.0; n],
        }
    }

    /// Hand a buffer back (dropped instead when the pool is full).
    pub fn give(&self, v: Vec<f32>) {
        if let Ok(mut free) = self.free.try_lock()
            && v.capacity() > 0
            && free.len() < self.cap
        {
            free.push(v);
        }
    }

    /// Buffers waiting to be reused (0 while the pool is busy).
    pub fn len(&self) -> usize {
        self.free.try_lock().map_or(0, |f| f.len())
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

pub struct Loader {
    shared: Arc<Shared>,
    runtime: Mutex<Option<Arc<Runtime>>>,
}

fn panic_text(p: &Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<String>()
        .cloned()
        .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_else(|| "unknown panic".into())
}

const STREAM_EPOCH: u64 = 1;
const STREAM_SOURCE: u64 = 2;

fn permute<T>(v: &mut [T], seed: u64, epoch: u64, index: u64, stream: u64) {
    let mut rng = keyed_rng(seed, epoch, index, stream);
    for i in (1..v.len()).rev() {
        let j = crate::augment::below(&mut rng, i as u64 + 1) as usize;
        v.swap(i, j);
    }
}

/// Split `total` among masses by largest remainder (ties → the earlier source).
fn apportion(total: u64, masses: &[f64]) -> Vec<u64> {
    let m: f64 = masses.iter().sum();
    let exact: Vec<f64> = masses.iter().map(|x| total as f64 * x / m).collect();
    let mut out: Vec<u64> = exact.iter().map(|x| x.floor() as u64).collect();
    let mut left = total - out.iter().sum::<u64>().min(total);
    let mut order: Vec<usize> = (0..masses.len()).collect();
    order.sort_by(|&a, &b| {
        (exact[b] - exact[b].floor())
            .total_cmp(&(exact[a] - exact[a].floor()))
            .then(a.cmp(&b))
    });
    for &i in order.iter().cycle() {
        if left == 0 {
            break;
        }
        if masses[i] > 0.0 {
            out[i] += 1;
            left -= 1;
        }
    }
    out
}

impl Loader {
    pub fn new(specs: &[SourceSpec], opts: LoaderOptions) -> Result<Self> {
        let inv = |m: String| Err(CoreError::Invalid(m));
        if opts.batch_size == 0 {
            return inv("batch_size must be >= 1".into());
        }
        if opts.world_size == 0 || opts.rank >= opts.world_size {
            return inv(format!(
                "rank {} must be in [0, world_size = {})",
                opts.rank, opts.world_size
            ));
        }
        if opts.threads == 0 {
            return inv("threads must be >= 1".into());
        }
        opts.augment.validate()?;
        if let Some(n) = opts.normalize
            && (n.std.iter().any(|s| !(s.is_finite() && *s > 0.0)) || n.mean.iter().any(|m| !m.is_finite()))
        {
            return inv(format!(
                "normalisation std must be positive and mean finite, got {n:?}"
            ));
        }
        let ds = Dataset::open(specs)?;
        let out = match opts.output_size {
            Some((h, w)) if h > 0 && w > 0 => (h, w),
            Some((h, w)) => return inv(format!("output_size {h}x{w} must be positive")),
            None => {
                if ds.num_rows() == 0 {
                    (1, 1)
                } else {
                    let first = ds.size(0);
                    if let Some(r) = (0..ds.num_rows()).find(|&r| ds.size(r) != first) {
                        let s = ds.source_of(r);
                        return inv(format!(
                            "rows have different stored sizes ({}x{} for {:?}, {}x{} for {:?} in {}); pass output_size",
                            first.0,
                            first.1,
                            ds.key(0),
                            ds.size(r).0,
                            ds.size(r).1,
                            ds.key(r),
                            ds.source_path(s).display()
                        ));
                    }
                    first
                }
            }
        };
        let total = ds.num_rows();
        let masses: Vec<f64> = match &opts.shares {
            Some(sh) => {
                if sh.len() != ds.num_sources() {
                    return inv(format!("{} weights for {} sources", sh.len(), ds.num_sources()));
                }
                if sh.iter().any(|w| !(w.is_finite() && *w >= 0.0)) || sh.iter().sum::<f64>() <= 0.0 {
                    return inv(format!("weights must be finite, >= 0 and not all 0, got {sh:?}"));
                }
                sh.clone()
            }
            None => ds.sources.iter().map(|s| s.weight * s.rows as f64).collect(),
        };
        let counts = if masses.iter().sum::<f64>() > 0.0 {
            let same = ds.sources.iter().all(|s| s.weight == ds.sources[0].weight) && opts.shares.is_none();
            if same {
                ds.sources.iter().map(|s| s.rows).collect()
            } else {
                apportion(total, &masses)
            }
        } else {
            return inv("every source has weight 0".into());
        };
        for (i, s) in ds.sources.iter().enumerate() {
            if counts[i] > 0 && s.rows == 0 {
                return inv(format!("{} has no rows but a non-zero weight", s.path.display()));
            }
        }
        Ok(Self {
            shared: Arc::new(Shared {
                ds,
                // Image and depth buffers of every batch that can be in flight at once.
                buffers: Arc::new(BufferPool::new(2 * (opts.prefetch + opts.threads + 4))),
                opts,
                out,
                counts,
            }),
            runtime: Mutex::new(None),
        })
    }

    pub fn dataset(&self) -> &Dataset {
        &self.shared.ds
    }

    /// Where finished batches' buffers go back for reuse (see [`Self::recycle`]).
    pub fn buffer_pool(&self) -> &Arc<BufferPool> {
        &self.shared.buffers
    }

    /// Hand a consumed batch's buffers back, so that later batches skip allocating them.
    pub fn recycle(&self, b: Batch) {
        self.shared.buffers.give(b.image);
        self.shared.buffers.give(b.depth);
    }
    pub fn options(&self) -> &LoaderOptions {
        &self.shared.opts
    }
    /// Output (height, width).
    pub fn output_size(&self) -> (usize, usize) {
        self.shared.out
    }
    /// Samples per epoch over all ranks, before the rank truncation.
    pub fn epoch_len(&self) -> u64 {
        self.shared.counts.iter().sum()
    }
    pub fn source_counts(&self) -> &[u64] {
        &self.shared.counts
    }
    /// Samples per epoch for this rank.
    pub fn num_samples(&self) -> usize {
        (self.epoch_len() / self.shared.opts.world_size as u64) as usize
    }
    /// Batches per epoch for this rank.
    pub fn num_batches(&self) -> usize {
        let (n, b) = (self.num_samples(), self.shared.opts.batch_size);
        if self.shared.opts.drop_last {
            n / b
        } else {
            n.div_ceil(b)
        }
    }

    /// The epoch's order over all ranks (a pure function of seed and epoch).
    pub fn global_order(&self, epoch: u64) -> Vec<Draw> {
        let sh = &self.shared;
        let total = sh.ds.num_rows();
        let mut out = Vec::with_capacity(self.epoch_len() as usize);
        for (si, s) in sh.ds.sources.iter().enumerate() {
            let c = sh.counts[si];
            if c == s.rows {
                out.extend((s.first..s.first + s.rows).map(|row| Draw { row, seed_index: row }));
            } else if c > 0 {
                let mut perm: Vec<u64> = (0..s.rows).collect();
                if sh.opts.shuffle {
                    permute(&mut perm, sh.opts.seed, epoch, si as u64, STREAM_SOURCE);
                }
                for k in 0..c {
                    let row = s.first + perm[(k % s.rows) as usize];
                    out.push(Draw {
                        row,
                        seed_index: row + (k / s.rows) * total,
                    });
                }
            }
        }
        if sh.opts.shuffle {
            permute(&mut out, sh.opts.seed, epoch, 0, STREAM_EPOCH);
        }
        out
    }

    /// This rank's draws for an epoch: `order[rank::world_size]`, truncated to `num_samples`.
    pub fn epoch_draws(&self, epoch: u64) -> Vec<Draw> {
        let o = &self.shared.opts;
        let order = self.global_order(epoch);
        (0..self.num_samples())
            .map(|i| order[o.rank + i * o.world_size])
            .collect()
    }

    fn runtime(&self) -> Result<Arc<Runtime>> {
        let pid = std::process::id();
        let mut g = self.runtime.lock().unwrap();
        if let Some(rt) = g.as_ref()
            && rt.pid == pid
        {
            return Ok(rt.clone());
        }
        if let Some(old) = g.take() {
            // Inherited through fork: its threads do not exist here. Never drop or join it.
            std::mem::forget(old);
        }
        let o = &self.shared.opts;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(o.threads)
            .thread_name(|i| format!("mde-loader-{i}"))
            .build()
            .map_err(|e| CoreError::Invalid(format!("cannot start {} loader threads: {e}", o.threads)))?;
        let rt = Arc::new(Runtime {
            pid,
            pool,
            files: FileCache {
                cap: 64,
                inner: Mutex::new((HashMap::new(), 0)),
            },
            cols: ColCache {
                budget: o.cache_bytes,
                inner: Mutex::new(ColCacheInner::default()),
            },
        });
        *g = Some(rt.clone());
        Ok(rt)
    }

    /// Decode one batch synchronously (on the loader's pool).
    pub fn load_batch(&self, epoch: u64, number: usize, draws: &[Draw]) -> Result<Batch> {
        let rt = self.runtime()?;
        rt.pool
            .install(|| self.shared.make_batch(&rt, epoch, number, draws))
    }

    /// Start streaming an epoch from batch `start_batch` on a producer thread.
    pub fn iter(&self, epoch: u64, start_batch: usize) -> Result<EpochIter> {
        let rt = self.runtime()?;
        let nb = self.num_batches();
        let draws = self.epoch_draws(epoch);
        let start = start_batch.min(nb);
        let (tx, rx) = bounded(self.shared.opts.prefetch);
        let stop = Arc::new(AtomicBool::new(false));
        let (sh, st) = (self.shared.clone(), stop.clone());
        let draws = Arc::new(draws);
        let handle = std::thread::Builder::new()
            .name("mde-loader-producer".into())
            .spawn(move || {
                let txp = tx.clone();
                let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    sh.produce(&rt, epoch, &draws, start, nb, &tx, &st)
                }));
                if let Err(p) = r {
                    let _ = txp.send(Err(CoreError::Invalid(format!(
                        "loader thread panicked: {}",
                        panic_text(&p)
                    ))));
                }
            })
            .map_err(|e| CoreError::Invalid(format!("cannot start the loader thread: {e}")))?;
        Ok(EpochIter {
            rx: Some(rx),
            handle: Some(handle),
            stop,
            pid: std::process::id(),
            expected: nb - start,
            received: 0,
            failed: false,
        })
    }
}

impl Shared {
    /// Keep `threads + 1` batches in flight on the pool and hand them on in order.
    #[allow(clippy::too_many_arguments)]
    fn produce(
        self: &Arc<Self>,
        rt: &Arc<Runtime>,
        epoch: u64,
        draws: &Arc<Vec<Draw>>,
        start: usize,
        nb: usize,
        tx: &Sender<Result<Batch>>,
        stop: &AtomicBool,
    ) {
        let bs = self.opts.batch_size;
        let window = self.opts.threads + 1;
        let (rtx, rrx) = bounded::<(usize, Result<Batch>)>(window);
        let mut pending: std::collections::BTreeMap<usize, Result<Batch>> = Default::default();
        let (mut submit, mut send, mut inflight) = (start, start, 0usize);
        let mut failed = false;
        while send < nb && !failed {
            while inflight < window && submit < nb && !stop.load(Ordering::Relaxed) {
                let (sh, rt2, dr, rtx) = (self.clone(), rt.clone(), draws.clone(), rtx.clone());
                let i = submit;
                rt.pool.spawn(move || {
                    let d = &dr[i * bs..((i + 1) * bs).min(dr.len())];
                    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                        sh.make_batch(&rt2, epoch, i, d)
                    }))
                    .unwrap_or_else(|p| {
                        Err(CoreError::Invalid(format!(
                            "loader worker panicked: {}",
                            panic_text(&p)
                        )))
                    });
                    let _ = rtx.send((i, r));
                });
                submit += 1;
                inflight += 1;
            }
            if inflight == 0 {
                break; // stopped
            }
            let Ok((i, r)) = rrx.recv() else { break };
            inflight -= 1;
            pending.insert(i, r);
            while let Some(r) = pending.remove(&send) {
                send += 1;
                let err = r.is_err();
                if tx.send(r).is_err() || err {
                    failed = true;
                    break;
                }
            }
            if stop.load(Ordering::Relaxed) {
                failed = true;
            }
        }
        // Let the batches still on the pool finish before the epoch is declared over.
        while inflight > 0 && rrx.recv().is_ok() {
            inflight -= 1;
        }
    }

    fn make_batch(&self, rt: &Runtime, epoch: u64, number: usize, draws: &[Draw]) -> Result<Batch> {
        let (oh, ow) = self.out;
        let plane = oh * ow;
        let n = draws.len();
        let mut image = self.buffers.take(n * 3 * plane);
        let mut depth = self.buffers.take(n * plane);
        image
            .par_chunks_mut(3 * plane)
            .zip(depth.par_chunks_mut(plane))
            .zip(draws.par_iter())
            .try_for_each(|((img, dep), d)| self.load_sample(rt, epoch, *d, img, dep))?;
        Ok(Batch {
            number,
            len: n,
            height: oh,
            width: ow,
            image,
            depth,
            keys: draws.iter().map(|d| self.ds.key(d.row).to_string()).collect(),
            rows: draws.iter().map(|d| d.row as i64).collect(),
            seed_index: draws.iter().map(|d| d.seed_index as i64).collect(),
            source: draws.iter().map(|d| self.ds.source_of(d.row) as i32).collect(),
        })
    }

    fn load_sample(&self, rt: &Runtime, epoch: u64, d: Draw, img: &mut [f32], dep: &mut [f32]) -> Result<()> {
        let (h, w) = self.ds.size(d.row);
        let (oh, ow) = self.out;
        let p = AugmentParams::draw(
            &self.opts.augment,
            &mut sample_rng(self.opts.seed, epoch, d.seed_index),
            h,
            w,
        );
        let ctx = |e: CoreError| match e {
            CoreError::Invalid(m) => CoreError::Invalid(format!("{}: {m}", self.ds.key(d.row))),
            other => other,
        };
        // No rayon call happens while the scratch is borrowed, so a worker never re-enters here.
        SCRATCH.with_borrow_mut(|s| {
            let has_depth = self.ds.read_row(rt, d.row, s)?;
            augment_image_with(
                &s.image,
                h,
                w,
                oh,
                ow,
                &p,
                self.opts.normalize.as_ref(),
                img,
                &mut s.geo,
            )
            .map_err(ctx)?;
            if has_depth {
                augment_depth_metres_with(&s.depth, h, w, oh, ow, &p, dep, &mut s.dgeo).map_err(ctx)?;
            } else {
                dep.fill(0.0); // no ground truth: all invalid (the buffer may be a reused one)
            }
            Ok(())
        })
    }
}

/// What `EpochIter::next_timeout` found.
pub enum Next {
    Batch(Result<Batch>),
    /// Nothing yet; call again (lets the caller check for signals).
    Pending,
    /// The epoch is over.
    End,
}

/// A running epoch. Dropping it stops the producer (and waits for its current chunk).
pub struct EpochIter {
    rx: Option<Receiver<Result<Batch>>>,
    handle: Option<JoinHandle<()>>,
    stop: Arc<AtomicBool>,
    pid: u32,
    expected: usize,
    received: usize,
    failed: bool,
}

impl EpochIter {
    /// True when this iterator was created in another process (we are a forked child).
    pub fn is_foreign(&self) -> bool {
        self.pid != std::process::id()
    }
    pub fn remaining(&self) -> usize {
        self.expected - self.received
    }

    pub fn next_timeout(&mut self, timeout: Duration) -> Next {
        if self.failed || self.received >= self.expected {
            return Next::End;
        }
        if self.is_foreign() {
            self.failed = true;
            return Next::Batch(Err(CoreError::Invalid(
                "this loader iterator was created in another process; after fork, create a new iterator in the child".into(),
            )));
        }
        let Some(rx) = self.rx.as_ref() else {
            return Next::End;
        };
        match rx.recv_timeout(timeout) {
            Ok(Ok(b)) => {
                self.received += 1;
                Next::Batch(Ok(b))
            }
            Ok(Err(e)) => {
                self.failed = true;
                Next::Batch(Err(e))
            }
            Err(RecvTimeoutError::Timeout) => Next::Pending,
            Err(RecvTimeoutError::Disconnected) => {
                self.failed = true;
                Next::Batch(Err(CoreError::Invalid(format!(
                    "the loader thread stopped after {} of {} batches",
                    self.received, self.expected
                ))))
            }
        }
    }

    /// Blocking `next` (no signal checks).
    pub fn next_blocking(&mut self) -> Option<Result<Batch>> {
        loop {
            match self.next_timeout(Duration::from_secs(3600)) {
                Next::Batch(b) => return Some(b),
                Next::Pending => continue,
                Next::End => return None,
            }
        }
    }
}

impl Drop for EpochIter {
    fn drop(&mut self) {
        if self.is_foreign() {
            // A copy inherited through fork: the producer thread is not in this process, and
            // its channel may have been locked mid-operation. Leak, never join.
            std::mem::forget(self.rx.take());
            std::mem::forget(self.handle.take());
            return;
        }
        self.stop.store(true, Ordering::Relaxed);
        drop(self.rx.take()); // a blocked send now fails and the producer returns
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shard::{Compression, Sample, ShardWriter, sample_schema};

    fn write_split(dir: &Path, n: usize, per_shard: usize, per_batch: usize, c: Compression, depth: bool) {
        std::fs::create_dir_all(dir).unwrap();
        let (h, w) = (6, 8);
        let mut entries = Vec::new();
        for (si, chunk) in (0..n).collect::<Vec<_>>().chunks(per_shard).enumerate() {
            let name = format!("part-{si:05}.arrow");
            let p = dir.join(&name);
            let mut wr = ShardWriter::create(&p, sample_schema(depth, HashMap::new()), c).unwrap();
            for b in chunk.chunks(per_batch) {
                let rows: Vec<Sample> = b
                    .iter()
                    .map(|&i| Sample {
                        key: format!("d {i:010} l"),
                        drive: "d".into(),
                        frame: i as i32,
                        side: "l".into(),
                        height: h,
                        width: w,
                        native_height: h,
                        native_width: w,
                        fx: 1.0,
                        fy: 1.0,
                        cx: 1.0,
                        cy: 1.0,
                        image: vec![(i % 256) as u8; (h * w * 3) as usize],
                        depth: if !depth || i % 5 == 4 {
                            None
                        } else {
                            Some(vec![(i + 1) as u16; (h * w) as usize])
                        },
                    })
                    .collect();
                wr.write_samples(&rows).unwrap();
            }
            let rows = wr.finish().unwrap();
            let bytes = std::fs::metadata(&p).unwrap().len();
            entries.push(serde_json::json!({"file": name, "rows": rows, "bytes": bytes}));
        }
        std::fs::write(
            dir.join("manifest.json"),
            serde_json::json!({"shards": entries}).to_string(),
        )
        .unwrap();
    }

    fn opts() -> LoaderOptions {
        LoaderOptions {
            batch_size: 3,
            threads: 2,
            normalize: None,
            ..Default::default()
        }
    }

    #[test]
    fn reads_every_codec_and_row() {
        let dir = tempfile::tempdir().unwrap();
        for (ci, c) in [Compression::None, Compression::Lz4, Compression::Zstd]
            .into_iter()
            .enumerate()
        {
            let d = dir.path().join(format!("s{ci}"));
            write_split(&d, 23, 10, 4, c, true);
            let l = Loader::new(
                &[SourceSpec {
                    path: d.clone(),
                    depth_from: None,
                    weight: 1.0,
                }],
                LoaderOptions {
                    drop_last: false,
                    shuffle: false,
                    ..opts()
                },
            )
            .unwrap();
            assert_eq!(l.num_batches(), 8);
            let mut it = l.iter(0, 0).unwrap();
            let mut seen = 0;
            while let Some(b) = it.next_blocking() {
                let b = b.unwrap();
                for (k, &row) in b.rows.iter().enumerate() {
                    let i = row as usize;
                    assert_eq!(b.keys[k], format!("d {i:010} l"));
                    let img = &b.image[k * 3 * 48..(k + 1) * 3 * 48];
                    assert!(img.iter().all(|v| *v == (i % 256) as f32 / 255.0));
                    let dep = &b.depth[k * 48..(k + 1) * 48];
                    let want = if i % 5 == 4 { 0.0 } else { (i + 1) as f32 / 256.0 };
                    assert!(dep.iter().all(|v| *v == want), "{c:?} row {i}");
                    seen += 1;
                }
            }
            assert_eq!(seen, 23);
        }
    }

    #[test]
    fn ranks_are_disjoint_and_deterministic() {
        let dir = tempfile::tempdir().unwrap();
        write_split(dir.path(), 31, 8, 3, Compression::None, false);
        let src = [SourceSpec {
            path: dir.path().to_path_buf(),
            depth_from: None,
            weight: 1.0,
        }];
        let mut all = Vec::new();
        for rank in 0..3 {
            let l = Loader::new(
                &src,
                LoaderOptions {
                    rank,
                    world_size: 3,
                    ..opts()
                },
            )
            .unwrap();
            assert_eq!(l.num_samples(), 10);
            let d = l.epoch_draws(5);
            assert_eq!(d, l.epoch_draws(5));
            assert_ne!(d, l.epoch_draws(6));
            all.extend(d.iter().map(|x| x.row));
        }
        let mut u = all.clone();
        u.sort();
        u.dedup();
        assert_eq!(u.len(), 30);
    }

    #[test]
    fn weights_apportion_epochs() {
        assert_eq!(apportion(10, &[1.0, 1.0, 1.0]), vec![4, 3, 3]);
        assert_eq!(apportion(7, &[1.0, 6.0]), vec![1, 6]);
        assert_eq!(apportion(5, &[0.0, 1.0]), vec![0, 5]);
        let dir = tempfile::tempdir().unwrap();
        write_split(&dir.path().join("a"), 4, 4, 4, Compression::None, false);
        write_split(&dir.path().join("b"), 20, 10, 4, Compression::None, false);
        let src = [
            SourceSpec {
                path: dir.path().join("a"),
                depth_from: None,
                weight: 1.0,
            },
            SourceSpec {
                path: dir.path().join("b"),
                depth_from: None,
                weight: 1.0,
            },
        ];
        let l = Loader::new(
            &src,
            LoaderOptions {
                shares: Some(vec![1.0, 1.0]),
                ..opts()
            },
        )
        .unwrap();
        assert_eq!(l.source_counts(), &[12, 12]);
        let d = l.global_order(0);
        let from_a: Vec<_> = d.iter().filter(|x| x.row < 4).collect();
        assert_eq!(from_a.len(), 12);
        // Each of the 4 rows three times, with distinct augmentation seeds.
        let mut seeds: Vec<u64> = from_a.iter().map(|x| x.seed_index).collect();
        seeds.sort();
        seeds.dedup();
        assert_eq!(seeds.len(), 12);
    }

    #[test]
    fn buffer_pool_reuses_the_smallest_fit_and_stays_bounded() {
        let pool = BufferPool::new(2);
        let (big, small) = (pool.take(100), pool.take(10));
        assert!(big.iter().chain(&small).all(|&v| v == 0.0) && pool.is_empty());
        let (pb, ps) = (big.as_ptr(), small.as_ptr());
        pool.give(big);
        pool.give(small);
        pool.give(vec![1.0; 5]); // over the cap: dropped
        assert_eq!(pool.len(), 2);
        let s = pool.take(8); // the 10-value buffer, not the 100-value one
        assert_eq!((s.as_ptr(), s.len()), (ps, 8));
        let b = pool.take(100);
        assert_eq!((b.as_ptr(), b.len()), (pb, 100));
        let fresh = pool.take(100); // empty again: a new one
        assert_ne!(fresh.as_ptr(), pb);
        // A held lock (as a fork can leave it) means a fresh buffer, never a wait.
        let _guard = pool.free.lock().unwrap();
        assert_eq!(pool.take(3), vec![0.0; 3]);
        pool.give(b);
    }

    #[test]
    fn truncated_shard_is_named() {
        let dir = tempfile::tempdir().unwrap();
        write_split(dir.path(), 10, 5, 5, Compression::Zstd, true);
        let p = dir.path().join("part-00001.arrow");
        let b = std::fs::read(&p).unwrap();
        std::fs::write(&p, &b[..b.len() / 2]).unwrap();
        let e = Loader::new(
            &[SourceSpec {
                path: dir.path().to_path_buf(),
                depth_from: None,
                weight: 1.0,
            }],
            opts(),
        )
        .err()
        .unwrap()
        .to_string();
        assert!(e.contains("part-00001.arrow"), "{e}");
    }
}
