//! Integer arguments checked in the method body, so that every error names the argument: a negative value for an
//! unsigned parameter is a `ValueError` ("n_stratified: expected 0 <= n_stratified <= 65536, got -1"), not PyO3's
//! `OverflowError` ("can't convert negative int to unsigned"), and a non-integer is a `TypeError` naming it.

use pyo3::exceptions::{PyOverflowError, PyTypeError, PyValueError};
use pyo3::prelude::*;

/// A Python integer argument (anything with `__index__`, e.g. numpy integers), or what was passed instead.
/// Extraction never fails; [`IntArg::within`] checks it with the argument's name.
#[derive(Clone, Debug)]
pub struct IntArg(Result<i128, String>);

impl IntArg {
    /// A default value.
    pub const fn of(value: i128) -> Self {
        IntArg(Ok(value))
    }

    /// The value, checked to lie in `min..=max` (bounds that fit `T`); errors name `name`.
    pub fn within<T: TryFrom<i128>>(&self, name: &str, min: i128, max: i128) -> PyResult<T> {
        let value = match &self.0 {
            Ok(v) => *v,
            Err(got) if got == "int" => {
                return Err(PyValueError::new_err(format!(
                    "{name}: expected {min} <= {name} <= {max}, got an integer out of that range"
                )));
            }
            Err(got) => {
                return Err(PyTypeError::new_err(format!("{name}: expected an integer, got {got}")));
            }
        };
        if !(min..=max).contains(&value) {
            return Err(PyValueError::new_err(format!(
                "{name}: expected {min} <= {name} <= {max}, got {value}"
            )));
        }
        T::try_from(value).map_err(|_| PyValueError::new_err(format!("{name}: {value} does not fit")))
    }

    /// [`IntArg::within`] for a frame index: `0..=u32::MAX`.
    pub fn frame_index(&self) -> PyResult<u32> {
        self.within("frame_index", 0, u32::MAX as i128)
    }
}

impl<'a, 'py> FromPyObject<'a, 'py> for IntArg {
    type Error = PyErr;

    fn extract(obj: Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        match obj.extract::<i128>() {
            Ok(v) => Ok(IntArg(Ok(v))),
            Err(e) if e.is_instance_of::<PyOverflowError>(obj.py()) => Ok(IntArg(Err("int".into()))),
            Err(_) => Ok(IntArg(Err(obj.get_type().name()?.to_string()))),
        }
    }
}

/// An optional budget: `None` or 0 mean unbounded.
pub fn budget(value: &Option<IntArg>, name: &str) -> PyResult<Option<usize>> {
    match value {
        None => Ok(None),
        Some(v) => {
            let n: usize = v.within(name, 0, i64::MAX as i128)?;
            Ok((n > 0).then_some(n))
        }
    }
}
