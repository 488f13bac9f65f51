"""Checks of one configuration value (an int, a number in an interval, a bool), each failure an
`InvalidInputError` naming `owner.name` and quoting the value. No NumPy and no dataclasses, so that
`rmbp filter` can check its options without them (their imports were most of its start-up). The
engine configs (`rmbp_rs.config`) use these; the pipeline's stage configs keep their own wording
in `rmbp_rs.pipeline._checks`."""

from __future__ import annotations

import math

from rmbp_rs._core import InvalidInputError

__all__ = ["check_bool", "check_float", "check_int"]


def check_int(owner: str, name: str, value: object, minimum: int, *, optional: bool = False) -> None:
    if value is None and optional:
        return
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvalidInputError(f"{owner}.{name}: expected an int, got {value!r}")
    if value < minimum:
        raise InvalidInputError(f"{owner}.{name}: expected an int >= {minimum}, got {value!r}")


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
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InvalidInputError(f"{owner}.{name}: expected a finite number, got {value!r}")
    too_low = value <= low if low_open else value < low
    too_high = value >= high if high_open else value > high
    if too_low or too_high:
        interval = f"{'(' if low_open else '['}{low}, {high}{')' if high_open or high == math.inf else ']'}"
        raise InvalidInputError(f"{owner}.{name}: expected a number in {interval}, got {value!r}")


def check_bool(owner: str, name: str, value: object) -> None:
    if not isinstance(value, bool):
        raise InvalidInputError(f"{owner}.{name}: expected a bool, got {value!r}")
