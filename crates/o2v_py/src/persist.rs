//! `VoxelMap` persistence methods: atomic save, checked load, and bytes round trips.

use crate::errors::IntoPyResult;
use crate::map::PyVoxelMap;
use crate::threads::run;
use o2v_core::VoxelMap;
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use std::path::PathBuf;

#[pymethods]
impl PyVoxelMap {
    /// Save the whole map to `path` atomically (temporary file + rename); the old file survives any failure.
    fn save(&self, py: Python<'_>, path: PathBuf) -> PyResult<()> {
        self.with_read(py, |m| m.save(&path))?.py()
    }

    /// Load a map saved by `save`; raises `O2vFormatError` for truncated, corrupt or other-version files.
    #[staticmethod]
    fn load(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        let map = run(py, || VoxelMap::load(&path))?.py()?;
        Ok(PyVoxelMap::from_core(map))
    }

    /// The map in the saved-file format, as bytes.
    fn to_bytes<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyBytes>> {
        let bytes = self.with_read(py, |m| m.to_bytes())?;
        Ok(PyBytes::new(py, &bytes))
    }

    /// Decode a map from `to_bytes` output; raises `O2vFormatError` when the data is not a valid map.
    #[staticmethod]
    fn from_bytes(py: Python<'_>, data: &[u8]) -> PyResult<Self> {
        let map = run(py, || VoxelMap::from_bytes(data))?.py()?;
        Ok(PyVoxelMap::from_core(map))
    }
}
