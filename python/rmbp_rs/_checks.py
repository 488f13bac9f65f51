"""Checks of one configuration value (an int, a number in an interval, a bool), each failure an
`InvalidInputError` naming `owner.name` and quoting the value. No NumPy and no dataclasses, so that
`rmbp filter` can check its options without them (their imports were most of its start-up). The
engine configs (`rmbp_rs.config`) use these; the pipeline's stage configs keep their own wording
in `rmbp_rs.pipeline._checks`."""

from __future__ import annotations

import math
import numbers

from rmbp_rs._core import InvalidInputError

__all__ = ["check_bool", "check_float", "check_int", "plain_numbers"]


# The engine reads counts as 64-bit integers; a larger one failed there with a TypeError or an
# OverflowError that named no field.
INT_MAX = 2**63 - 1


def check_int(owner: str, name: str, value: object, minimum: int, *, optional: bool = False, maximum: int = INT_MAX) -> None:
    if value is None and optional:
        return
    # NumPy's integers are `numbers.Integral` too (np.int64(5) is as good as 5); bools are not ints here.
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise InvalidInputError(f"{owner}.{name}: expected an int, got {value!r}")
    if int(value) < minimum:
        raise InvalidInputError(f"{owner}.{name}: expected an int >= {minimum}, got {value!r}")
    if int(value) > maximum:
        raise InvalidInputError(f"{owner}.{name}: expected an int <= {maximum}, got {value!r}")


def check_float(
    owner: str,
    name: str,
    value: object,
    *,
    low: float,
    high: float = math.inf,
    low_open: bool = False,
    high_open: bool = False,
    optional: bool = False,
) -> None:
    if value is None and optional:
        return
    # Any real number, NumPy's included (np.float32(0.5)); an int beyond float64's range is not finite.
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not _finite(value):
        raise InvalidInputError(f"{owner}.{name}: expected a finite number, got {value!r}")
    number = float(value)
    too_low = number <= low if low_open else number < low
    too_high = number >= high if high_open else number > high
    if too_low or too_high:
        interval = f"{'(' if low_open else '['}{low}, {high}{')' if high_open or high == math.inf else ']'}"
        raise InvalidInputError(f"{owner}.{name}: expected a number in {interval}, got {value!r}")


def _finite(value: numbers.Real) -> bool:
    try:
        return math.isfinite(value)
    except OverflowError:  # an int too large for a float
        return False


def plain_numbers(config: object) -> None:
    """Stores a frozen dataclass's NumPy numbers as Python's (np.int64(5) as 5), so that the
    config prints, compares and serialises to JSON as one given plain numbers would."""
    for name, value in vars(config).items():
        if isinstance(value, bool) or type(value) in (int, float):
            continue
        if isinstance(value, numbers.Integral):
            object.__setattr__(config, name, int(value))
        elif isinstance(value, numbers.Real):
            object.__setattr__(config, name, float(value))


def check_bool(owner: str, name: str, value: object) -> None:
    if not isinstance(value, bool):
        raise InvalidInputError(f"{owner}.{name}: expected a bool, got {value!r}")
