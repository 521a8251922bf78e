//! The pseudo-label shard writer and reader.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use mde_core::error::CoreError;
use mde_core::pseudo::{self, quantize_confidence};
use mde_core::shard::Compression;
use numpy::IntoPyArray;
use numpy::ndarray::Array2;
use numpy::{PyArrayMethods, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;
use pyo3::types::PyList;

use crate::errors::{bad, err};

/// An array's values in row-major order: borrowed when it is C-contiguous, else copied.
fn contiguous<'a, T: Copy>(a: &'a numpy::ndarray::ArrayView3<'_, T>) -> std::borrow::Cow<'a, [T]> {
    match a.as_slice() {
        Some(s) => std::borrow::Cow::Borrowed(s),
        None => std::borrow::Cow::Owned(a.iter().copied().collect()),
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
