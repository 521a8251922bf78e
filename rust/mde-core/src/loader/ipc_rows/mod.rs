//! Random access into Arrow IPC files, one row at a time, without arrow-rs's decoder.
//!
//! Why a reader of our own: arrow-rs decodes whole record batches (every row of the projected
//! columns), while the loader wants one cell of a shuffled row. From an uncompressed batch this
//! reader preads exactly the cell's bytes (its validity byte, two offsets, the values); from a
//! compressed one it decompresses the batch's column once for a cache. The price is coupling to
//! the IPC layout, so it is kept here, alone, and checked against arrow-rs's `FileReader` on
//! every shard kind mde writes (see `tests.rs`).
//!
//! Kept because it wins where it can (`examples/ipc_reader_timing.rs`: 256x512 rows, 16 per
//! batch, files in the page cache, medians of interleaved rounds). One row of an uncompressed
//! prepared shard: 0.06-0.07 ms, against 0.94-1.04 ms for arrow-rs's `FileDecoder` with
//! projection over the pread block (14-15x) and 1.4-1.6 ms for `FileReader` (22x). A
//! pseudo-label cell of a zstd shard (per-cell frames, uncompressed Arrow): 4x and 6x. In a
//! zstd-compressed batch both must decompress the batch's columns: a tie (uncached, 3.9-4.1
//! ms a row here against 3.5-3.6 ms for `FileDecoder`).
//!
//! Everything read from the file is untrusted: offsets and lengths are checked (with checked
//! arithmetic) before they address anything, and every failure is an error naming the file.
//!
//! * `index`: the footer and flatbuffer walk, the buffer layout per data type.
//! * `cells`: reading (and decompressing) one cell or one column of a batch.

mod cells;
mod index;
#[cfg(test)]
mod tests;

use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

pub(crate) use cells::{CellBuf, VarCol, read_i32_col, read_one_row_zstd, read_var_row};
pub(crate) use index::parse_shard;

use crate::error::{CoreError, Result};
use crate::shard::codec::DepthEncoding;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Codec {
    Lz4,
    Zstd,
}

/// A byte range in the file.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Range {
    pub off: u64,
    pub len: u64,
}

/// The columns the loader reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Col {
    Key = 0,
    Height = 1,
    Width = 2,
    Image = 3,
    Depth = 4,
    /// A pseudo-label's per-pixel confidence (H·W uint8, raw or one zstd frame).
    Confidence = 5,
}
pub(crate) const NCOL: usize = 6;
pub(crate) const COL_NAMES: [&str; NCOL] = ["key", "height", "width", "image", "depth", "confidence"];

impl Col {
    pub(crate) fn name(self) -> &'static str {
        COL_NAMES[self as usize]
    }
}

#[derive(Debug, Clone, Copy)]
pub(crate) enum Kind {
    /// utf8/binary: validity, offsets (i32, or i64 when `wide`), values.
    Var { wide: bool },
    /// A fixed-width primitive of `width` bytes: validity, values.
    Fixed { width: usize },
}

/// Where one column of one record batch lies.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ColLoc {
    pub kind: Kind,
    pub len: u64,
    pub nulls: u64,
    pub bufs: [Range; 3],
}

#[derive(Debug, Clone)]
pub(crate) struct BatchLoc {
    pub rows: u64,
    pub codec: Option<Codec>,
    pub cols: [Option<ColLoc>; NCOL],
}

impl BatchLoc {
    /// The column's location, or an error for a column the file does not have.
    pub(crate) fn col(&self, path: &Path, col: Col) -> Result<&ColLoc> {
        self.cols[col as usize]
            .as_ref()
            .ok_or_else(|| sherr(path, format!("column {} missing", col.name())))
    }
}

/// The index of one shard file: where every record batch's column buffers are.
#[derive(Debug)]
pub(crate) struct ShardFile {
    pub path: PathBuf,
    pub batches: Vec<BatchLoc>,
    /// Cumulative row starts, `batches.len() + 1` entries.
    pub starts: Vec<u64>,
    pub has: [bool; NCOL],
    /// The layout of the `depth` cells (raw uint16 in prepared shards).
    pub depth_encoding: DepthEncoding,
    /// Whether `confidence` cells are zstd frames (the shard's `confidence_encoding`).
    pub confidence_zstd: bool,
    /// Whether `image` cells are zstd frames (the shard's `image_encoding`).
    pub image_zstd: bool,
}

impl ShardFile {
    pub(crate) fn rows(&self) -> u64 {
        *self.starts.last().unwrap_or(&0)
    }
    /// (batch, row in batch) of a row of the file; `row` must be below [`Self::rows`].
    pub(crate) fn locate(&self, row: u64) -> (usize, usize) {
        let b = self.starts.partition_point(|&s| s <= row) - 1;
        (b, (row - self.starts[b]) as usize)
    }
}

pub(crate) fn sherr(path: &Path, msg: impl Into<String>) -> CoreError {
    CoreError::shard(path, msg)
}

/// `len` bytes at `off`. Callers bound `len` by the file size first, so a corrupt length
/// cannot ask for an impossible allocation.
pub(crate) fn read_at(f: &File, path: &Path, off: u64, len: u64) -> Result<Vec<u8>> {
    let mut v = vec![0u8; len as usize];
    f.read_exact_at(&mut v, off).map_err(|e| {
        sherr(
            path,
            format!("cannot read {len} bytes at offset {off} (truncated file?): {e}"),
        )
    })?;
    Ok(v)
}

/// One shard opened for row reads with exactly the loader's primitives but none of its caches:
/// a cell of a compressed batch decompresses that batch's column on every call (a one-row zstd
/// batch through the loader's direct path, as when its cache is full). For timings
/// (`examples/ipc_reader_timing.rs`) and tests, not a stable API.
#[doc(hidden)]
#[derive(Debug)]
pub struct RowReader {
    file: File,
    shard: ShardFile,
}

impl RowReader {
    pub fn open(path: &Path) -> Result<Self> {
        let shard = parse_shard(path)?;
        let file = File::open(path).map_err(|e| CoreError::io(path, e))?;
        Ok(Self { file, shard })
    }

    pub fn num_rows(&self) -> u64 {
        self.shard.rows()
    }

    /// The bytes of column `col` (`"key"`, `"image"` or `"depth"`) at `row` into `buf`;
    /// false for a null cell.
    pub fn read_cell(&self, row: u64, col: &str, buf: &mut Vec<u8>) -> Result<bool> {
        let path = &self.shard.path;
        let col = match col {
            "key" => Col::Key,
            "image" => Col::Image,
            "depth" => Col::Depth,
            other => {
                return Err(sherr(
                    path,
                    format!("not a variable-width loader column: {other}"),
                ));
            }
        };
        if row >= self.shard.rows() {
            return Err(sherr(
                path,
                format!("row {row} beyond the file ({} rows)", self.shard.rows()),
            ));
        }
        let (b, r) = self.shard.locate(row);
        let batch = &self.shard.batches[b];
        let c = batch.col(path, col)?;
        match batch.codec {
            None => read_var_row(&self.file, path, c, r, buf),
            Some(Codec::Zstd) if c.len == 1 => read_one_row_zstd(&self.file, path, c, &mut Vec::new(), buf),
            Some(_) => match VarCol::read(&self.file, path, c, batch.codec)?.get(path, r)? {
                None => Ok(false),
                Some(v) => {
                    buf.clear();
                    buf.extend_from_slice(v);
                    Ok(true)
                }
            },
        }
    }

    /// The `height` and `width` columns of every row, in file order.
    pub fn sizes(&self) -> Result<Vec<(i32, i32)>> {
        let path = &self.shard.path;
        let mut out = Vec::with_capacity(self.shard.rows() as usize);
        for b in &self.shard.batches {
            let h = read_i32_col(&self.file, path, b.col(path, Col::Height)?, b.codec)?;
            let w = read_i32_col(&self.file, path, b.col(path, Col::Width)?, b.codec)?;
            out.extend(h.into_iter().zip(w));
        }
        Ok(out)
    }
}
