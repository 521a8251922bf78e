//! Writing one shard: Arrow IPC *file* format (footer, random access) under a temporary name,
//! then footer, fsync and rename, so a crash never leaves a truncated file under the final name.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{ArrayRef, BinaryArray, Float32Array, Int32Array, RecordBatch, StringArray};
use arrow_ipc::CompressionType;
use arrow_ipc::writer::{FileWriter, IpcWriteOptions};
use arrow_schema::{Schema, SchemaRef};

use crate::error::{CoreError, Result};
use crate::shard::schema::{Sample, col};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compression {
    None,
    Lz4,
    Zstd,
}

impl Compression {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "none" | "uncompressed" => Some(Self::None),
            "lz4" => Some(Self::Lz4),
            "zstd" => Some(Self::Zstd),
            _ => None,
        }
    }
    pub(crate) fn options(self, level: Option<i32>) -> Result<IpcWriteOptions> {
        let ct = match self {
            Self::None => None,
            Self::Lz4 => Some(CompressionType::LZ4_FRAME),
            Self::Zstd => Some(CompressionType::ZSTD),
        };
        let bad = |e| CoreError::Invalid(format!("compression {self:?} level {level:?}: {e}"));
        let o = IpcWriteOptions::default().try_with_compression(ct).map_err(bad)?;
        match (self, level) {
            (Self::Zstd, Some(_)) => o.try_with_compression_level(level).map_err(bad),
            (_, Some(_)) => Err(CoreError::Invalid(format!(
                "a compression level applies to zstd only, not {self:?}"
            ))),
            (_, None) => Ok(o),
        }
    }
}

fn u16_bytes(v: &[u16]) -> Vec<u8> {
    if cfg!(target_endian = "little") {
        bytemuck::cast_slice(v).to_vec()
    } else {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }
}

pub fn samples_to_batch(rows: &[Sample], schema: &SchemaRef) -> Result<RecordBatch> {
    let with_depth = schema.field_with_name(col::DEPTH).is_ok();
    let s = |f: fn(&Sample) -> &str| Arc::new(StringArray::from_iter_values(rows.iter().map(f))) as ArrayRef;
    let i = |f: fn(&Sample) -> i32| Arc::new(Int32Array::from_iter_values(rows.iter().map(f))) as ArrayRef;
    let fl = |f: fn(&Sample) -> f32| Arc::new(Float32Array::from_iter_values(rows.iter().map(f))) as ArrayRef;
    let mut cols: Vec<ArrayRef> = vec![
        s(|r| &r.key),
        s(|r| &r.drive),
        i(|r| r.frame),
        s(|r| &r.side),
        i(|r| r.height),
        i(|r| r.width),
        i(|r| r.native_height),
        i(|r| r.native_width),
        fl(|r| r.fx),
        fl(|r| r.fy),
        fl(|r| r.cx),
        fl(|r| r.cy),
        Arc::new(BinaryArray::from_iter_values(
            rows.iter().map(|r| r.image.as_slice()),
        )),
    ];
    if with_depth {
        let bytes: Vec<Option<Vec<u8>>> = rows.iter().map(|r| r.depth.as_deref().map(u16_bytes)).collect();
        cols.push(Arc::new(BinaryArray::from_iter(
            bytes.iter().map(|b| b.as_deref()),
        )));
    }
    RecordBatch::try_new(schema.clone(), cols).map_err(|e| CoreError::Invalid(format!("building batch: {e}")))
}

/// Writes one shard. Nothing appears under the final name until `finish` succeeds; dropping an
/// unfinished writer removes its temporary file.
pub struct ShardWriter {
    path: PathBuf,
    tmp: PathBuf,
    schema: SchemaRef,
    writer: Option<FileWriter<BufWriter<File>>>,
    rows: usize,
}

impl ShardWriter {
    pub fn create(path: &Path, schema: Schema, compression: Compression) -> Result<Self> {
        Self::create_with_level(path, schema, compression, None)
    }

    /// As [`create`](Self::create) with an explicit zstd level (`None`: zstd's default, 3).
    pub fn create_with_level(
        path: &Path,
        schema: Schema,
        compression: Compression,
        level: Option<i32>,
    ) -> Result<Self> {
        let options = compression.options(level)?;
        let tmp = crate::image::tmp_name(path);
        let f = File::create(&tmp).map_err(|e| CoreError::io(&tmp, e))?;
        let schema = Arc::new(schema);
        let w = FileWriter::try_new_with_options(BufWriter::with_capacity(1 << 20, f), &schema, options)
            .map_err(|e| CoreError::shard(path, format!("cannot start shard: {e}")))?;
        Ok(Self {
            path: path.to_path_buf(),
            tmp,
            schema,
            writer: Some(w),
            rows: 0,
        })
    }

    /// The final path (the file appears there at `finish`).
    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn schema(&self) -> &SchemaRef {
        &self.schema
    }

    pub fn rows(&self) -> usize {
        self.rows
    }

    pub fn write(&mut self, batch: &RecordBatch) -> Result<()> {
        let w = self
            .writer
            .as_mut()
            .ok_or_else(|| CoreError::shard(&self.path, "writer already finished"))?;
        w.write(batch)
            .map_err(|e| CoreError::shard(&self.path, format!("write failed: {e}")))?;
        self.rows += batch.num_rows();
        Ok(())
    }

    pub fn write_samples(&mut self, rows: &[Sample]) -> Result<()> {
        if rows.is_empty() {
            return Ok(());
        }
        let b = samples_to_batch(rows, &self.schema)?;
        self.write(&b)
    }

    /// Footer, flush, fsync, rename, fsync the directory. Returns the row count.
    pub fn finish(mut self) -> Result<usize> {
        let mut w = self
            .writer
            .take()
            .ok_or_else(|| CoreError::shard(&self.path, "writer already finished"))?;
        let path = self.path.clone();
        let err = |m: String| CoreError::shard(&path, m);
        w.finish().map_err(|e| err(format!("finishing shard: {e}")))?;
        let buf = w.into_inner().map_err(|e| err(format!("flushing shard: {e}")))?;
        let f = buf
            .into_inner()
            .map_err(|e| err(format!("flushing shard: {}", e.error())))?;
        f.sync_all().map_err(|e| CoreError::io(&self.tmp, e))?;
        drop(f);
        std::fs::rename(&self.tmp, &self.path).map_err(|e| CoreError::io(&self.path, e))?;
        if let Some(dir) = self.path.parent() {
            // Make the rename itself durable; not all filesystems allow opening a directory.
            if let Ok(d) = File::open(if dir.as_os_str().is_empty() {
                Path::new(".")
            } else {
                dir
            }) {
                let _ = d.sync_all();
            }
        }
        Ok(self.rows)
    }
}

impl Drop for ShardWriter {
    fn drop(&mut self) {
        if self.writer.take().is_some() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}
