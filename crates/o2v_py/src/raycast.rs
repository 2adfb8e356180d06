//! `VoxelMap.raycast` and `VoxelMap.sample_rays`: ray traversal of the base grid and render sampling
//! (`o2v_core::raycast`). Validation and numpy conversion only.

use crate::arrays::{array, as_points, require_finite, slice, to_1d, to_2d, Dim};
use crate::errors::IntoPyResult;
use crate::map::PyVoxelMap;
use numpy::{PyArray1, PyArray2, PyUntypedArrayMethods};
use o2v_core::raycast::RaySampling;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

/// The checked ray arrays: origins (R,3), directions (R,3), t_max (R,), all float32 with the same R.
struct Rays<'py> {
    origins: numpy::PyReadonlyArrayDyn<'py, f32>,
    directions: numpy::PyReadonlyArrayDyn<'py, f32>,
    t_max: numpy::PyReadonlyArrayDyn<'py, f32>,
}

fn rays<'py>(
    origins: &Bound<'py, PyAny>,
    directions: &Bound<'py, PyAny>,
    t_max: &Bound<'py, PyAny>,
) -> PyResult<Rays<'py>> {
    let o = array::<f32>(origins, "origins", &[Dim::Any("R"), Dim::Fixed(3)])?;
    let d = array::<f32>(directions, "directions", &[Dim::Any("R"), Dim::Fixed(3)])?;
    let t = array::<f32>(t_max, "t_max", &[Dim::Any("R")])?;
    let r = o.shape()[0];
    same_rays("directions", d.shape()[0], r)?;
    same_rays("t_max", t.shape()[0], r)?;
    require_finite("origins", slice(&o, "origins")?)?;
    require_finite("t_max", slice(&t, "t_max")?)?;
    Ok(Rays {
        origins: o,
        directions: d,
        t_max: t,
    })
}

fn same_rays(name: &str, got: usize, r: usize) -> PyResult<()> {
    if got != r {
        return Err(PyValueError::new_err(format!(
            "{name}: expected {r} rays (as many as origins), got {got}"
        )));
    }
    Ok(())
}

#[pymethods]
impl PyVoxelMap {
    /// The allocated base voxels each ray crosses, ordered by t: `(offsets (R+1,) int64, voxel_ids (V,) int64,
    /// t_near (V,) float32, t_far (V,) float32)` (CSR; see `_core.pyi`).
    #[allow(clippy::type_complexity)]
    fn raycast<'py>(
        &self,
        py: Python<'py>,
        origins: &Bound<'py, PyAny>,
        directions: &Bound<'py, PyAny>,
        t_max: &Bound<'py, PyAny>,
    ) -> PyResult<(
        Bound<'py, PyArray1<i64>>,
        Bound<'py, PyArray1<i64>>,
        Bound<'py, PyArray1<f32>>,
        Bound<'py, PyArray1<f32>>,
    )> {
        let a = rays(origins, directions, t_max)?;
        let o = as_points(slice(&a.origins, "origins")?);
        let d = as_points(slice(&a.directions, "directions")?);
        let t = slice(&a.t_max, "t_max")?;
        let h = self.with_read(py, |map| map.raycast(o, d, t))?.py()?;
        Ok((
            to_1d(py, h.offsets),
            to_1d(py, h.voxel_ids),
            to_1d(py, h.t_near),
            to_1d(py, h.t_far),
        ))
    }

    /// Render samples per ray: `(t (R, k+j) float32, valid (R, k+j) bool)` with `k = n_stratified` samples over the
    /// crossed voxels and `j = n_surface` around `depth` (see `_core.pyi`).
    #[pyo3(signature = (origins, directions, t_max, depth, n_stratified, n_surface, surface_band = 0.05, seed = 0, jitter = true))]
    #[allow(clippy::too_many_arguments, clippy::type_complexity)]
    fn sample_rays<'py>(
        &self,
        py: Python<'py>,
        origins: &Bound<'py, PyAny>,
        directions: &Bound<'py, PyAny>,
        t_max: &Bound<'py, PyAny>,
        depth: &Bound<'py, PyAny>,
        n_stratified: usize,
        n_surface: usize,
        surface_band: f32,
        seed: u64,
        jitter: bool,
    ) -> PyResult<(Bound<'py, PyArray2<f32>>, Bound<'py, PyArray2<bool>>)> {
        let a = rays(origins, directions, t_max)?;
        let dep = array::<f32>(depth, "depth", &[Dim::Any("R")])?;
        same_rays("depth", dep.shape()[0], a.origins.shape()[0])?;
        let o = as_points(slice(&a.origins, "origins")?);
        let d = as_points(slice(&a.directions, "directions")?);
        let t = slice(&a.t_max, "t_max")?;
        let dp = slice(&dep, "depth")?;
        let cfg = RaySampling {
            n_stratified,
            n_surface,
            surface_band,
            seed,
            jitter,
        };
        let s = self.with_read(py, |map| map.sample_rays(o, d, t, dp, &cfg))?.py()?;
        let n = s.samples_per_ray;
        let r = o.len();
        if n == 0 {
            let t0 = numpy::ndarray::Array2::<f32>::zeros((r, 0));
            let v0 = numpy::ndarray::Array2::<bool>::from_elem((r, 0), false);
            return Ok((
                numpy::IntoPyArray::into_pyarray(t0, py),
                numpy::IntoPyArray::into_pyarray(v0, py),
            ));
        }
        Ok((to_2d(py, s.t, n), to_2d(py, s.valid, n)))
    }
}
