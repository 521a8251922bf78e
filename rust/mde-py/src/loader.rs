//! Bindings for the loader, the augmentation and the pseudo-label writer.
//!
//! Batches cross into Python without copies: each `Vec` the producer filled is moved into a
//! numpy array (`into_pyarray`), which `torch.from_numpy` then shares. Waiting for a batch,
//! building the index and quantising pseudo-labels all run with the GIL released.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, Weak};
use std::thread::JoinHandle;
use std::time::Duration;

use mde_core::augment::{self, AugmentConfig, AugmentParams, Normalize};
use mde_core::error::CoreError;
use mde_core::loader::{self as core, Batch, BufferPool, EpochIter, LoaderOptions, Next, SourceSpec};
use mde_core::pseudo::{self, quantize_confidence};
use mde_core::shard::Compression;
use numpy::ndarray::{Array1, Array2, Array3, ArrayView4};
use numpy::{
    IntoPyArray, PyArray2, PyArray3, PyArray4, PyArrayMethods, PyReadonlyArray2, PyReadonlyArray3,
    PyReadwriteArray4, PyUntypedArray, PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyRuntimeError, PyStopIteration};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyString};

use super::{bad, err};

/// `None` → no augmentation; a str → a preset; a dict → JSON (with an optional "preset" base).
fn augment_config(py: Python<'_>, obj: Option<&Bound<'_, PyAny>>) -> PyResult<AugmentConfig> {
    let Some(obj) = obj.filter(|o| !o.is_none()) else {
        return Ok(AugmentConfig::none());
    };
    if let Ok(s) = obj.cast::<PyString>() {
        let name = s.to_str()?;
        return AugmentConfig::preset(name).ok_or_else(|| {
            bad(format!(
                "augment must be one of {:?} or a dict, got {name:?}",
                AugmentConfig::PRESETS
            ))
        });
    }
    if obj.cast::<PyDict>().is_err() {
        return Err(bad(format!(
            "augment must be a preset name or a dict, got {}",
            obj.get_type().name()?
        )));
    }
    let json: String = py.import("json")?.call_method1("dumps", (obj,))?.extract()?;
    AugmentConfig::from_json(&json).map_err(err)
}

fn config_dict<'py>(py: Python<'py>, cfg: &AugmentConfig) -> PyResult<Bound<'py, PyAny>> {
    py.import("json")?.call_method1("loads", (cfg.to_json(),))
}

/// The configuration of a preset as a dict (`none`, `default`, `student`).
#[pyfunction]
pub fn augment_preset<'py>(py: Python<'py>, name: &str) -> PyResult<Bound<'py, PyAny>> {
    let c = AugmentConfig::preset(name).ok_or_else(|| {
        bad(format!(
            "unknown preset {name:?} (expected one of {:?})",
            AugmentConfig::PRESETS
        ))
    })?;
    config_dict(py, &c)
}

fn params_dict<'py>(py: Python<'py>, p: &AugmentParams) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("flip", p.flip)?;
    d.set_item("color", p.color)?;
    d.set_item("gamma", p.gamma)?;
    d.set_item("brightness", p.brightness)?;
    d.set_item("gain", p.gain.to_vec())?;
    d.set_item("saturation", p.saturation)?;
    d.set_item("crop", p.crop.is_some())?;
    d.set_item("crop_scale", p.crop_scale)?;
    match p.crop {
        Some(c) => d.set_item("crop_box", (c.top, c.left, c.height, c.width))?,
        None => d.set_item("crop_box", py.None())?,
    }
    d.set_item("rotate", p.angle != 0.0)?;
    d.set_item("angle", p.angle)?;
    Ok(d)
}

/// Augment one sample exactly as the loader would for `(seed, epoch, index)`:
/// returns (image float32 (3, H, W) in [0, 1], depth float32 (H, W), drawn parameters).
#[pyfunction]
#[pyo3(signature = (image, depth, config, seed, epoch, index, *, output_size = None))]
#[allow(clippy::too_many_arguments, clippy::type_complexity)]
pub fn augment_sample<'py>(
    py: Python<'py>,
    image: PyReadonlyArray3<'py, u8>,
    depth: Option<PyReadonlyArray2<'py, f32>>,
    config: Option<&Bound<'py, PyAny>>,
    seed: u64,
    epoch: u64,
    index: u64,
    output_size: Option<(usize, usize)>,
) -> PyResult<(
    Bound<'py, PyArray3<f32>>,
    Bound<'py, PyArray2<f32>>,
    Bound<'py, PyDict>,
)> {
    let cfg = augment_config(py, config)?;
    let s = image.shape();
    if s[2] != 3 {
        return Err(bad(format!("image must be (H, W, 3) uint8, got {s:?}")));
    }
    let (h, w) = (s[0], s[1]);
    let (oh, ow) = output_size.unwrap_or((h, w));
    let img: Vec<u8> = image.as_array().iter().copied().collect();
    let dep: Option<Vec<f32>> = match &depth {
        Some(d) => {
            if d.shape() != [h, w] {
                return Err(bad(format!(
                    "depth must be (H, W) = ({h}, {w}), got {:?}",
                    d.shape()
                )));
            }
            Some(d.as_array().iter().copied().collect())
        }
        None => None,
    };
    let (oi, od, p) = py
        .detach(|| -> Result<_, CoreError> {
            let p = AugmentParams::draw(&cfg, &mut augment::sample_rng(seed, epoch, index), h, w);
            let mut oi = vec![0f32; 3 * oh * ow];
            augment::augment_image(&img, h, w, oh, ow, &p, None, &mut oi)?;
            let mut od = vec![0f32; oh * ow];
            if let Some(d) = &dep {
                augment::augment_depth(d, h, w, oh, ow, &p, &mut od)?;
            }
            Ok((oi, od, p))
        })
        .map_err(err)?;
    Ok((
        Array3::from_shape_vec((3, oh, ow), oi).unwrap().into_pyarray(py),
        Array2::from_shape_vec((oh, ow), od).unwrap().into_pyarray(py),
        params_dict(py, &p)?,
    ))
}

/// An array's values in row-major order: borrowed when it is C-contiguous, else copied.
fn contiguous<'a, T: Copy>(a: &'a numpy::ndarray::ArrayView3<'_, T>) -> std::borrow::Cow<'a, [T]> {
    match a.as_slice() {
        Some(s) => std::borrow::Cow::Borrowed(s),
        None => std::borrow::Cow::Owned(a.iter().copied().collect()),
    }
}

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
    meta_items(py, &d, b.number, b.keys, b.rows, b.seed_index, b.source)?;
    Ok(d)
}

fn meta_items(
    py: Python<'_>,
    d: &Bound<'_, PyDict>,
    number: usize,
    keys: Vec<String>,
    rows: Vec<i64>,
    seed_index: Vec<i64>,
    source: Vec<i32>,
) -> PyResult<()> {
    d.set_item("keys", PyList::new(py, keys)?)?;
    d.set_item("index", Array1::from_vec(rows).into_pyarray(py))?;
    d.set_item("seed_index", Array1::from_vec(seed_index).into_pyarray(py))?;
    d.set_item("source", Array1::from_vec(source).into_pyarray(py))?;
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
                        weights = None, output_size = None, cache_mb = 256))]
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

    /// The key of a global row.
    fn key(&self, row: u64) -> PyResult<String> {
        if row >= self.inner.dataset().num_rows() {
            return Err(bad(format!("row {row} out of range")));
        }
        Ok(self.inner.dataset().key(row).to_string())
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
        meta_items(py, &d, b.number, b.keys, b.rows, b.seed_index, b.source)?;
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

enum Msg {
    /// Keys, encoded depth cells, encoded confidence cells.
    Write(Vec<String>, Vec<Vec<u8>>, Option<Vec<Vec<u8>>>),
    Finish(std::sync::mpsc::SyncSender<Result<usize, CoreError>>),
    Abort(std::sync::mpsc::SyncSender<()>),
}

/// Writes a pseudo-label shard. `write` quantises, encodes and compresses in Rust with the GIL
/// released (maps in parallel, on threads of that call) and hands the cells to a background
/// thread that writes them; `finish` waits for it, writes the footer, fsyncs and renames. Errors
/// of the background thread surface on the next `write` or on `finish`.
#[pyclass(module = "mde._native", frozen)]
pub struct PseudoWriter {
    path: PathBuf,
    height: usize,
    width: usize,
    tx: Mutex<Option<std::sync::mpsc::SyncSender<Msg>>>,
    handle: Mutex<Option<JoinHandle<()>>>,
    error: Arc<Mutex<Option<CoreError>>>,
    rows: AtomicUsize,
    /// Fixed by the first write: whether rows carry a confidence map.
    with_confidence: Mutex<Option<bool>>,
    /// How `depth` cells are encoded (fixed by the compression).
    encoding: pseudo::DepthEncoding,
    confidence_zstd: bool,
}

impl PseudoWriter {
    fn take_error(&self) -> PyResult<()> {
        match self.error.lock().unwrap().take() {
            Some(e) => Err(err(e)),
            None => Ok(()),
        }
    }
    fn join(&self, py: Python<'_>) {
        if let Some(h) = self.handle.lock().unwrap().take() {
            py.detach(|| {
                let _ = h.join();
            });
        }
    }
}

#[pymethods]
impl PseudoWriter {
    #[new]
    #[pyo3(signature = (path, height, width, *, compression = "zstd", metadata = None))]
    fn new(
        path: PathBuf,
        height: usize,
        width: usize,
        compression: &str,
        metadata: Option<HashMap<String, String>>,
    ) -> PyResult<Self> {
        let c = Compression::parse(compression).ok_or_else(|| {
            bad(format!(
                "compression must be zstd, lz4 or none, got {compression:?}"
            ))
        })?;
        let mut w = pseudo::PseudoWriter::create(&path, height, width, c, metadata.unwrap_or_default())
            .map_err(err)?;
        let (tx, rx) = std::sync::mpsc::sync_channel::<Msg>(4);
        let error: Arc<Mutex<Option<CoreError>>> = Arc::new(Mutex::new(None));
        let e2 = error.clone();
        let (encoding, confidence_zstd) = (w.encoding(), w.confidence_zstd());
        let handle = std::thread::Builder::new()
            .name("mde-pseudo-writer".into())
            .spawn(move || {
                let mut failed = false;
                for msg in rx {
                    match msg {
                        Msg::Write(keys, depth, conf) => {
                            if failed {
                                continue;
                            }
                            if let Err(e) = w.write_cells(&keys, &depth, conf.as_deref()) {
                                *e2.lock().unwrap() = Some(e);
                                failed = true;
                            }
                        }
                        Msg::Finish(reply) => {
                            let r = if failed {
                                Err(CoreError::shard(
                                    w.path(),
                                    "an earlier write failed; nothing was written",
                                ))
                            } else {
                                w.finish()
                            };
                            let _ = reply.send(r);
                            return;
                        }
                        Msg::Abort(reply) => {
                            w.abort();
                            let _ = reply.send(());
                            return;
                        }
                    }
                }
                // Dropped without finish: `w` goes out of scope and removes its temporary file.
            })
            .map_err(|e| bad(format!("cannot start the writer thread: {e}")))?;
        Ok(Self {
            path,
            height,
            width,
            tx: Mutex::new(Some(tx)),
            handle: Mutex::new(Some(handle)),
            error,
            rows: AtomicUsize::new(0),
            with_confidence: Mutex::new(None),
            encoding,
            confidence_zstd,
        })
    }

    /// Append rows: `keys` (N), `depth` (N, H, W) float32 metres (≤0 or non-finite = invalid)
    /// or uint16 already in KITTI units (metres·256, 0 = invalid), `confidence` (N, H, W)
    /// float32 in [0, 1] or uint8, or None (fixed by the first write).
    #[pyo3(signature = (keys, depth, confidence = None))]
    fn write(
        &self,
        py: Python<'_>,
        keys: Vec<String>,
        depth: &Bound<'_, PyUntypedArray>,
        confidence: Option<&Bound<'_, PyUntypedArray>>,
    ) -> PyResult<()> {
        self.take_error()?;
        let shape = [keys.len(), self.height, self.width];
        if depth.shape() != shape {
            return Err(bad(format!(
                "depth must be {shape:?} (one map per key), got {:?}",
                depth.shape()
            )));
        }
        enum Depth<'a> {
            F(numpy::PyReadonlyArray3<'a, f32>),
            Q(numpy::PyReadonlyArray3<'a, u16>),
        }
        let depth = if let Ok(a) = depth.cast::<numpy::PyArray3<f32>>() {
            Depth::F(a.readonly())
        } else if let Ok(a) = depth.cast::<numpy::PyArray3<u16>>() {
            Depth::Q(a.readonly())
        } else {
            return Err(pyo3::exceptions::PyTypeError::new_err(format!(
                "depth must be float32 (metres) or uint16 (KITTI units), got {}",
                depth.dtype()
            )));
        };
        enum Conf<'a> {
            F(numpy::PyReadonlyArray3<'a, f32>),
            U(numpy::PyReadonlyArray3<'a, u8>),
        }
        let conf = match confidence.filter(|c| !c.is_none()) {
            None => None,
            Some(c) => {
                if c.shape() != shape {
                    return Err(bad(format!("confidence must be {shape:?}, got {:?}", c.shape())));
                }
                if let Ok(a) = c.cast::<numpy::PyArray3<f32>>() {
                    Some(Conf::F(a.readonly()))
                } else if let Ok(a) = c.cast::<numpy::PyArray3<u8>>() {
                    Some(Conf::U(a.readonly()))
                } else {
                    return Err(bad(format!(
                        "confidence must be float32 or uint8, got {}",
                        c.dtype()
                    )));
                }
            }
        };
        {
            let mut wc = self.with_confidence.lock().unwrap();
            match *wc {
                Some(c) if c != conf.is_some() => {
                    return Err(bad(format!(
                        "{}: the first write {} a confidence map, so every write must {}",
                        self.path.display(),
                        if c { "had" } else { "had no" },
                        if c { "pass one" } else { "omit it" }
                    )));
                }
                _ => *wc = Some(conf.is_some()),
            }
        }
        enum View<'a> {
            F(numpy::ndarray::ArrayView3<'a, f32>),
            Q(numpy::ndarray::ArrayView3<'a, u16>),
        }
        let dv = match &depth {
            Depth::F(a) => View::F(a.as_array()),
            Depth::Q(a) => View::Q(a.as_array()),
        };
        let cv = conf.as_ref().map(|c| match c {
            Conf::F(a) => either_f(a.as_array()),
            Conf::U(a) => either_u(a.as_array()),
        });
        let tx = self
            .tx
            .lock()
            .unwrap()
            .clone()
            .ok_or_else(|| bad("writer already finished or aborted"))?;
        let n = keys.len();
        let (plane, width) = (self.height * self.width, self.width);
        let (encoding, confidence_zstd) = (self.encoding, self.confidence_zstd);
        // Quantised, encoded and compressed here, map by map in parallel; the writer thread
        // only appends the cells, overlapping the caller's next batch.
        let sent = py
            .detach(move || -> Result<bool, CoreError> {
                let (metres, units);
                let maps = match &dv {
                    View::F(a) => {
                        metres = contiguous(a);
                        pseudo::Maps::Metres(&metres)
                    }
                    View::Q(a) => {
                        units = contiguous(a);
                        pseudo::Maps::Units(&units)
                    }
                };
                let cells = pseudo::encode_cells(maps, width, plane, encoding)?;
                let conf = match cv {
                    Some(c) => Some(pseudo::encode_confidence_cells(
                        &c.into_bytes(),
                        plane,
                        confidence_zstd,
                    )?),
                    None => None,
                };
                Ok(tx.send(Msg::Write(keys, cells, conf)).is_ok())
            })
            .map_err(err)?;
        if !sent {
            self.take_error()?;
            return Err(PyRuntimeError::new_err(format!(
                "{}: the writer thread has stopped",
                self.path.display()
            )));
        }
        self.rows.fetch_add(n, Ordering::Relaxed);
        Ok(())
    }

    /// Finish the shard (footer, fsync, rename); returns the number of rows.
    fn finish(&self, py: Python<'_>) -> PyResult<usize> {
        let tx = self
            .tx
            .lock()
            .unwrap()
            .take()
            .ok_or_else(|| bad("writer already finished or aborted"))?;
        let (rtx, rrx) = std::sync::mpsc::sync_channel(1);
        let sent = tx.send(Msg::Finish(rtx)).is_ok();
        drop(tx);
        let r = if sent {
            py.detach(move || rrx.recv().ok())
        } else {
            None
        };
        self.join(py);
        self.take_error()?;
        match r {
            Some(r) => r.map_err(err),
            None => Err(PyRuntimeError::new_err(format!(
                "{}: the writer thread has stopped",
                self.path.display()
            ))),
        }
    }

    /// Discard everything; no file is left behind. A no-op after finish/abort.
    fn abort(&self, py: Python<'_>) {
        if let Some(tx) = self.tx.lock().unwrap().take() {
            let (rtx, rrx) = std::sync::mpsc::sync_channel(1);
            if tx.send(Msg::Abort(rtx)).is_ok() {
                drop(tx);
                let _ = py.detach(move || rrx.recv());
            }
        }
        self.join(py);
        self.error.lock().unwrap().take();
    }

    /// Rows handed to `write` so far.
    #[getter]
    fn rows(&self) -> usize {
        self.rows.load(Ordering::Relaxed)
    }

    #[getter]
    fn path(&self) -> PathBuf {
        self.path.clone()
    }
}

impl Drop for PseudoWriter {
    fn drop(&mut self) {
        // Closing the channel makes the thread drop the unfinished writer (removing its temp file).
        self.tx.lock().unwrap().take();
        if let Some(h) = self.handle.lock().unwrap().take() {
            let _ = h.join();
        }
    }
}

/// A confidence view of either dtype, quantised off the GIL.
enum ConfView<'a> {
    F(numpy::ndarray::ArrayView3<'a, f32>),
    U(numpy::ndarray::ArrayView3<'a, u8>),
}

fn either_f(a: numpy::ndarray::ArrayView3<'_, f32>) -> ConfView<'_> {
    ConfView::F(a)
}
fn either_u(a: numpy::ndarray::ArrayView3<'_, u8>) -> ConfView<'_> {
    ConfView::U(a)
}

impl ConfView<'_> {
    fn into_bytes(self) -> Vec<u8> {
        match self {
            ConfView::F(a) => a.iter().map(|&c| quantize_confidence(c)).collect(),
            ConfView::U(a) => a.iter().copied().collect(),
        }
    }
}

/// Read a pseudo-label shard: a list of (key, depth uint16 (H, W)).
#[pyfunction]
pub fn read_pseudo<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyList>> {
    let rows = py.detach(|| pseudo::read_pseudo(&path)).map_err(err)?;
    let out = PyList::empty(py);
    for r in rows {
        let a = Array2::from_shape_vec((r.height, r.width), r.depth)
            .unwrap()
            .into_pyarray(py);
        out.append((r.key, a))?;
    }
    Ok(out)
}
