//! Writing one prepared shard: items go in, are turned into samples in parallel on a rayon pool
//! and are stored by a writer thread; the file lands under its name only when `finish` succeeds.

use std::collections::HashMap;
use std::path::Path;

use rayon::prelude::*;

use super::{DepthSource, PREPARE_ZSTD_LEVEL, PrepareOptions, load_calibs, prepare_frame};
use crate::error::{CoreError, Result};
use crate::kitti::FrameRef;
use crate::parallel::ProcessPool;
use crate::shard::background::{BackgroundWriter, SampleBatcher};
use crate::shard::{Compression, Sample, ShardWriter, sample_schema};

/// Hand-overs waiting for the shard writer thread: one, so memory stays at about two groups.
const PREPARE_WRITER_QUEUE: usize = 1;

/// The shard half of a prepared-split writer, whatever the frames are: samples are made on
/// `workers` threads and stored in record batches of `batch_rows` by a writer thread.
pub struct SampleShardWriter {
    writer: Option<BackgroundWriter<SampleBatcher>>,
    pool: ProcessPool,
    has_depth: bool,
}

impl SampleShardWriter {
    /// `level` `None` means [`PREPARE_ZSTD_LEVEL`] for zstd (other codecs take no level).
    /// `size` is the stored (height, width), checked here; `None` is native.
    pub fn create(
        path: &Path,
        has_depth: bool,
        size: Option<(u32, u32)>,
        compression: Compression,
        level: Option<i32>,
        metadata: HashMap<String, String>,
        workers: usize,
        batch_rows: usize,
    ) -> Result<Self> {
        if batch_rows == 0 {
            return Err(CoreError::Invalid("batch_rows must be positive".into()));
        }
        if let Some((h, w)) = size
            && (h == 0 || w == 0)
        {
            return Err(CoreError::Invalid(format!("size must be positive, got {h}x{w}")));
        }
        let level = match (compression, level) {
            (Compression::Zstd, None) => Some(PREPARE_ZSTD_LEVEL),
            (_, l) => l,
        };
        let schema = sample_schema(has_depth, metadata);
        let w = ShardWriter::create_with_level(path, schema, compression, level)?;
        let sink = SampleBatcher::new(w, batch_rows);
        Ok(Self {
            writer: Some(BackgroundWriter::spawn(
                sink,
                "mde-shard-writer",
                PREPARE_WRITER_QUEUE,
            )?),
            pool: ProcessPool::new("mde-worker", workers.max(1)),
            has_depth,
        })
    }

    /// Make a sample of each item (in parallel; the first error in item order is returned) and
    /// append them in order. Returns the keys whose depth came out null.
    pub fn add_with<T: Sync>(
        &mut self,
        items: &[T],
        make: impl Fn(&T) -> Result<Sample> + Sync,
    ) -> Result<Vec<String>> {
        let w = self
            .writer
            .as_mut()
            .ok_or_else(|| CoreError::Invalid("writer already finished".into()))?;
        let pool = self.pool.get()?;
        // Small groups keep the writer thread (encoding, compression) busy alongside the pool
        // instead of idle until the end; the file's batches do not depend on this.
        let group = 2 * pool.current_num_threads();
        let mut nulls = Vec::new();
        for chunk in items.chunks(group) {
            let samples: Vec<Sample> = pool.install(|| chunk.par_iter().map(&make).collect::<Result<_>>())?;
            if self.has_depth {
                nulls.extend(
                    samples
                        .iter()
                        .filter(|s| s.depth.is_none())
                        .map(|s| s.key.clone()),
                );
            }
            w.write(samples)?;
        }
        Ok(nulls)
    }

    /// Finish the file (footer, fsync, rename). Returns the number of rows.
    pub fn finish(&mut self) -> Result<usize> {
        self.writer
            .take()
            .ok_or_else(|| CoreError::Invalid("writer already finished".into()))?
            .finish()
    }

    /// Drop the temporary file without writing anything under the final name.
    pub fn abort(&mut self) {
        if let Some(w) = self.writer.take() {
            w.abort();
        }
    }

    /// Rows handed over so far; 0 once finished or aborted.
    pub fn rows(&self) -> usize {
        self.writer.as_ref().map_or(0, |w| w.rows())
    }
}

/// Writes one prepared shard of KITTI frames: frames go in by key, are decoded, projected and
/// resized in parallel on `workers` threads, and are stored in record batches of `batch_rows`
/// by a writer thread; they land under `path` only when `finish` succeeds.
pub struct PrepareWriter {
    shard: SampleShardWriter,
    options: PrepareOptions,
}

impl PrepareWriter {
    /// `level` `None` means [`PREPARE_ZSTD_LEVEL`] for zstd (other codecs take no level).
    pub fn create(
        path: &Path,
        options: PrepareOptions,
        compression: Compression,
        level: Option<i32>,
        metadata: HashMap<String, String>,
        workers: usize,
        batch_rows: usize,
    ) -> Result<Self> {
        let shard = SampleShardWriter::create(
            path,
            options.depth != DepthSource::None,
            options.size,
            compression,
            level,
            metadata,
            workers,
            batch_rows,
        )?;
        Ok(Self { shard, options })
    }

    /// Prepare and append these frames. Returns the keys whose depth came out null (missing
    /// annotated GT).
    pub fn add(&mut self, frames: &[FrameRef]) -> Result<Vec<String>> {
        if self.shard.writer.is_none() {
            return Err(CoreError::Invalid("writer already finished".into()));
        }
        let calibs = load_calibs(&self.options.raw_root, frames)?;
        let o = &self.options;
        self.shard.add_with(frames, |f| {
            let c = calibs
                .get(&(f.date().to_string(), f.side.camera()))
                .ok_or_else(|| CoreError::Invalid(format!("no calibration loaded for {}", f.key())))?;
            prepare_frame(f, c, o)
        })
    }

    /// Finish the file (footer, fsync, rename). Returns the number of rows.
    pub fn finish(&mut self) -> Result<usize> {
        self.shard.finish()
    }

    /// Drop the temporary file without writing anything under the final name.
    pub fn abort(&mut self) {
        self.shard.abort()
    }

    /// Rows handed over so far; 0 once finished or aborted.
    pub fn rows(&self) -> usize {
        self.shard.rows()
    }
}
