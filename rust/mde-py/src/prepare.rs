//! The prepared-shard writer ([`mde_core::prepare::PrepareWriter`]): strings become options,
//! keys become frames; the work runs with the GIL released.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Mutex;

use mde_core::kitti::FrameRef;
use mde_core::prepare::{self, DepthSource, PrepareOptions};
use mde_core::shard::Compression;
use pyo3::prelude::*;

use crate::errors::{bad, err};
use crate::resize::{parse_filter, parse_sparse};

pub fn parse_compression(s: &str) -> PyResult<Compression> {
    Compression::parse(s).ok_or_else(|| bad(format!("compression must be zstd, lz4 or none, got {s:?}")))
}

/// Writes one prepared shard: frames go in by key, are decoded/projected/resized in parallel
/// in Rust, and land in `path` only when `finish()` succeeds.
#[pyclass(module = "mde._native")]
pub struct PrepareWriter {
    inner: Mutex<prepare::PrepareWriter>,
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
        let depth = DepthSource::parse(depth).ok_or_else(|| {
            bad(format!(
                "depth must be none, annotated, camera_z or velo_x, got {depth:?}"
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
        let w = prepare::PrepareWriter::create(
            &path,
            options,
            parse_compression(compression)?,
            compression_level,
            metadata.unwrap_or_default(),
            workers,
            batch_rows,
        )
        .map_err(err)?;
        Ok(Self { inner: Mutex::new(w) })
    }

    /// Prepare and append these frames (canonical keys); rows are stored in record batches of
    /// `batch_rows`. Returns the keys whose depth came out null (missing annotated GT).
    fn add(&self, py: Python<'_>, keys: Vec<String>) -> PyResult<Vec<String>> {
        let frames = keys
            .iter()
            .map(|k| FrameRef::parse_line(k).map_err(bad))
            .collect::<PyResult<Vec<_>>>()?;
        py.detach(|| self.inner.lock().unwrap().add(&frames)).map_err(err)
    }

    /// Finish the file (footer, fsync, rename). Returns the number of rows.
    fn finish(&self, py: Python<'_>) -> PyResult<usize> {
        py.detach(|| self.inner.lock().unwrap().finish()).map_err(err)
    }

    /// Drop the temporary file without writing anything under the final name.
    fn abort(&self, py: Python<'_>) {
        py.detach(|| self.inner.lock().unwrap().abort())
    }

    #[getter]
    fn rows(&self, py: Python<'_>) -> usize {
        py.detach(|| self.inner.lock().unwrap().rows())
    }
}
