"""Input checks shared by the engine facade and the pipeline: each failure raises
`InvalidInputError` (a `ValueError`) naming the argument and quoting the bad shape or value."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from rmbp_rs._core import InvalidInputError

__all__ = ["as_float_matrix", "as_float_vector", "positive_number"]


def _as_array(name: str, value: Any) -> np.ndarray:
    if value is None:
        raise InvalidInputError(f"{name}: expected an array, got None")
    try:
        array = np.asarray(value)
    except Exception as exc:  # ragged lists and the like
        raise InvalidInputError(f"{name}: cannot be read as an array ({exc})") from exc
    # Integers, booleans and objects are refused rather than cast: an integer array of points is
    # almost always a mix-up (indices passed for coordinates), and casting would hide it.
    # float16 and long double are refused too: the engine computes in float64 (and float32 for
    # descriptors), so either would be converted without a word, one losing digits.
    if array.dtype.kind != "f" or array.dtype.itemsize not in (4, 8):
        raise InvalidInputError(f"{name}: expected a float32 or float64 array, got dtype {array.dtype}")
    return array


def _check_finite(name: str, array: np.ndarray) -> None:
    finite = np.isfinite(array)
    if not finite.all():
        index = np.unravel_index(int(np.argmin(finite)), array.shape)
        where = tuple(int(i) for i in index)
        raise InvalidInputError(f"{name}: non-finite value {array[where]!r} at index {where}")


def as_float_matrix(
    name: str,
    value: Any,
    *,
    dtype: type[np.floating[Any]],
    columns: int | None = None,
    min_rows: int = 1,
) -> NDArray[Any]:
    """`value` as a C-contiguous (rows, columns) array of `dtype`, finite, with enough rows."""
    array = _as_array(name, value)
    if array.ndim != 2 or (columns is not None and array.shape[1] != columns):
        expected = f"(N, {columns})" if columns is not None else "(N, D)"
        raise InvalidInputError(f"{name}: expected shape {expected}, got {array.shape}")
    if array.shape[0] < min_rows:
        raise InvalidInputError(f"{name}: expected at least {min_rows} rows, got shape {array.shape}")
    if array.shape[1] == 0:
        raise InvalidInputError(f"{name}: expected at least one column, got shape {array.shape}")
    _check_finite(name, array)
    return np.ascontiguousarray(array, dtype=dtype)


def as_float_vector(name: str, value: Any, *, length: int, low: float, high: float) -> NDArray[np.float64]:
    """`value` as a float64 vector of `length` values in [low, high]."""
    array = _as_array(name, value)
    if array.shape != (length,):
        raise InvalidInputError(f"{name}: expected shape ({length},), got {array.shape}")
    _check_finite(name, array)
    bad = (array < low) | (array > high)
    if bad.any():
        index = int(np.argmax(bad))
        raise InvalidInputError(f"{name}: value {array[index]!r} at index {index} is outside [{low}, {high}]")
    return np.ascontiguousarray(array, dtype=np.float64)


def positive_number(name: str, value: Any) -> float:
    """`value` as a finite float > 0."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InvalidInputError(f"{name}: expected a positive number, got {value!r}")
    try:
        number = float(value)
    except OverflowError:  # an int beyond float64's range
        raise InvalidInputError(f"{name}: expected a positive number below 1.8e308, got {value!r}") from None
    if not np.isfinite(number) or number <= 0:
        raise InvalidInputError(f"{name}: expected a positive number, got {value!r}")
    return number
