//! Validation of numpy arguments (dtype, shape, contiguity, finiteness) and conversion of results to numpy.
//!
//! Errors name the argument and say what was expected: `TypeError` for a wrong type or dtype, `ValueError` for a
//! wrong shape, layout or value.
#![allow(dead_code)] // helpers shared by the per-concept binding files

use glam::Vec3;
use numpy::ndarray::{Array1, Array2, Array3};
use numpy::{
    Element, IntoPyArray, PyArray1, PyArray2, PyArray3, PyArrayDescrMethods, PyArrayDyn, PyArrayMethods,
    PyReadonlyArrayDyn, PyUntypedArray, PyUntypedArrayMethods, dtype,
};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;

/// One expected dimension: a fixed size or any size.
#[derive(Clone, Copy)]
pub enum Dim {
    /// Exactly this many.
    Fixed(usize),
    /// Any size (written as a letter in messages).
    Any(&'static str),
}

fn describe(shape: &[Dim]) -> String {
    let parts: Vec<String> = shape
        .iter()
        .map(|d| match d {
            Dim::Fixed(n) => n.to_string(),
            Dim::Any(s) => s.to_string(),
        })
        .collect();
    if parts.len() == 1 {
        format!("({},)", parts[0])
    } else {
        format!("({})", parts.join(", "))
    }
}

/// Borrow `obj` as a C-contiguous numpy array of element `T` with the given shape, without copying.
pub fn array<'py, T: Element>(
    obj: &Bound<'py, PyAny>,
    name: &str,
    shape: &[Dim],
) -> PyResult<PyReadonlyArrayDyn<'py, T>> {
    let py = obj.py();
    let want = dtype::<T>(py);
    let Ok(untyped) = obj.cast::<PyUntypedArray>() else {
        return Err(PyTypeError::new_err(format!(
            "{name}: expected a numpy array of dtype {} and shape {}, got {}",
            want,
            describe(shape),
            obj.get_type().name()?
        )));
    };
    let got_dtype = untyped.dtype();
    let got_shape = untyped.shape().to_vec();
    if !got_dtype.is_equiv_to(&want) {
        return Err(PyTypeError::new_err(format!(
            "{name}: expected dtype {want} of shape {}, got dtype {got_dtype} of shape {got_shape:?} \
             (convert with np.ascontiguousarray({name}, dtype=np.{want}))",
            describe(shape)
        )));
    }
    let shape_ok = got_shape.len() == shape.len()
        && got_shape.iter().zip(shape).all(|(g, d)| match d {
            Dim::Fixed(n) => g == n,
            Dim::Any(_) => true,
        });
    if !shape_ok {
        return Err(PyValueError::new_err(format!(
            "{name}: expected shape {}, got {got_shape:?}",
            describe(shape)
        )));
    }
    if !untyped.is_c_contiguous() {
        return Err(PyValueError::new_err(format!(
            "{name}: expected a C-contiguous array (use np.ascontiguousarray({name}))"
        )));
    }
    let typed = untyped.cast::<PyArrayDyn<T>>()?;
    Ok(typed.try_readonly()?)
}

/// The contiguous data of a checked array.
pub fn slice<'a, T: Element>(arr: &'a PyReadonlyArrayDyn<'_, T>, name: &str) -> PyResult<&'a [T]> {
    arr.as_slice()
        .map_err(|_| PyValueError::new_err(format!("{name}: expected a C-contiguous array")))
}

/// Reinterpret a flat `(N, 3)` float32 buffer as points.
pub fn as_points(data: &[f32]) -> &[Vec3] {
    assert!(data.len() % 3 == 0);
    // SAFETY: glam::Vec3 is #[repr(C)] { x, y, z: f32 } with the alignment of f32 and no padding.
    unsafe { std::slice::from_raw_parts(data.as_ptr() as *const Vec3, data.len() / 3) }
}

/// Error unless every value is finite.
pub fn require_finite(name: &str, data: &[f32]) -> PyResult<()> {
    if let Some(i) = data.iter().position(|v| !v.is_finite()) {
        return Err(PyValueError::new_err(format!(
            "{name}: expected finite values, found {} at flat index {i}",
            data[i]
        )));
    }
    Ok(())
}

/// A 1-D numpy array that takes ownership of `v` (no copy).
pub fn to_1d<T: Element>(py: Python<'_>, v: Vec<T>) -> Bound<'_, PyArray1<T>> {
    Array1::from_vec(v).into_pyarray(py)
}

/// A `(len / cols, cols)` numpy array that takes ownership of `v` (no copy).
pub fn to_2d<T: Element>(py: Python<'_>, v: Vec<T>, cols: usize) -> Bound<'_, PyArray2<T>> {
    let rows = v.len().checked_div(cols).unwrap_or(0);
    Array2::from_shape_vec((rows, cols), v)
        .expect("row-major buffer matches its shape")
        .into_pyarray(py)
}

/// A `(d0, d1, d2)` numpy array that takes ownership of `v` (no copy).
pub fn to_3d<T: Element>(py: Python<'_>, v: Vec<T>, d0: usize, d1: usize, d2: usize) -> Bound<'_, PyArray3<T>> {
    Array3::from_shape_vec((d0, d1, d2), v)
        .expect("row-major buffer matches its shape")
        .into_pyarray(py)
}

/// `(N, 3)` points as a flat `Vec<f32>`.
pub fn points_to_vec(points: &[Vec3]) -> Vec<f32> {
    points.iter().flat_map(|p| p.to_array()).collect()
}
