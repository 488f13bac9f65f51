//! The engine's one error type. The binding layer maps every variant to a Python exception that
//! subclasses `ValueError`, so the message must name the argument and quote the bad value.

use crate::Point3;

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
    /// The call was asked to stop ([`crate::cancel::request_stop`], Ctrl-C in Python).
    #[error("interrupted")]
    Interrupted,
}

impl EngineError {
    /// The name of the argument at fault.
    pub fn argument(&self) -> &'static str {
        match self {
            EngineError::Shape { name, .. }
            | EngineError::NonFinite { name, .. }
            | EngineError::OutOfRange { name, .. } => name,
            EngineError::Interrupted => "",
        }
    }
}

/// Largest coordinate magnitude the engine takes. Squared distances are f64: beyond about
/// 3.8e153 (three axes, differences up to twice a coordinate) they overflow to infinity, and a
/// filter on infinite distances keeps nothing without saying why (points at 1e160 kept 0 of 247
/// true matches that it keeps at 1). 1e150 leaves room for the sums.
pub const MAX_COORDINATE: f64 = 1e150;

/// Fails with [`EngineError::NonFinite`] at the first NaN or infinity among the points'
/// coordinates (flat index), and with [`EngineError::OutOfRange`] at the first of magnitude above
/// [`MAX_COORDINATE`].
pub fn check_coordinates(name: &'static str, points: &[Point3]) -> Result<(), EngineError> {
    for (index, &value) in points.iter().flatten().enumerate() {
        if !value.is_finite() {
            return Err(EngineError::NonFinite { name, index, value });
        }
        if value.abs() > MAX_COORDINATE {
            return Err(EngineError::OutOfRange {
                name,
                value: format!("{value:e} (flat index {index})"),
                expected: format!("coordinates of magnitude at most {MAX_COORDINATE:e}, where squared distances stay finite; rescale the points"),
            });
        }
    }
    Ok(())
}

/// Smallest largest-coordinate magnitude of a cloud the filter takes (a cloud of zeros aside).
/// Its ranks and tests compare squared distances: a cloud 1e-155 across has them near 1e-310,
/// below f64's normal range, where they lose their digits (beliefs moved by up to 0.33, and
/// scale-free mode kept 3 of the 50 matches it keeps at scale 1). RANSAC rescales itself instead.
pub const MIN_CLOUD_MAGNITUDE: f64 = 1e-150;

/// Fails with [`EngineError::OutOfRange`] when the largest coordinate magnitude of `points` is
/// above 0 but below [`MIN_CLOUD_MAGNITUDE`].
pub fn check_not_vanishing(name: &'static str, points: &[Point3]) -> Result<(), EngineError> {
    let largest = points.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
    if largest > 0.0 && largest < MIN_CLOUD_MAGNITUDE {
        return Err(EngineError::OutOfRange {
            name,
            value: format!("{largest:e} (its largest coordinate magnitude)"),
            expected: format!("a cloud whose largest coordinate magnitude is at least {MIN_CLOUD_MAGNITUDE:e}, where squared distances stay normal doubles; rescale the points"),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn coordinates_must_be_finite_and_not_huge() {
        assert!(check_coordinates("p", &[[0.0, -MAX_COORDINATE, MAX_COORDINATE]]).is_ok());
        let nan = check_coordinates("p", &[[0.0, 1.0, 2.0], [3.0, f64::NAN, 0.0]]).unwrap_err();
        assert!(matches!(nan, EngineError::NonFinite { name: "p", index: 4, .. }), "{nan}");
        let huge = check_coordinates("points_target", &[[1.0, 2.0, -1e160]]).unwrap_err();
        let text = huge.to_string();
        assert!(text.starts_with("points_target: -1e160 (flat index 2) is out of range"), "{text}");
    }

    #[test]
    fn clouds_must_not_vanish() {
        assert!(check_not_vanishing("p", &[[0.0, 0.0, 0.0]]).is_ok());
        assert!(check_not_vanishing("p", &[[0.0, 1e-150, 1e-300]]).is_ok());
        let tiny = check_not_vanishing("points_source", &[[1e-160, 0.0, -3e-155]]).unwrap_err();
        assert!(tiny.to_string().starts_with("points_source: 3e-155 (its largest coordinate magnitude) is out of range"), "{tiny}");
    }
}
