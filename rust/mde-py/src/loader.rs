//! The loader and its epoch iterator.
//!
//! Batches cross into Python without copies: each `Vec` the producer filled is moved into a
//! numpy array (`into_pyarray`), which `torch.from_numpy` then shares. Waiting for a batch and
//! building the index run with the GIL released.

use std::path::PathBuf;
use std::sync::{Arc, Mutex, Weak};
use std::time::Duration;

use mde_core::augment::Normalize;
use mde_core::loader::{self as core, Batch, BufferPool, EpochIter, LoaderOptions, Next, SourceSpec};
use numpy::ndarray::{Array1, Array2, ArrayView4};
use numpy::{IntoPyArray, PyArray4, PyReadwriteArray4, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyStopIteration};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use crate::augment::{augment_config, config_dict};
use crate::errors::{bad, err};

/// The owner of a batch array's memory (its numpy base object). When Python frees the array
/// (and every tensor sharing it), the buffer goes back to the loader's pool for a later batch.
#[pyclass(module = "mde._native")]
struct BatchBuffer {
    data: Vec<f32>,
    pool: Weak<BufferPool>,
}

impl Drop for BatchBuffer {
    fn drop(&mut self) {
        if let Some(p) = self.pool.upgrade() {
            p.give(std::mem::take(&mut self.data));
        }
    }
}

/// `data` as a (n, c, h, w) numpy array without a copy, owned by a [`BatchBuffer`].
fn pooled_array<'py>(
    py: Python<'py>,
    data: Vec<f32>,
    shape: (usize, usize, usize, usize),
    pool: &Arc<BufferPool>,
) -> PyResult<Bound<'py, PyArray4<f32>>> {
    let (n, c, h, w) = shape;
    assert_eq!(data.len(), n * c * h * w, "batch buffer size");
    let owner = Bound::new(
        py,
        BatchBuffer {
            data,
            pool: Arc::downgrade(pool),
        },
    )?;
    let ptr = owner.borrow_mut().data.as_mut_ptr();
    // SAFETY: the view spans exactly the Vec's values, and the Vec is never moved, resized or
    // read by Rust while its owner (the array's base object) is alive.
    unsafe {
        let view = ArrayView4::from_shape_ptr(shape, ptr as *const f32);
        Ok(PyArray4::borrow_from_array(&view, owner.into_any()))
    }
}

fn batch_dict<'py>(py: Python<'py>, b: Batch, pool: &Arc<BufferPool>) -> PyResult<Bound<'py, PyDict>> {
    let (n, h, w) = (b.len, b.height, b.width);
    let d = PyDict::new(py);
    d.set_item("image", pooled_array(py, b.image, (n, 3, h, w), pool)?)?;
    d.set_item("depth", pooled_array(py, b.depth, (n, 1, h, w), pool)?)?;
    if let Some(c) = b.confidence {
        d.set_item("confidence", pooled_array(py, c, (n, 1, h, w), pool)?)?;
    }
    right_items(py, &d, b.image_right, b.depth_right, (n, h, w), pool)?;
    meta_items(py, &d, b.number, b.keys, b.rows, b.seed_index, b.source, b.cutmix)?;
    Ok(d)
}

/// A pair batch's right views, `image_right` (n, 3, H, W) and `depth_right` (n, 1, H, W).
fn right_items(
    py: Python<'_>,
    d: &Bound<'_, PyDict>,
    image: Option<Vec<f32>>,
    depth: Option<Vec<f32>>,
    (n, h, w): (usize, usize, usize),
    pool: &Arc<BufferPool>,
) -> PyResult<()> {
    if let Some(v) = image {
        d.set_item("image_right", pooled_array(py, v, (n, 3, h, w), pool)?)?;
    }
    if let Some(v) = depth {
        d.set_item("depth_right", pooled_array(py, v, (n, 1, h, w), pool)?)?;
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn meta_items(
    py: Python<'_>,
    d: &Bound<'_, PyDict>,
    number: usize,
    keys: Vec<String>,
    rows: Vec<i64>,
    seed_index: Vec<i64>,
    source: Vec<i32>,
    cutmix: Vec<[i32; 5]>,
) -> PyResult<()> {
    d.set_item("keys", PyList::new(py, keys)?)?;
    d.set_item("index", Array1::from_vec(rows).into_pyarray(py))?;
    d.set_item("seed_index", Array1::from_vec(seed_index).into_pyarray(py))?;
    d.set_item("source", Array1::from_vec(source).into_pyarray(py))?;
    // (n, 5): [donor, top, left, height, width] per sample, [-1, 0, 0, 0, 0] without a box.
    let n = cutmix.len();
    let flat: Vec<i32> = cutmix.into_iter().flatten().collect();
    let cutmix = Array2::from_shape_vec((n, 5), flat).expect("n rows of 5");
    d.set_item("cutmix", cutmix.into_pyarray(py))?;
    d.set_item("batch", number)?;
    Ok(())
}

/// The native loader (see `mde.data.ShardLoader` for the documented Python API).
#[pyclass(module = "mde._native", frozen)]
pub struct Loader {
    inner: Arc<core::Loader>,
}

#[pymethods]
impl Loader {
    #[new]
    #[pyo3(signature = (sources, batch_size, *, seed = 0, rank = 0, world_size = 1, shuffle = true,
                        drop_last = true, threads = 2, prefetch = 2, normalize = None, augment = None,
                        weights = None, output_size = None, cache_mb = 256, confidence = false,
                        pairs = false, quasi_window = 0))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        sources: Vec<(PathBuf, Option<PathBuf>, f64)>,
        batch_size: usize,
        seed: u64,
        rank: usize,
        world_size: usize,
        shuffle: bool,
        drop_last: bool,
        threads: usize,
        prefetch: usize,
        normalize: Option<([f32; 3], [f32; 3])>,
        augment: Option<&Bound<'_, PyAny>>,
        weights: Option<Vec<f64>>,
        output_size: Option<(usize, usize)>,
        cache_mb: usize,
        confidence: bool,
        pairs: bool,
        quasi_window: usize,
    ) -> PyResult<Self> {
        let opts = LoaderOptions {
            batch_size,
            seed,
            rank,
            world_size,
            shuffle,
            drop_last,
            threads,
            prefetch,
            normalize: normalize.map(|(mean, std)| Normalize { mean, std }),
            augment: augment_config(py, augment)?,
            shares: weights,
            output_size,
            cache_bytes: cache_mb << 20,
            confidence,
            pairs,
            quasi_window,
        };
        let specs: Vec<SourceSpec> = sources
            .into_iter()
            .map(|(path, depth_from, weight)| SourceSpec {
                path,
                depth_from,
                weight,
            })
            .collect();
        let inner = py.detach(|| core::Loader::new(&specs, opts)).map_err(err)?;
        Ok(Self {
            inner: Arc::new(inner),
        })
    }

    /// Batches per epoch for this rank.
    #[getter]
    fn num_batches(&self) -> usize {
        self.inner.num_batches()
    }
    /// Samples per epoch for this rank.
    #[getter]
    fn num_samples(&self) -> usize {
        self.inner.num_samples()
    }
    /// Samples per epoch over all ranks (before the truncation to a multiple of world_size).
    #[getter]
    fn epoch_len(&self) -> u64 {
        self.inner.epoch_len()
    }
    /// Rows in the union of the sources.
    #[getter]
    fn num_rows(&self) -> u64 {
        self.inner.dataset().num_rows()
    }
    /// Stereo pairs indexed (None unless pairs = True).
    #[getter]
    fn num_pairs(&self) -> Option<u64> {
        self.inner.num_pairs()
    }
    /// Rows left out of pair mode for want of a partner (0 unless pairs = True).
    #[getter]
    fn unpaired(&self) -> u64 {
        self.inner.unpaired()
    }
    #[getter]
    fn output_size(&self) -> (usize, usize) {
        self.inner.output_size()
    }
    /// Samples each source contributes to an epoch.
    #[getter]
    fn source_counts(&self) -> Vec<u64> {
        self.inner.source_counts().to_vec()
    }
    #[getter]
    fn augment<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        config_dict(py, &self.inner.options().augment)
    }

    /// The key of a global sample id (a row; in pair mode a pair, whose left key it is).
    fn key(&self, row: u64) -> PyResult<String> {
        if row >= self.inner.num_ids() {
            return Err(bad(format!("sample {row} out of range")));
        }
        let (stored, _) = self.inner.sample_rows(row);
        Ok(self.inner.dataset().key(stored).to_string())
    }

    /// This rank's (rows, seed indices) for an epoch, in iteration order.
    fn epoch_indices<'py>(&self, py: Python<'py>, epoch: u64) -> (Bound<'py, PyAny>, Bound<'py, PyAny>) {
        let d = py.detach(|| self.inner.epoch_draws(epoch));
        let rows: Vec<i64> = d.iter().map(|x| x.row as i64).collect();
        let seeds: Vec<i64> = d.iter().map(|x| x.seed_index as i64).collect();
        (
            Array1::from_vec(rows).into_pyarray(py).into_any(),
            Array1::from_vec(seeds).into_pyarray(py).into_any(),
        )
    }

    /// Decode batch `number` of `epoch` synchronously.
    fn load_batch<'py>(&self, py: Python<'py>, epoch: u64, number: usize) -> PyResult<Bound<'py, PyDict>> {
        if number >= self.inner.num_batches() {
            return Err(bad(format!(
                "batch {number} out of range (epoch has {})",
                self.inner.num_batches()
            )));
        }
        let b = py
            .detach(|| {
                let draws = self.inner.epoch_draws(epoch);
                let bs = self.inner.options().batch_size;
                self.inner.load_batch(
                    epoch,
                    number,
                    &draws[number * bs..((number + 1) * bs).min(draws.len())],
                )
            })
            .map_err(err)?;
        batch_dict(py, b, self.inner.buffer_pool())
    }

    /// Stream `epoch` from batch `start_batch` (a producer thread decodes ahead).
    #[pyo3(signature = (epoch, start_batch = 0))]
    fn iter(&self, py: Python<'_>, epoch: u64, start_batch: usize) -> PyResult<LoaderIterator> {
        let it = py.detach(|| self.inner.iter(epoch, start_batch)).map_err(err)?;
        Ok(LoaderIterator {
            inner: Mutex::new(Some(it)),
            buffers: self.inner.buffer_pool().clone(),
        })
    }
}

/// One epoch of batches. `__next__` waits with the GIL released.
#[pyclass(module = "mde._native", frozen)]
pub struct LoaderIterator {
    inner: Mutex<Option<EpochIter>>,
    buffers: Arc<BufferPool>,
}

impl LoaderIterator {
    fn pop(&self, py: Python<'_>) -> PyResult<Option<Batch>> {
        if self
            .inner
            .lock()
            .unwrap()
            .as_ref()
            .is_some_and(|it| it.is_foreign())
        {
            return Err(PyRuntimeError::new_err(
                "this loader iterator was created in another process: after fork, create a new iterator in the child",
            ));
        }
        loop {
            let r = py.detach(|| {
                let mut g = self.inner.lock().unwrap();
                match g.as_mut() {
                    None => Next::End,
                    Some(it) => it.next_timeout(Duration::from_millis(50)),
                }
            });
            match r {
                Next::Batch(b) => return b.map(Some).map_err(err),
                Next::End => return Ok(None),
                Next::Pending => py.check_signals()?,
            }
        }
    }
}

#[pymethods]
impl LoaderIterator {
    fn __iter__(slf: PyRef<'_, Self>) -> PyRef<'_, Self> {
        slf
    }

    fn __next__<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        match self.pop(py)? {
            Some(b) => batch_dict(py, b, &self.buffers),
            None => Err(PyStopIteration::new_err(())),
        }
    }

    /// Pop the next batch into caller-owned float32 arrays `image` (≥n, 3, H, W) and
    /// `depth` (≥n, 1, H, W), e.g. pinned host memory. Returns the metadata dict (with "n"),
    /// or None at the end of the epoch.
    fn next_into<'py>(
        &self,
        py: Python<'py>,
        mut image: PyReadwriteArray4<'py, f32>,
        mut depth: PyReadwriteArray4<'py, f32>,
    ) -> PyResult<Option<Bound<'py, PyDict>>> {
        let Some(b) = self.pop(py)? else { return Ok(None) };
        let (n, h, w) = (b.len, b.height, b.width);
        let (si, sd) = (image.shape().to_vec(), depth.shape().to_vec());
        if si[0] < n || si[1..] != [3, h, w] || sd[0] < n || sd[1..] != [1, h, w] {
            return Err(bad(format!(
                "buffers must be (>={n}, 3, {h}, {w}) and (>={n}, 1, {h}, {w}) float32, got {si:?} and {sd:?}"
            )));
        }
        let img = image
            .as_slice_mut()
            .map_err(|_| bad("image buffer must be C-contiguous"))?;
        let dep = depth
            .as_slice_mut()
            .map_err(|_| bad("depth buffer must be C-contiguous"))?;
        py.detach(|| {
            img[..b.image.len()].copy_from_slice(&b.image);
            dep[..b.depth.len()].copy_from_slice(&b.depth);
        });
        self.buffers.give(b.image);
        self.buffers.give(b.depth);
        let d = PyDict::new(py);
        d.set_item("n", n)?;
        if let Some(c) = b.confidence {
            // Not copied into a caller buffer: shared like load_batch's arrays.
            d.set_item("confidence", pooled_array(py, c, (n, 1, h, w), &self.buffers)?)?;
        }
        // The right views of a pair batch, shared the same way (the buffers hold the left).
        right_items(py, &d, b.image_right, b.depth_right, (n, h, w), &self.buffers)?;
        meta_items(py, &d, b.number, b.keys, b.rows, b.seed_index, b.source, b.cutmix)?;
        Ok(Some(d))
    }

    /// Batches still to come.
    #[getter]
    fn remaining(&self) -> usize {
        self.inner.lock().unwrap().as_ref().map_or(0, |it| it.remaining())
    }

    /// Stop the producer thread now (also happens when the iterator is garbage-collected).
    fn close(&self, py: Python<'_>) {
        let it = self.inner.lock().unwrap().take();
        py.detach(move || drop(it));
    }
}
