//! The Python extension module `o2vmap._core`: a thin binding of `o2v_core` (validation, GIL release, numpy in/out).
//! One file per exposed concept; no algorithms here.

mod args;
mod arrays;
mod errors;
mod fusion;
mod hashgrid;
mod instances;
mod map;
mod persist;
mod raycast;
mod relevance;
mod threads;

use pyo3::prelude::*;

/// The extension module.
#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<map::PyVoxelMap>()?;
    m.add("O2vFormatError", m.py().get_type::<errors::O2vFormatError>())?;
    m.add_function(wrap_pyfunction!(hashgrid::hash_grid_corners, m)?)?;
    m.add_function(wrap_pyfunction!(hashgrid::scatter_weighted_rows, m)?)?;
    m.add_function(wrap_pyfunction!(hashgrid::row_adam_step, m)?)?;
    m.add_function(wrap_pyfunction!(threads::set_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(threads::num_threads, m)?)?;
    Ok(())
}
