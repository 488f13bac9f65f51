//! The engine's one error type. The binding layer maps every variant to a Python exception that
//! subclasses `ValueError`, so the message must name the argument and quote the bad value.

/// What went wrong, with the argument's name and the offending value or shape.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EngineError {
    /// An argument has the wrong shape (row count, column count, dimension).
    #[error("{name}: expected {expected}, got {actual}")]
    Shape {
        /// The argument's name as the user knows it (e.g. `points_source`).
        name: &'static str,
        /// What was expected, in words (e.g. `(M, 3)`).
        expected: String,
        /// What was given (e.g. `(10, 4)`).
        actual: String,
    },
    /// An argument holds NaN or infinity.
    #[error("{name}: non-finite value {value} at index {index}")]
    NonFinite {
        /// The argument's name.
        name: &'static str,
        /// Flat index of the first bad element.
        index: usize,
        /// The bad value itself.
        value: f64,
    },
    /// A value is outside the range it must lie in.
    #[error("{name}: {value} is out of range, expected {expected}")]
    OutOfRange {
        /// The argument's name.
        name: &'static str,
        /// The bad value, as the user gave it.
        value: String,
        /// The allowed range, in words (e.g. `a number in [0, 1]`).
        expected: String,
    },
}

impl EngineError {
    /// The name of the argument at fault.
    pub fn argument(&self) -> &'static str {
        match self {
            EngineError::Shape { name, .. }
            | EngineError::NonFinite { name, .. }
            | EngineError::OutOfRange { name, .. } => name,
        }
    }
}

/// Fails with [`EngineError::NonFinite`] at the first NaN or infinity in `values`.
pub fn check_finite(name: &'static str, values: impl IntoIterator<Item = f64>) -> Result<(), EngineError> {
    for (index, value) in values.into_iter().enumerate() {
        if !value.is_finite() {
            return Err(EngineError::NonFinite { name, index, value });
        }
    }
    Ok(())
}
