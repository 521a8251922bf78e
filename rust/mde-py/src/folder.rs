//! The folder-layout shard writer ([`mde_core::prepare::folder::FolderWriter`]): each frame is a
//! [`FolderFrame`] naming its files and geometry; the work runs with the GIL released.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Mutex;

use mde_core::prepare::folder::{self, FolderDepth, camera_matrix};
use mde_core::prepare::{RowId, StoreOptions};
use pyo3::prelude::*;

use crate::errors::{bad, err};
use crate::prepare::parse_compression;
use crate::resize::{parse_filter, parse_sparse};

/// One camera image of a folder dataset: its row id, files and native geometry.
#[pyclass(module = "mde._native", frozen)]
pub struct FolderFrame {
    inner: folder::FolderFrame,
}

#[pymethods]
impl FolderFrame {
    #[new]
    #[pyo3(signature = (key, drive, frame, side, image, *, size, intrinsics, calib, depth_png = None,
                        lidar = None, lidar_to_camera = None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        key: String,
        drive: String,
        frame: i32,
        side: String,
        image: PathBuf,
        size: (u32, u32),
        intrinsics: [f64; 4],
        calib: PathBuf,
        depth_png: Option<PathBuf>,
        lidar: Option<PathBuf>,
        lidar_to_camera: Option<Vec<f64>>,
    ) -> PyResult<Self> {
        let depth = match (depth_png, lidar, lidar_to_camera) {
            (None, None, _) => FolderDepth::None,
            (Some(p), None, _) => FolderDepth::Png(p),
            (None, Some(path), Some(t)) => {
                let t: [f64; 16] = t.try_into().map_err(|v: Vec<f64>| {
                    bad(format!("lidar_to_camera must hold 16 values, got {}", v.len()))
                })?;
                FolderDepth::Lidar {
                    path,
                    matrix: camera_matrix(intrinsics, &t),
                }
            }
            (None, Some(_), None) => return Err(bad("lidar needs lidar_to_camera (a row-major 4x4)")),
            (Some(_), Some(_), _) => return Err(bad("give depth_png or lidar, not both")),
        };
        if size.0 == 0 || size.1 == 0 {
            return Err(bad(format!("size must be positive, got {size:?}")));
        }
        Ok(Self {
            inner: folder::FolderFrame {
                id: RowId {
                    key,
                    drive,
                    frame,
                    side,
                },
                image,
                size,
                intrinsics,
                depth,
                calib,
            },
        })
    }

    #[getter]
    fn key(&self) -> &str {
        &self.inner.id.key
    }
}

/// Writes one prepared shard of folder frames; it lands in `path` only when `finish()` succeeds.
#[pyclass(module = "mde._native")]
pub struct FolderPrepareWriter {
    inner: Mutex<folder::FolderWriter>,
}

#[pymethods]
impl FolderPrepareWriter {
    #[new]
    #[pyo3(signature = (path, *, depth = false, size = None, image_filter = "bilinear",
                        depth_resize = "nearest", compression = "zstd", compression_level = None,
                        metadata = None, workers = 1, batch_rows = 16))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        path: PathBuf,
        depth: bool,
        size: Option<(u32, u32)>,
        image_filter: &str,
        depth_resize: &str,
        compression: &str,
        compression_level: Option<i32>,
        metadata: Option<HashMap<String, String>>,
        workers: usize,
        batch_rows: usize,
    ) -> PyResult<Self> {
        let store = StoreOptions {
            size,
            image_filter: parse_filter(image_filter)?,
            depth_resize: parse_sparse(depth_resize)?,
        };
        let w = folder::FolderWriter::create(
            &path,
            depth,
            store,
            parse_compression(compression)?,
            compression_level,
            metadata.unwrap_or_default(),
            workers,
            batch_rows,
        )
        .map_err(err)?;
        Ok(Self { inner: Mutex::new(w) })
    }

    /// Prepare and append these frames, in order. Returns the keys stored with a null depth.
    fn add(&self, py: Python<'_>, frames: Vec<PyRef<'_, FolderFrame>>) -> PyResult<Vec<String>> {
        let frames: Vec<folder::FolderFrame> = frames.iter().map(|f| f.inner.clone()).collect();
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
