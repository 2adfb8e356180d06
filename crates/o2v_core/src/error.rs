//! The one error type of the core.

use thiserror::Error;

/// Everything that can go wrong in `o2v_core`. The Python binding maps each variant to an exception
/// (`InvalidArgument` -> `ValueError`, `NotFound` -> `KeyError`, `Format`/`Io` -> `O2vFormatError`/`OSError`).
///
/// ```
/// use o2v_core::O2vError;
/// let e = O2vError::NotFound { kind: "instance", id: 9, len: 3 };
/// assert_eq!(e.to_string(), "instance id 9 not found (the map holds 3)");
/// let e = o2v_core::VoxelMap::from_bytes(b"nope").unwrap_err();
/// assert!(matches!(e, O2vError::Format(_)));
/// ```
#[derive(Debug, Error)]
pub enum O2vError {
    /// An argument has the wrong shape, range or value; the message names the argument and what was expected.
    #[error("invalid argument `{name}`: {message}")]
    InvalidArgument {
        /// Name of the offending argument.
        name: &'static str,
        /// What was expected and what was given.
        message: String,
    },
    /// An id (voxel, leaf, corner, instance) that the map does not hold.
    #[error("{kind} id {id} not found (the map holds {len})")]
    NotFound {
        /// Which kind of id.
        kind: &'static str,
        /// The id asked for.
        id: i64,
        /// How many ids of that kind exist.
        len: usize,
    },
    /// A saved map that is truncated, corrupt, or of another format version.
    #[error("map file format error: {0}")]
    Format(String),
    /// An I/O error while saving or loading.
    #[error("i/o error: {0}")]
    Io(#[from] std::io::Error),
}

impl O2vError {
    /// Shorthand for [`O2vError::InvalidArgument`].
    ///
    /// ```
    /// let e = o2v_core::O2vError::invalid("depth", "expected finite values");
    /// assert!(e.to_string().contains("depth"));
    /// ```
    pub fn invalid(name: &'static str, message: impl Into<String>) -> Self {
        O2vError::InvalidArgument {
            name,
            message: message.into(),
        }
    }
}

/// Result alias used across the core.
///
/// ```
/// fn half(x: u32) -> o2v_core::Result<u32> {
///     if x % 2 == 1 {
///         return Err(o2v_core::O2vError::invalid("x", format!("expected an even number, got {x}")));
///     }
///     Ok(x / 2)
/// }
/// assert_eq!(half(4).unwrap(), 2);
/// assert!(half(3).is_err());
/// ```
pub type Result<T> = std::result::Result<T, O2vError>;
