//! Mapping of core errors to Python exceptions.

use o2v_core::O2vError;
use pyo3::exceptions::{PyFileNotFoundError, PyKeyError, PyOSError, PyPermissionError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;

pyo3::create_exception!(
    _core,
    O2vFormatError,
    pyo3::exceptions::PyValueError,
    "A saved map that is truncated, corrupt, or of another format version."
);

/// Convert a core error into the matching Python exception.
pub fn to_py(err: O2vError) -> PyErr {
    match err {
        O2vError::InvalidArgument { .. } => PyValueError::new_err(err.to_string()),
        O2vError::NotFound { .. } => PyKeyError::new_err(err.to_string()),
        O2vError::Format(_) => O2vFormatError::new_err(err.to_string()),
        O2vError::Io(e) => match e.kind() {
            std::io::ErrorKind::NotFound => PyFileNotFoundError::new_err(e.to_string()),
            std::io::ErrorKind::PermissionDenied => PyPermissionError::new_err(e.to_string()),
            _ => PyOSError::new_err(e.to_string()),
        },
    }
}

/// Extension trait: `core_result.py()?` converts the error.
pub trait IntoPyResult<T> {
    /// Convert the core result into a Python result.
    fn py(self) -> PyResult<T>;
}

impl<T> IntoPyResult<T> for o2v_core::Result<T> {
    fn py(self) -> PyResult<T> {
        self.map_err(to_py)
    }
}

/// A poisoned map lock (a previous call panicked while writing) becomes a RuntimeError.
pub fn poisoned() -> PyErr {
    PyRuntimeError::new_err("the map is unusable: an earlier call failed while modifying it")
}
