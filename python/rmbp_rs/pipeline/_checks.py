"""Validation of the stage configs: each check raises `InvalidInputError` naming the config,
the field, what was expected and the value given."""

from __future__ import annotations

import math

from rmbp_rs._core import InvalidInputError


def _fail(owner: str, name: str, expected: str, value: object) -> InvalidInputError:
    return InvalidInputError(f"{owner}.{name}: expected {expected}, got {value!r}")


def _positive(owner: str, name: str, value: object, *, optional: bool = False) -> None:
    if value is None and optional:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise _fail(owner, name, "a finite number > 0" + (" or None" if optional else ""), value)


def _integer(owner: str, name: str, value: object, minimum: int, *, optional: bool = False) -> None:
    if value is None and optional:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise _fail(owner, name, f"an int >= {minimum}" + (" or None" if optional else ""), value)


def _choice(owner: str, name: str, value: object, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise _fail(owner, name, "one of " + ", ".join(repr(c) for c in choices), value)


def _boolean(owner: str, name: str, value: object, *, optional: bool = False) -> None:
    if value is None and optional:
        return
    if not isinstance(value, bool):
        raise _fail(owner, name, "a bool" + (" or None" if optional else ""), value)


def _instance(owner: str, name: str, value: object, kind: type) -> None:
    if not isinstance(value, kind):
        raise _fail(owner, name, f"a {kind.__name__}", value)
