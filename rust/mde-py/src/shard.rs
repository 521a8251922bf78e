//! Reading and verifying prepared shards.

use std::path::PathBuf;

use mde_core::shard;
use numpy::IntoPyArray;
use numpy::ndarray::{Array2, Array3};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use crate::errors::err;

/// Rows in a shard after reading every record batch (raises ShardError when truncated/corrupt).
#[pyfunction]
pub fn verify_shard(py: Python<'_>, path: PathBuf) -> PyResult<usize> {
    py.detach(|| shard::verify(&path)).map_err(err)
}

/// Read every row of a prepared shard (for tests and tools; training uses the loader).
#[pyfunction]
pub fn read_shard<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyList>> {
    let rows = py.detach(|| shard::read_samples(&path)).map_err(err)?;
    let out = PyList::empty(py);
    for r in rows {
        let d = PyDict::new(py);
        d.set_item("key", &r.key)?;
        d.set_item("height", r.height)?;
        d.set_item("width", r.width)?;
        let (h, w) = (r.height as usize, r.width as usize);
        d.set_item(
            "image",
            Array3::from_shape_vec((h, w, 3), r.image)
                .unwrap()
                .into_pyarray(py),
        )?;
        match r.depth {
            Some(v) => d.set_item(
                "depth",
                Array2::from_shape_vec((h, w), v).unwrap().into_pyarray(py),
            )?,
            None => d.set_item("depth", py.None())?,
        }
        out.append(d)?;
    }
    Ok(out)
}
