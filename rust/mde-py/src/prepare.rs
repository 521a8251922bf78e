//! The prepared-shard writer: frames go in by key and are decoded, projected and resized in
//! Rust on a pool of the caller's size.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Mutex;

use mde_core::error::CoreError;
use mde_core::kitti::FrameRef;
use mde_core::prepare::{self, DepthSource, PrepareOptions};
use mde_core::shard::{self, BackgroundWriter, Compression, ShardWriter};
use pyo3::prelude::*;

use crate::errors::{bad, err};
use crate::resize::{parse_filter, parse_sparse};

/// zstd level of `prepare-kitti` shards unless the caller picks one.
const PREPARE_ZSTD_LEVEL: i32 = 1;

fn pool(workers: usize) -> PyResult<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(workers.max(1))
        .thread_name(|i| format!("mde-worker-{i}"))
        .build()
        .map_err(|e| bad(format!("cannot start {workers} worker threads: {e}")))
}

/// Writes one prepared shard: frames go in by key, are decoded/projected/resized in parallel
/// in Rust, and land in `path` only when `finish()` succeeds.
#[pyclass(module = "mde._native")]
pub struct PrepareWriter {
    writer: Mutex<Option<BackgroundWriter>>,
    options: PrepareOptions,
    pool: rayon::ThreadPool,
}

#[pymethods]
impl PrepareWriter {
    #[new]
    #[pyo3(signature = (path, raw_root, depth = "none", *, annotated_root = None, size = None,
                        image_filter = "bilinear", depth_resize = "nearest", missing_depth_is_null = false,
                        compression = "zstd", compression_level = None, metadata = None, workers = 1,
                        batch_rows = 16))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        path: PathBuf,
        raw_root: PathBuf,
        depth: &str,
        annotated_root: Option<PathBuf>,
        size: Option<(u32, u32)>,
        image_filter: &str,
        depth_resize: &str,
        missing_depth_is_null: bool,
        compression: &str,
        compression_level: Option<i32>,
        metadata: Option<HashMap<String, String>>,
        workers: usize,
        batch_rows: usize,
    ) -> PyResult<Self> {
        if batch_rows == 0 {
            return Err(bad("batch_rows must be positive"));
        }
        let depth = DepthSource::parse(depth).ok_or_else(|| {
            bad(format!(
                "depth must be none, annotated, camera_z or velo_x, got {depth:?}"
            ))
        })?;
        if let Some((h, w)) = size
            && (h == 0 || w == 0)
        {
            return Err(bad(format!("size must be positive, got {h}x{w}")));
        }
        let compression = Compression::parse(compression).ok_or_else(|| {
            bad(format!(
                "compression must be zstd, lz4 or none, got {compression:?}"
            ))
        })?;
        let options = PrepareOptions {
            raw_root,
            annotated_root,
            depth,
            size,
            image_filter: parse_filter(image_filter)?,
            depth_resize: parse_sparse(depth_resize)?,
            missing_depth_is_null,
        };
        let schema = shard::sample_schema(depth != DepthSource::None, metadata.unwrap_or_default());
        // Camera frames are noise-rich: zstd 1 stores them ~3% larger than zstd 3 at ~3x the speed.
        let level = match (compression, compression_level) {
            (Compression::Zstd, None) => Some(PREPARE_ZSTD_LEVEL),
            (_, l) => l,
        };
        let w = ShardWriter::create_with_level(&path, schema, compression, level).map_err(err)?;
        Ok(Self {
            writer: Mutex::new(Some(BackgroundWriter::new(w, batch_rows))),
            options,
            pool: pool(workers)?,
        })
    }

    /// Prepare and append these frames (canonical keys); rows are stored in record batches of
    /// `batch_rows`. Returns the keys whose depth came out null (missing annotated GT).
    fn add(&self, py: Python<'_>, keys: Vec<String>) -> PyResult<Vec<String>> {
        let frames = keys
            .iter()
            .map(|k| FrameRef::parse_line(k).map_err(bad))
            .collect::<PyResult<Vec<_>>>()?;
        py.detach(|| -> Result<Vec<String>, CoreError> {
            let mut guard = self.writer.lock().unwrap();
            let w = guard
                .as_mut()
                .ok_or_else(|| CoreError::Invalid("writer already finished".into()))?;
            let calibs = prepare::load_calibs(&self.options.raw_root, &frames)?;
            // Small groups keep the writer thread (encoding, compression) busy alongside the
            // pool instead of idle until the end; the file's batches do not depend on this.
            let group = 2 * self.pool.current_num_threads();
            let mut nulls = Vec::new();
            for chunk in frames.chunks(group) {
                let samples = prepare::prepare_frames(chunk, &calibs, &self.options, &self.pool)?;
                if self.options.depth != DepthSource::None {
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
        })
        .map_err(err)
    }

    /// Finish the file (footer, fsync, rename). Returns the number of rows.
    fn finish(&self, py: Python<'_>) -> PyResult<usize> {
        let w = self
            .writer
            .lock()
            .unwrap()
            .take()
            .ok_or_else(|| bad("writer already finished"))?;
        py.detach(|| w.finish()).map_err(err)
    }

    /// Drop the temporary file without writing anything under the final name.
    fn abort(&self) {
        self.writer.lock().unwrap().take();
    }

    #[getter]
    fn rows(&self) -> usize {
        self.writer.lock().unwrap().as_ref().map_or(0, |w| w.rows())
    }
}
