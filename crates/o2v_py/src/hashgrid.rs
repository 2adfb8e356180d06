//! Module functions of the field's optimisation fast paths: color hash grid corners and their backward scatter,
//! and Adam on the rows of a table a step touches.

use crate::args::IntArg;
use crate::arrays::{Dim, array, as_points, slice, to_1d, to_2d, to_3d};
use crate::errors::IntoPyResult;
use crate::threads;
use numpy::{PyArray1, PyArray2, PyArray3, PyArrayMethods, PyUntypedArrayMethods};
use o2v_core::row_adam::{AdamParams, RowAdamTable};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

/// Hash-grid corners of `points` (P, 3) float32 on every level (`cell_sizes` in meters, `table_size` rows per
/// level): `(rows (U,) int64 distinct ascending, local (P, L, 8) int64 into rows, weights (P, L, 8)
/// float32)`.
#[pyfunction]
#[allow(clippy::type_complexity)]
pub fn hash_grid_corners<'py>(
    py: Python<'py>,
    points: &Bound<'py, PyAny>,
    cell_sizes: Vec<f64>,
    table_size: IntArg,
) -> PyResult<(
    Bound<'py, PyArray1<i64>>,
    Bound<'py, PyArray3<i64>>,
    Bound<'py, PyArray3<f32>>,
)> {
    let points_array = array::<f32>(points, "points", &[Dim::Any("P"), Dim::Fixed(3)])?;
    let points = as_points(slice(&points_array, "points")?);
    let table_size: u32 = table_size.within("table_size", 0, u32::MAX as i128)?;
    let levels = cell_sizes.len();
    if levels == 0 {
        return Err(PyValueError::new_err("cell_sizes: expected at least one level"));
    }
    let corners = threads::run(py, || {
        o2v_core::hashgrid::hash_grid_corners(points, &cell_sizes, table_size)
    })?
    .py()?;
    let count = points.len();
    Ok((
        to_1d(py, corners.rows.into_iter().map(i64::from).collect()),
        to_3d(py, corners.local.into_iter().map(i64::from).collect(), count, levels, 8),
        to_3d(py, corners.weights, count, levels, 8),
    ))
}

/// Backward of the weighted corner sums: `(num_rows, F)` float32 with `out[local[p, l, c]] += weights[p, l, c] *
/// grad[p, l]` for `local` (P, L, 8) int64, `weights` (P, L, 8) float32 and `grad` (P, L, F) float32.
#[pyfunction]
pub fn scatter_weighted_rows<'py>(
    py: Python<'py>,
    local: &Bound<'py, PyAny>,
    weights: &Bound<'py, PyAny>,
    grad: &Bound<'py, PyAny>,
    num_rows: IntArg,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let local_array = array::<i64>(local, "local", &[Dim::Any("P"), Dim::Any("L"), Dim::Fixed(8)])?;
    let shape = local_array.shape().to_vec();
    let (points, levels) = (shape[0], shape[1]);
    let weights_array = array::<f32>(
        weights,
        "weights",
        &[Dim::Fixed(points), Dim::Fixed(levels), Dim::Fixed(8)],
    )?;
    let grad_array = array::<f32>(grad, "grad", &[Dim::Fixed(points), Dim::Fixed(levels), Dim::Any("F")])?;
    let num_rows: usize = num_rows.within("num_rows", 0, u32::MAX as i128)?;
    let features = grad_array.shape()[2];
    let ids = slice(&local_array, "local")?;
    let weights = slice(&weights_array, "weights")?;
    let grad = slice(&grad_array, "grad")?;
    if let Some(bad) = ids.iter().find(|&&r| r < 0 || r as usize >= num_rows) {
        return Err(PyValueError::new_err(format!(
            "local: row {bad} is out of range for {num_rows} rows"
        )));
    }
    let out = threads::run(py, || {
        let ids32: Vec<u32> = ids.iter().map(|&r| r as u32).collect();
        o2v_core::hashgrid::scatter_weighted_rows(&ids32, weights, grad, num_rows, features)
    })?
    .py()?;
    Ok(to_2d(py, out, features))
}

/// Borrow `obj` (already checked by [`array`]) for writing.
fn writable<'py, T: numpy::Element>(
    obj: &Bound<'py, PyAny>,
    name: &str,
) -> PyResult<numpy::PyReadwriteArrayDyn<'py, T>> {
    obj.cast::<numpy::PyArrayDyn<T>>()?
        .try_readwrite()
        .map_err(|e| PyValueError::new_err(format!("{name}: cannot borrow for writing ({e})")))
}

/// One lazy-Adam update, in place, of `rows` (U,) int64 of `values` (N, W) float32 with `grads` (U, W):
/// moments `exp_avg`, `exp_avg_sq` (N, W) float32 and per-row step counts `steps` (N,) int64 (incremented
/// first when `advance`).
#[pyfunction]
#[allow(clippy::too_many_arguments)]
#[pyo3(signature = (values, exp_avg, exp_avg_sq, steps, rows, grads, lr, beta1, beta2, eps, advance))]
pub fn row_adam_step<'py>(
    py: Python<'py>,
    values: &Bound<'py, PyAny>,
    exp_avg: &Bound<'py, PyAny>,
    exp_avg_sq: &Bound<'py, PyAny>,
    steps: &Bound<'py, PyAny>,
    rows: &Bound<'py, PyAny>,
    grads: &Bound<'py, PyAny>,
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    advance: bool,
) -> PyResult<()> {
    let shape = array::<f32>(values, "values", &[Dim::Any("N"), Dim::Any("W")])?
        .shape()
        .to_vec();
    let (rows_total, width) = (shape[0], shape[1]);
    let table_shape = [Dim::Fixed(rows_total), Dim::Fixed(width)];
    drop(array::<f32>(exp_avg, "exp_avg", &table_shape)?);
    drop(array::<f32>(exp_avg_sq, "exp_avg_sq", &table_shape)?);
    drop(array::<i64>(steps, "steps", &[Dim::Fixed(rows_total)])?);
    let rows_array = array::<i64>(rows, "rows", &[Dim::Any("U")])?;
    let touched = rows_array.shape()[0];
    let grads_array = array::<f32>(grads, "grads", &[Dim::Fixed(touched), Dim::Fixed(width)])?;
    let mut values_borrow = writable::<f32>(values, "values")?;
    let mut exp_avg_borrow = writable::<f32>(exp_avg, "exp_avg")?;
    let mut exp_avg_sq_borrow = writable::<f32>(exp_avg_sq, "exp_avg_sq")?;
    let mut steps_borrow = writable::<i64>(steps, "steps")?;
    let contiguous = "expected a C-contiguous array";
    let values = values_borrow
        .as_slice_mut()
        .map_err(|_| PyValueError::new_err(format!("values: {contiguous}")))?;
    let exp_avg = exp_avg_borrow
        .as_slice_mut()
        .map_err(|_| PyValueError::new_err(format!("exp_avg: {contiguous}")))?;
    let exp_avg_sq = exp_avg_sq_borrow
        .as_slice_mut()
        .map_err(|_| PyValueError::new_err(format!("exp_avg_sq: {contiguous}")))?;
    let steps = steps_borrow
        .as_slice_mut()
        .map_err(|_| PyValueError::new_err(format!("steps: {contiguous}")))?;
    let rows = slice(&rows_array, "rows")?;
    let grads = slice(&grads_array, "grads")?;
    let params = AdamParams { lr, beta1, beta2, eps };
    threads::run(py, || {
        let table = RowAdamTable {
            values,
            exp_avg,
            exp_avg_sq,
            width,
        };
        o2v_core::row_adam::row_adam_step(table, steps, rows, grads, params, advance)
    })?
    .py()
}
