//! Reading and verifying prepared shards.

use std::path::PathBuf;

use mde_core::shard;
use mde_core::shard::integrity::{self, Expected};
use numpy::IntoPyArray;
use numpy::ndarray::{Array2, Array3};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyList};

use crate::errors::err;

/// Rows in a shard after reading every record batch (raises ShardError when truncated/corrupt).
#[pyfunction]
pub fn verify_shard(py: Python<'_>, path: PathBuf) -> PyResult<usize> {
    py.detach(|| shard::verify(&path)).map_err(err)
}

/// Hold a shard to its manifest entry: its size, and its sha256 once per file and process
/// unless `MDE_VERIFY=0` (raises VerifyError naming the file). The registry of verified files
/// is the one the Rust readers use.
#[pyfunction]
#[pyo3(signature = (path, *, bytes = None, sha256 = None))]
pub fn check_shard(
    py: Python<'_>,
    path: PathBuf,
    bytes: Option<u64>,
    sha256: Option<String>,
) -> PyResult<()> {
    let e = Expected {
        bytes,
        sha256: sha256.map(|s| s.trim().to_ascii_lowercase()),
        rows: None,
    };
    py.detach(|| integrity::check(&path, &e)).map_err(err)
}

/// Full-file sha256 passes this process has run to verify shards.
#[pyfunction]
pub fn shard_hashes_computed() -> u64 {
    integrity::hashes_computed()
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

/// The prepared-shard schema (`depth`: with the depth column of labelled splits), without
/// metadata, as an Arrow IPC stream of no batches: `pyarrow.ipc.open_stream(b).schema`. Python
/// writers of that layout (the synthetic datasets of tests and benchmarks) take it from here.
#[pyfunction]
#[pyo3(signature = (*, depth))]
pub fn prepared_schema_ipc<'py>(py: Python<'py>, depth: bool) -> PyResult<Bound<'py, PyBytes>> {
    let schema = shard::sample_schema(depth, Default::default());
    let bytes = shard::schema_ipc_bytes(&schema).map_err(err)?;
    Ok(PyBytes::new(py, &bytes))
}
