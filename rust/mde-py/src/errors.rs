//! The native module raises mde's own exception classes (`mde.errors`), imported rather than
//! defined here, so `except mde.errors.ShardError` catches a failure from Rust and from Python
//! alike. Core errors map by kind: a missing file is a `FileNotFoundError`, a permission problem
//! a `PermissionError`, any other I/O failure an `OSError`; an internal failure is a
//! `RuntimeError` (a bug shows its traceback).

use std::io::ErrorKind;

use mde_core::error::CoreError;
use pyo3::PyErr;
use pyo3::exceptions::PyRuntimeError;

pyo3::import_exception!(mde.errors, MdeError);
pyo3::import_exception!(mde.errors, InputError);
pyo3::import_exception!(mde.errors, KittiFormatError);
pyo3::import_exception!(mde.errors, ShardError);
pyo3::import_exception!(mde.errors, VerifyError);
pyo3::import_exception!(mde.errors, MissingInputError);
pyo3::import_exception!(mde.errors, StorageError);
pyo3::import_exception!(mde.errors, StoragePermissionError);

/// The Python exception for a core error.
pub fn err(e: CoreError) -> PyErr {
    let msg = e.to_string();
    match e.io_kind() {
        Some(ErrorKind::NotFound) => return MissingInputError::new_err(msg),
        Some(ErrorKind::PermissionDenied) => return StoragePermissionError::new_err(msg),
        Some(_) => return StorageError::new_err(msg),
        None => {}
    }
    match e {
        CoreError::NotFound { .. } | CoreError::Io { .. } => unreachable!("mapped by kind above"),
        CoreError::Format { .. } => KittiFormatError::new_err(msg),
        CoreError::Shard { .. } => ShardError::new_err(msg),
        CoreError::Verify { .. } => VerifyError::new_err(msg),
        CoreError::Invalid(_) => InputError::new_err(msg),
        CoreError::Internal(_) => PyRuntimeError::new_err(msg),
    }
}

/// A bad argument from Python (a mode name, a size, an array's shape).
pub fn bad(msg: impl Into<String>) -> PyErr {
    InputError::new_err(msg.into())
}

/// The exception classes the module exposes under their old names (`_native.ShardError`...).
pub fn register(m: &pyo3::Bound<'_, pyo3::types::PyModule>) -> pyo3::PyResult<()> {
    use pyo3::types::PyModuleMethods;
    let py = m.py();
    m.add("MdeError", py.get_type::<MdeError>())?;
    m.add("KittiFormatError", py.get_type::<KittiFormatError>())?;
    m.add("ShardError", py.get_type::<ShardError>())?;
    Ok(())
}
