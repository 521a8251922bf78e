//! Reading cells: one row of an uncompressed batch by pread, or a whole (decompressed) column.

use std::fs::File;
use std::io::Read;
use std::os::unix::fs::FileExt;
use std::path::Path;

use super::{Codec, ColLoc, Kind, Range, read_at, sherr};
use crate::error::Result;
use crate::shard::codec::with_decompressor;

/// Above this a claimed uncompressed length is not allocated up front: a corrupt length would
/// otherwise be an allocation failure (an abort), not an error. Real buffers are a batch's
/// column, megabytes; larger ones still decode, growing as data actually arrives.
const PREALLOC_LIMIT: usize = 256 << 20;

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
    let n = le_i64(&raw[..8]);
    if n == -1 {
        let mut raw = raw;
        raw.drain(..8);
        return Ok(raw);
    }
    let Ok(n) = usize::try_from(n) else {
        return Err(sherr(path, format!("invalid uncompressed length {n} (corrupt)")));
    };
    let out = match codec {
        Codec::Zstd if n <= PREALLOC_LIMIT => with_decompressor(|d| d.decompress(&raw[8..], n))
            .map_err(|e| sherr(path, format!("zstd: {e} (corrupt)")))?,
        Codec::Zstd => {
            let d = zstd::stream::read::Decoder::new(&raw[8..])
                .map_err(|e| sherr(path, format!("zstd: {e} (corrupt)")))?;
            read_limited(path, d, n, "zstd")?
        }
        Codec::Lz4 => read_limited(path, lz4_flex::frame::FrameDecoder::new(&raw[8..]), n, "lz4")?,
    };
    if out.len() != n {
        return Err(sherr(
            path,
            format!("decompressed {} bytes, expected {n} (corrupt)", out.len()),
        ));
    }
    Ok(out)
}

/// At most `n + 1` bytes from a decoder (one more than expected shows a wrong length).
fn read_limited(path: &Path, d: impl Read, n: usize, what: &str) -> Result<Vec<u8>> {
    let mut v = Vec::with_capacity(n.min(PREALLOC_LIMIT));
    d.take(n as u64 + 1)
        .read_to_end(&mut v)
        .map_err(|e| sherr(path, format!("{what}: {e} (corrupt)")))?;
    Ok(v)
}

/// Little-endian integers from slices of exactly their width.
fn le_i32(b: &[u8]) -> i32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(b);
    i32::from_le_bytes(a)
}

fn le_i64(b: &[u8]) -> i64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(b);
    i64::from_le_bytes(a)
}

fn read_buffer(f: &File, path: &Path, r: Range, codec: Option<Codec>) -> Result<Vec<u8>> {
    if r.len == 0 {
        return Ok(Vec::new());
    }
    decompress(path, read_at(f, path, r.off, r.len)?, codec)
}

/// A whole decoded variable-width column of one batch.
pub(crate) struct VarCol {
    validity: Vec<u8>,
    offsets: Vec<u8>,
    values: Vec<u8>,
    wide: bool,
    nulls: u64,
    len: u64,
}

impl VarCol {
    pub(crate) fn read(f: &File, path: &Path, c: &ColLoc, codec: Option<Codec>) -> Result<Self> {
        let Kind::Var { wide } = c.kind else {
            return Err(sherr(path, "a fixed-width column read as variable-width"));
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

    /// A column of one row holding `bytes` value bytes (for the cache's tests).
    #[cfg(test)]
    pub(crate) fn test_filled(bytes: usize) -> Self {
        Self {
            validity: Vec::new(),
            offsets: [0i32, bytes as i32]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
            values: vec![0; bytes.saturating_sub(8)],
            wide: false,
            nulls: 0,
            len: 1,
        }
    }

    /// Decoded bytes held (what the column cache budgets).
    pub(crate) fn bytes(&self) -> usize {
        self.validity.len() + self.offsets.len() + self.values.len()
    }

    fn offset(&self, i: usize) -> Option<i64> {
        let w = if self.wide { 8 } else { 4 };
        let at = i.checked_mul(w)?;
        let b = self.offsets.get(at..at.checked_add(w)?)?;
        Some(if self.wide { le_i64(b) } else { le_i32(b) as i64 })
    }

    /// Row `r`'s bytes, `None` for a null.
    pub(crate) fn get(&self, path: &Path, r: usize) -> Result<Option<&[u8]>> {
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
pub(crate) trait CellBuf {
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
pub(crate) fn read_var_row(
    f: &File,
    path: &Path,
    c: &ColLoc,
    r: usize,
    buf: &mut impl CellBuf,
) -> Result<bool> {
    let Kind::Var { wide } = c.kind else {
        return Err(sherr(path, "a fixed-width column read as variable-width"));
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
    // r < c.len, a row count from the file: the offsets buffer's length bounds it in practice,
    // but keep the arithmetic checked.
    if (r as u64 + 2)
        .checked_mul(ow)
        .is_none_or(|end| end > c.bufs[1].len)
    {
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
        (le_i64(&o[..8]), le_i64(&o[8..]))
    } else {
        (le_i32(&o[..4]) as i64, le_i32(&o[4..]) as i64)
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

/// Row 0 of a variable-width column of a *one-row zstd* batch, decompressed straight into
/// `buf`; `raw` is a reusable buffer for the compressed bytes. Returns false for a null.
///
/// For one-row batches (prepare-kitti's default) the column is the cell, so nothing is gained
/// by keeping a decoded column: this skips its allocation (page faults of a fresh buffer of
/// the cell's size), the copy out of it, and the cache's bookkeeping. The checks are those of
/// [`VarCol::read`] and [`VarCol::get`], and a cell the two paths both accept has the same bytes.
pub(crate) fn read_one_row_zstd(
    f: &File,
    path: &Path,
    c: &ColLoc,
    raw: &mut Vec<u8>,
    buf: &mut impl CellBuf,
) -> Result<bool> {
    let Kind::Var { wide } = c.kind else {
        return Err(sherr(path, "a fixed-width column read as variable-width"));
    };
    if c.len != 1 {
        return Err(sherr(path, format!("a batch of {} rows read as one row", c.len)));
    }
    let codec = Some(Codec::Zstd);
    if c.nulls > 0 {
        let validity = read_buffer(f, path, c.bufs[0], codec)?;
        if validity.first().is_some_and(|b| b & 1 == 0) {
            return Ok(false);
        }
    }
    let offsets = read_buffer(f, path, c.bufs[1], codec)?;
    let w = if wide { 8 } else { 4 };
    let (a, b) = match (offsets.get(..w), offsets.get(w..2 * w)) {
        (Some(a), Some(b)) if wide => (le_i64(a), le_i64(b)),
        (Some(a), Some(b)) => (le_i32(a) as i64, le_i32(b) as i64),
        _ => return Err(sherr(path, "row 0: offsets out of range (corrupt)")),
    };
    let r = c.bufs[2];
    if r.len == 0 {
        return if a == 0 && b == 0 {
            buf.bytes_mut(0, path)?;
            buf.finish();
            Ok(true)
        } else {
            Err(sherr(path, "row 0: offsets out of range (corrupt)"))
        };
    }
    // r.len is bounded by the file's size when the index is parsed.
    raw.resize(r.len as usize, 0);
    f.read_exact_at(raw, r.off).map_err(|e| {
        sherr(
            path,
            format!(
                "cannot read {} bytes at offset {} (truncated file?): {e}",
                r.len, r.off
            ),
        )
    })?;
    if raw.len() < 8 {
        return Err(sherr(
            path,
            "compressed buffer shorter than its length prefix (corrupt)",
        ));
    }
    let n = le_i64(&raw[..8]);
    let in_range = |len: usize| 0 <= a && a <= b && b as u64 <= len as u64;
    if n == -1 {
        // Stored uncompressed (the writer found no gain).
        let body = &raw[8..];
        if !in_range(body.len()) {
            return Err(sherr(path, "row 0: offsets out of range (corrupt)"));
        }
        buf.bytes_mut((b - a) as usize, path)?
            .copy_from_slice(&body[a as usize..b as usize]);
        buf.finish();
        return Ok(true);
    }
    let n = match usize::try_from(n) {
        Ok(n) if n <= PREALLOC_LIMIT && a == 0 && b as u64 == n as u64 => n,
        // A cell that is not the whole buffer, or a buffer too large to trust its length
        // (neither written by mde): the general path, which decodes the column and checks the
        // offsets against it.
        _ => {
            let col = VarCol::read(f, path, c, codec)?;
            let Some(cell) = col.get(path, 0)? else {
                return Ok(false);
            };
            buf.bytes_mut(cell.len(), path)?.copy_from_slice(cell);
            buf.finish();
            return Ok(true);
        }
    };
    let dst = buf.bytes_mut(n, path)?;
    let got = with_decompressor(|d| d.decompress_to_buffer(&raw[8..], dst))
        .map_err(|e| sherr(path, format!("zstd: {e} (corrupt)")))?;
    if got != n {
        return Err(sherr(
            path,
            format!("decompressed {got} bytes, expected {n} (corrupt)"),
        ));
    }
    buf.finish();
    Ok(true)
}

/// A whole int32 column of one batch.
pub(crate) fn read_i32_col(f: &File, path: &Path, c: &ColLoc, codec: Option<Codec>) -> Result<Vec<i32>> {
    let Kind::Fixed { width: 4 } = c.kind else {
        return Err(sherr(path, "an int32 read of another column"));
    };
    let v = read_buffer(f, path, c.bufs[1], codec)?;
    if c.len.checked_mul(4).is_none_or(|n| (v.len() as u64) < n) {
        return Err(sherr(path, "int32 column shorter than its row count (corrupt)"));
    }
    Ok(v.chunks_exact(4).take(c.len as usize).map(le_i32).collect())
}
