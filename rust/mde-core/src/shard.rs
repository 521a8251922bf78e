//! Arrow IPC shard files (the *file* format: footer, random access), written under a temporary
//! name, fsynced and renamed, so a crash never leaves a truncated file under the final name.
//! Column layout is documented in docs/shards.md; plain pyarrow reads everything here.

use std::collections::HashMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{Array, ArrayRef, BinaryArray, Float32Array, Int32Array, RecordBatch, StringArray};
use arrow_ipc::CompressionType;
use arrow_ipc::reader::FileReader;
use arrow_ipc::writer::{FileWriter, IpcWriteOptions};
use arrow_schema::{DataType, Field, Schema, SchemaRef};

use crate::error::{CoreError, Result};

pub const FORMAT_VERSION: u32 = 1;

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
    fn options(self, level: Option<i32>) -> Result<IpcWriteOptions> {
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

/// One stored image (one camera of one frame) with its optional depth map.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    pub key: String,
    pub drive: String,
    pub frame: i32,
    pub side: String,
    pub height: i32,
    pub width: i32,
    pub native_height: i32,
    pub native_width: i32,
    /// Intrinsics of the rectified camera at the stored size.
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    /// H·W·3 RGB, row-major.
    pub image: Vec<u8>,
    /// H·W metres·256 (0 = no measurement); `None` = no GT of this kind for the frame.
    pub depth: Option<Vec<u16>>,
}

/// The schema of a prepared split. `with_depth` is false for unlabeled splits.
pub fn sample_schema(with_depth: bool, metadata: HashMap<String, String>) -> Schema {
    let mut fields = vec![
        Field::new("key", DataType::Utf8, false),
        Field::new("drive", DataType::Utf8, false),
        Field::new("frame", DataType::Int32, false),
        Field::new("side", DataType::Utf8, false),
        Field::new("height", DataType::Int32, false),
        Field::new("width", DataType::Int32, false),
        Field::new("native_height", DataType::Int32, false),
        Field::new("native_width", DataType::Int32, false),
        Field::new("fx", DataType::Float32, false),
        Field::new("fy", DataType::Float32, false),
        Field::new("cx", DataType::Float32, false),
        Field::new("cy", DataType::Float32, false),
        Field::new("image", DataType::Binary, false),
    ];
    if with_depth {
        fields.push(Field::new("depth", DataType::Binary, true));
    }
    Schema::new_with_metadata(fields, metadata)
}

fn u16_bytes(v: &[u16]) -> Vec<u8> {
    if cfg!(target_endian = "little") {
        bytemuck::cast_slice(v).to_vec()
    } else {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }
}

pub fn samples_to_batch(rows: &[Sample], schema: &SchemaRef) -> Result<RecordBatch> {
    let with_depth = schema.field_with_name("depth").is_ok();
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

/// A [`ShardWriter`] on its own thread: encoding and compressing one record batch overlaps
/// preparing the next. Rows arrive in any grouping and leave as record batches of
/// `rows_per_batch` (the last may be shorter), so the file layout does not depend on how the
/// caller chunks its work. At most one hand-over waits in the channel, so memory stays bounded.
/// A write error surfaces at the next `write` or at `finish`; dropping it unfinished removes
/// the temporary file.
pub struct BackgroundWriter {
    tx: Option<crossbeam_channel::Sender<Vec<Sample>>>,
    worker: Option<std::thread::JoinHandle<Result<ShardWriter>>>,
    rows: usize,
}

impl BackgroundWriter {
    pub fn new(mut w: ShardWriter, rows_per_batch: usize) -> Self {
        let per = rows_per_batch.max(1);
        let (tx, rx) = crossbeam_channel::bounded::<Vec<Sample>>(1);
        let worker = std::thread::Builder::new()
            .name("mde-shard-writer".into())
            .spawn(move || {
                let mut pending: Vec<Sample> = Vec::with_capacity(per);
                for rows in rx {
                    for r in rows {
                        pending.push(r);
                        if pending.len() == per {
                            w.write_samples(&pending)?;
                            pending.clear();
                        }
                    }
                }
                w.write_samples(&pending)?;
                Ok(w)
            })
            .expect("spawning the shard writer thread");
        Self {
            tx: Some(tx),
            worker: Some(worker),
            rows: 0,
        }
    }

    /// Rows handed over so far (written or about to be).
    pub fn rows(&self) -> usize {
        self.rows
    }

    pub fn write(&mut self, rows: Vec<Sample>) -> Result<()> {
        let n = rows.len();
        let sent = self.tx.as_ref().map(|tx| tx.send(rows).is_ok()).unwrap_or(false);
        if !sent {
            // The thread stopped early: its error is the one to report.
            return Err(self
                .join()
                .err()
                .unwrap_or_else(|| CoreError::Invalid("shard writer stopped".into())));
        }
        self.rows += n;
        Ok(())
    }

    fn join(&mut self) -> Result<ShardWriter> {
        self.tx.take();
        match self.worker.take() {
            Some(h) => h
                .join()
                .unwrap_or_else(|_| Err(CoreError::Invalid("shard writer thread panicked".into()))),
            None => Err(CoreError::Invalid("shard writer already finished".into())),
        }
    }

    /// Wait for every batch, then footer, fsync and rename as [`ShardWriter::finish`].
    pub fn finish(mut self) -> Result<usize> {
        self.join()?.finish()
    }
}

impl Drop for BackgroundWriter {
    fn drop(&mut self) {
        // Unfinished: let the thread drain, then its ShardWriter's Drop removes the temp file.
        let _ = self.join();
    }
}

impl Drop for ShardWriter {
    fn drop(&mut self) {
        if self.writer.take().is_some() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

fn open(path: &Path) -> Result<FileReader<File>> {
    let f = File::open(path).map_err(|e| CoreError::io(path, e))?;
    FileReader::try_new(f, None).map_err(|e| {
        CoreError::shard(
            path,
            format!("not a readable Arrow IPC file (truncated or corrupt?): {e}"),
        )
    })
}

/// Read every batch; fails on truncation or corrupt bodies. Returns the row count.
pub fn verify(path: &Path) -> Result<usize> {
    let mut n = 0;
    for b in open(path)? {
        n += b
            .map_err(|e| CoreError::shard(path, format!("corrupt record batch: {e}")))?
            .num_rows();
    }
    Ok(n)
}

pub fn read_metadata(path: &Path) -> Result<HashMap<String, String>> {
    Ok(open(path)?
        .schema()
        .metadata()
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect())
}

fn col<'a, T: 'static>(b: &'a RecordBatch, path: &Path, name: &str) -> Result<&'a T> {
    b.column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<T>())
        .ok_or_else(|| CoreError::shard(path, format!("column {name} missing or of the wrong type")))
}

pub fn batch_to_samples(b: &RecordBatch, path: &Path) -> Result<Vec<Sample>> {
    let key = col::<StringArray>(b, path, "key")?;
    let drive = col::<StringArray>(b, path, "drive")?;
    let side = col::<StringArray>(b, path, "side")?;
    let ints = ["frame", "height", "width", "native_height", "native_width"]
        .iter()
        .map(|n| col::<Int32Array>(b, path, n))
        .collect::<Result<Vec<_>>>()?;
    let fl = ["fx", "fy", "cx", "cy"]
        .iter()
        .map(|n| col::<Float32Array>(b, path, n))
        .collect::<Result<Vec<_>>>()?;
    let image = col::<BinaryArray>(b, path, "image")?;
    let depth = if b.schema().field_with_name("depth").is_ok() {
        Some(col::<BinaryArray>(b, path, "depth")?)
    } else {
        None
    };
    let mut out = Vec::with_capacity(b.num_rows());
    for r in 0..b.num_rows() {
        let d = depth.and_then(|d| {
            if d.is_null(r) {
                None
            } else {
                Some(
                    d.value(r)
                        .chunks_exact(2)
                        .map(|c| u16::from_le_bytes([c[0], c[1]]))
                        .collect(),
                )
            }
        });
        out.push(Sample {
            key: key.value(r).to_string(),
            drive: drive.value(r).to_string(),
            frame: ints[0].value(r),
            side: side.value(r).to_string(),
            height: ints[1].value(r),
            width: ints[2].value(r),
            native_height: ints[3].value(r),
            native_width: ints[4].value(r),
            fx: fl[0].value(r),
            fy: fl[1].value(r),
            cx: fl[2].value(r),
            cy: fl[3].value(r),
            image: image.value(r).to_vec(),
            depth: d,
        });
    }
    Ok(out)
}

pub fn read_samples(path: &Path) -> Result<Vec<Sample>> {
    let mut out = Vec::new();
    for b in open(path)? {
        let b = b.map_err(|e| CoreError::shard(path, format!("corrupt record batch: {e}")))?;
        out.extend(batch_to_samples(&b, path)?);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(i: i32, depth: Option<Vec<u16>>) -> Sample {
        Sample {
            key: format!("2011_09_26/d {i:010} l"),
            drive: "2011_09_26/d".into(),
            frame: i,
            side: "l".into(),
            height: 2,
            width: 3,
            native_height: 4,
            native_width: 6,
            fx: 1.0,
            fy: 2.0,
            cx: 3.0,
            cy: 4.0,
            image: vec![i as u8; 18],
            depth,
        }
    }

    #[test]
    fn roundtrip_all_codecs_and_atomicity() {
        let dir = tempfile::tempdir().unwrap();
        for c in [Compression::None, Compression::Lz4, Compression::Zstd] {
            let p = dir.path().join(format!("{c:?}.arrow"));
            let rows = vec![sample(1, Some(vec![1, 2, 3, 4, 5, 65535])), sample(2, None)];
            let md = HashMap::from([("mde".to_string(), "{\"split\":\"test\"}".to_string())]);
            let mut w = ShardWriter::create(&p, sample_schema(true, md), c).unwrap();
            w.write_samples(&rows).unwrap();
            assert!(!p.exists(), "final name must not exist before finish");
            assert_eq!(w.finish().unwrap(), 2);
            assert_eq!(read_samples(&p).unwrap(), rows);
            assert_eq!(read_metadata(&p).unwrap()["mde"], "{\"split\":\"test\"}");
        }
        // An abandoned writer leaves nothing behind.
        let p = dir.path().join("abandoned.arrow");
        {
            let mut w =
                ShardWriter::create(&p, sample_schema(false, HashMap::new()), Compression::Zstd).unwrap();
            w.write_samples(&[sample(3, None)]).unwrap();
        }
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 3);
    }

    #[test]
    fn background_writer_matches_and_cleans_up() {
        let dir = tempfile::tempdir().unwrap();
        let rows: Vec<Sample> = (0..7).map(|i| sample(i, Some(vec![i as u16; 6]))).collect();
        let direct = dir.path().join("direct.arrow");
        let mut w = ShardWriter::create_with_level(
            &direct,
            sample_schema(true, HashMap::new()),
            Compression::Zstd,
            Some(1),
        )
        .unwrap();
        for ch in rows.chunks(3) {
            w.write_samples(ch).unwrap();
        }
        w.finish().unwrap();
        let bg = dir.path().join("bg.arrow");
        let mut b = BackgroundWriter::new(
            ShardWriter::create_with_level(
                &bg,
                sample_schema(true, HashMap::new()),
                Compression::Zstd,
                Some(1),
            )
            .unwrap(),
            3,
        );
        // Handed over in other groupings, stored as the same batches of 3 (3 + 3 + 1).
        for ch in [&rows[..1], &rows[1..5], &rows[5..5], &rows[5..]] {
            b.write(ch.to_vec()).unwrap();
        }
        assert_eq!(b.rows(), 7);
        assert!(!bg.exists());
        assert_eq!(b.finish().unwrap(), 7);
        assert_eq!(std::fs::read(&bg).unwrap(), std::fs::read(&direct).unwrap());
        // A level only means something for zstd; out-of-range levels are refused up front.
        let lz = ShardWriter::create_with_level(
            &dir.path().join("x.arrow"),
            sample_schema(true, HashMap::new()),
            Compression::Lz4,
            Some(1),
        );
        assert!(lz.err().unwrap().to_string().contains("zstd only"));
        assert!(
            ShardWriter::create_with_level(
                &dir.path().join("y.arrow"),
                sample_schema(true, HashMap::new()),
                Compression::Zstd,
                Some(99)
            )
            .is_err()
        );
        // A write error (batch that does not fit the schema) surfaces, and nothing is left behind.
        let bad = dir.path().join("bad.arrow");
        let wrong = Schema::new(vec![Field::new("key", DataType::Int32, false)]);
        let mut b = BackgroundWriter::new(ShardWriter::create(&bad, wrong, Compression::None).unwrap(), 1);
        let mut first = Ok(());
        for _ in 0..3 {
            first = first.and(b.write(vec![sample(1, Some(vec![1; 6]))]));
        }
        let e = first
            .and_then(|_| b.finish().map(|_| ()))
            .unwrap_err()
            .to_string();
        assert!(e.contains("building batch"), "{e}");
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(left.len(), 2, "{left:?}");
    }

    #[test]
    fn truncation_is_detected() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.arrow");
        let mut w = ShardWriter::create(&p, sample_schema(true, HashMap::new()), Compression::None).unwrap();
        w.write_samples(&[sample(1, Some(vec![7; 6]))]).unwrap();
        w.finish().unwrap();
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() - 20]).unwrap();
        let e = verify(&p).unwrap_err().to_string();
        assert!(e.contains("t.arrow"), "{e}");
    }
}
