//! The pseudo-label shard writer ([`mde_core::pseudo::BackgroundPseudoWriter`]) and reader:
//! numpy arrays become slices, read with the GIL released.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Mutex;

use mde_core::pseudo::{self, BackgroundPseudoWriter, Confidence};
use mde_core::shard::codec::Maps;
use numpy::IntoPyArray;
use numpy::ndarray::{Array2, ArrayView3};
use numpy::{PyArray3, PyArrayMethods, PyReadonlyArray3, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::PyList;

use crate::errors::{bad, err};
use crate::prepare::parse_compression;

/// An array's values in row-major order: borrowed when it is C-contiguous, else copied.
fn contiguous<'a, T: Copy>(a: &'a ArrayView3<'_, T>) -> std::borrow::Cow<'a, [T]> {
    match a.as_slice() {
        Some(s) => std::borrow::Cow::Borrowed(s),
        None => std::borrow::Cow::Owned(a.iter().copied().collect()),
    }
}

/// An (N, H, W) array of one of two dtypes.
enum Either<'py, A: numpy::Element, B: numpy::Element> {
    A(PyReadonlyArray3<'py, A>),
    B(PyReadonlyArray3<'py, B>),
}

fn either<'py, A: numpy::Element, B: numpy::Element>(
    a: &Bound<'py, PyUntypedArray>,
) -> Option<Either<'py, A, B>> {
    if let Ok(x) = a.cast::<PyArray3<A>>() {
        Some(Either::A(x.readonly()))
    } else {
        a.cast::<PyArray3<B>>().ok().map(|x| Either::B(x.readonly()))
    }
}

/// Writes a pseudo-label shard. `write` quantises, encodes and compresses in Rust with the GIL
/// released (maps in parallel) and hands the cells to a background thread that writes them;
/// `finish` waits for it, writes the footer, fsyncs and renames. Errors of the background
/// thread surface on the next `write` or on `finish`.
#[pyclass(module = "mde._native", frozen)]
pub struct PseudoWriter {
    path: PathBuf,
    height: usize,
    width: usize,
    inner: Mutex<BackgroundPseudoWriter>,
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
        let c = parse_compression(compression)?;
        let w = BackgroundPseudoWriter::create(&path, height, width, c, metadata.unwrap_or_default())
            .map_err(err)?;
        Ok(Self {
            path,
            height,
            width,
            inner: Mutex::new(w),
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
        let shape = [keys.len(), self.height, self.width];
        if depth.shape() != shape {
            return Err(bad(format!(
                "depth must be {shape:?} (one map per key), got {:?}",
                depth.shape()
            )));
        }
        let depth = either::<f32, u16>(depth).ok_or_else(|| {
            PyTypeError::new_err(format!(
                "depth must be float32 (metres) or uint16 (KITTI units), got {}",
                depth.dtype()
            ))
        })?;
        let conf =
            match confidence.filter(|c| !c.is_none()) {
                None => None,
                Some(c) => {
                    if c.shape() != shape {
                        return Err(bad(format!("confidence must be {shape:?}, got {:?}", c.shape())));
                    }
                    Some(either::<f32, u8>(c).ok_or_else(|| {
                        bad(format!("confidence must be float32 or uint8, got {}", c.dtype()))
                    })?)
                }
            };
        let dv = match &depth {
            Either::A(a) => Either2::A(a.as_array()),
            Either::B(a) => Either2::B(a.as_array()),
        };
        let cv = conf.as_ref().map(|c| match c {
            Either::A(a) => Either2::A(a.as_array()),
            Either::B(a) => Either2::B(a.as_array()),
        });
        py.detach(move || {
            let (metres, units);
            let maps = match &dv {
                Either2::A(a) => {
                    metres = contiguous(a);
                    Maps::Metres(&metres)
                }
                Either2::B(a) => {
                    units = contiguous(a);
                    Maps::Units(&units)
                }
            };
            let (unit, bytes);
            let conf = match &cv {
                None => None,
                Some(Either2::A(a)) => {
                    unit = contiguous(a);
                    Some(Confidence::Unit(&unit))
                }
                Some(Either2::B(a)) => {
                    bytes = contiguous(a);
                    Some(Confidence::Bytes(&bytes))
                }
            };
            self.inner.lock().unwrap().write(keys, maps, conf)
        })
        .map_err(err)
    }

    /// Finish the shard (footer, fsync, rename); returns the number of rows.
    fn finish(&self, py: Python<'_>) -> PyResult<usize> {
        py.detach(|| self.inner.lock().unwrap().finish()).map_err(err)
    }

    /// Discard everything; no file is left behind. A no-op after finish/abort.
    fn abort(&self, py: Python<'_>) {
        py.detach(|| self.inner.lock().unwrap().abort())
    }

    /// Rows handed to `write` so far.
    #[getter]
    fn rows(&self, py: Python<'_>) -> usize {
        py.detach(|| self.inner.lock().unwrap().rows())
    }

    #[getter]
    fn path(&self) -> PathBuf {
        self.path.clone()
    }
}

/// Views of an [`Either`], readable off the GIL.
enum Either2<'a, A, B> {
    A(ArrayView3<'a, A>),
    B(ArrayView3<'a, B>),
}

/// Read a pseudo-label shard: a list of (key, depth uint16 (H, W)), or with `confidence` of
/// (key, depth, confidence uint8 (H, W) or None when the shard holds none).
#[pyfunction]
#[pyo3(signature = (path, *, confidence = false))]
pub fn read_pseudo<'py>(py: Python<'py>, path: PathBuf, confidence: bool) -> PyResult<Bound<'py, PyList>> {
    let rows = py.detach(|| pseudo::read_pseudo(&path)).map_err(err)?;
    let out = PyList::empty(py);
    for r in rows {
        let shape = (r.height, r.width);
        let d = Array2::from_shape_vec(shape, r.depth).unwrap().into_pyarray(py);
        if confidence {
            let c = match r.confidence {
                // The reader checked every cell's size against its row's height and width.
                Some(c) => Array2::from_shape_vec(shape, c)
                    .unwrap()
                    .into_pyarray(py)
                    .into_any(),
                None => py.None().into_bound(py),
            };
            out.append((r.key, d, c))?;
        } else {
            out.append((r.key, d))?;
        }
    }
    Ok(out)
}
