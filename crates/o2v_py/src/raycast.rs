//! `VoxelMap.raycast` and `VoxelMap.sample_rays`: ray traversal of the base grid and render sampling
//! (`o2v_core::raycast`). Validation and numpy conversion only.

use crate::args::IntArg;
use crate::arrays::{Dim, array, as_points, require_finite, slice, to_1d, to_2d};
use crate::errors::IntoPyResult;
use crate::map::PyVoxelMap;
use numpy::{PyArray1, PyArray2, PyUntypedArrayMethods};
use o2v_core::raycast::{MAX_SAMPLES_PER_RAY, RaySampling};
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
    let origins = array::<f32>(origins, "origins", &[Dim::Any("R"), Dim::Fixed(3)])?;
    let directions = array::<f32>(directions, "directions", &[Dim::Any("R"), Dim::Fixed(3)])?;
    let t_max = array::<f32>(t_max, "t_max", &[Dim::Any("R")])?;
    let rays = origins.shape()[0];
    same_rays("directions", directions.shape()[0], rays)?;
    same_rays("t_max", t_max.shape()[0], rays)?;
    require_finite("origins", slice(&origins, "origins")?)?;
    require_finite("t_max", slice(&t_max, "t_max")?)?;
    Ok(Rays {
        origins,
        directions,
        t_max,
    })
}

fn same_rays(name: &str, got: usize, rays: usize) -> PyResult<()> {
    if got != rays {
        return Err(PyValueError::new_err(format!(
            "{name}: expected {rays} rays (as many as origins), got {got}"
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
        let checked = rays(origins, directions, t_max)?;
        let origins = as_points(slice(&checked.origins, "origins")?);
        let directions = as_points(slice(&checked.directions, "directions")?);
        let t_max = slice(&checked.t_max, "t_max")?;
        let hits = self
            .with_read(py, |map| map.raycast(origins, directions, t_max))?
            .py()?;
        Ok((
            to_1d(py, hits.offsets),
            to_1d(py, hits.voxel_ids),
            to_1d(py, hits.t_near),
            to_1d(py, hits.t_far),
        ))
    }

    /// Render samples per ray: `(t (R, k+j) float32, valid (R, k+j) bool)` with `k = n_stratified` samples over the
    /// crossed voxels and `j = n_surface` around `depth` (see `_core.pyi`).
    #[pyo3(signature = (
        origins, directions, t_max, depth, n_stratified, n_surface, surface_band = 0.05, seed = IntArg::of(0),
        jitter = true
    ))]
    #[allow(clippy::too_many_arguments, clippy::type_complexity)]
    fn sample_rays<'py>(
        &self,
        py: Python<'py>,
        origins: &Bound<'py, PyAny>,
        directions: &Bound<'py, PyAny>,
        t_max: &Bound<'py, PyAny>,
        depth: &Bound<'py, PyAny>,
        n_stratified: IntArg,
        n_surface: IntArg,
        surface_band: f32,
        seed: IntArg,
        jitter: bool,
    ) -> PyResult<(Bound<'py, PyArray2<f32>>, Bound<'py, PyArray2<bool>>)> {
        let checked = rays(origins, directions, t_max)?;
        let depth_array = array::<f32>(depth, "depth", &[Dim::Any("R")])?;
        same_rays("depth", depth_array.shape()[0], checked.origins.shape()[0])?;
        let most = MAX_SAMPLES_PER_RAY as i128;
        let sampling = RaySampling {
            n_stratified: n_stratified.within("n_stratified", 0, most)?,
            n_surface: n_surface.within("n_surface", 0, most)?,
            surface_band,
            seed: seed.within("seed", 0, u64::MAX as i128)?,
            jitter,
        };
        let origins = as_points(slice(&checked.origins, "origins")?);
        let directions = as_points(slice(&checked.directions, "directions")?);
        let t_max = slice(&checked.t_max, "t_max")?;
        let depth = slice(&depth_array, "depth")?;
        let samples = self
            .with_read(py, |map| map.sample_rays(origins, directions, t_max, depth, &sampling))?
            .py()?;
        let per_ray = samples.samples_per_ray;
        let rays = origins.len();
        if per_ray == 0 {
            let t = numpy::ndarray::Array2::<f32>::zeros((rays, 0));
            let valid = numpy::ndarray::Array2::<bool>::from_elem((rays, 0), false);
            return Ok((
                numpy::IntoPyArray::into_pyarray(t, py),
                numpy::IntoPyArray::into_pyarray(valid, py),
            ));
        }
        Ok((to_2d(py, samples.t, per_ray), to_2d(py, samples.valid, per_ray)))
    }
}
