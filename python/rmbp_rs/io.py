"""The authors' match-file format (zlthinker/RMBP), read and written exactly.

A match file holds a first line N, then N lines `x1 y1 z1 x2 y2 z2 value`: a source point, its
matched target point, and a per-match value (the prior on input; the authors' program writes the
belief there on output). Any whitespace separates fields.
"""

from __future__ import annotations

import os
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from rmbp_rs._core import InvalidInputError

__all__ = ["MatchFile", "publish_mode", "read_match_file", "read_text", "write_match_file", "write_atomically"]


def read_text(path: str | os.PathLike[str], what: str) -> str:
    """The UTF-8 text of `path`; a missing or unreadable file is an `InvalidInputError` naming
    `what` (the argument) and the path."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InvalidInputError(f"{what}: no such file {str(path)!r}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InvalidInputError(f"{what}: cannot read {str(path)!r} ({exc})") from None


def publish_mode(path: str | os.PathLike[str]) -> None:
    """Gives a file made by `tempfile.mkstemp` (always 0600) the permissions any newly created
    file gets, 0666 less the process umask, before it is renamed into place."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


@dataclass(frozen=True)
class MatchFile:
    """The content of a match file."""

    points_source: NDArray[np.float64]
    points_target: NDArray[np.float64]
    values: NDArray[np.float64]


def read_match_file(path: str | os.PathLike[str]) -> MatchFile:
    """Reads a match file; the header's N must equal the number of match lines."""
    path = Path(path)
    text = read_text(path, "match_file")
    lines = [line for line in text.splitlines() if line.strip()]
    if not lines:
        raise InvalidInputError(f"match_file: {str(path)!r} is empty, expected a first line N")
    header = lines[0].split()
    if len(header) != 1 or not header[0].isdigit():
        raise InvalidInputError(f"match_file: first line of {str(path)!r} must be the match count N, got {lines[0]!r}")
    count = int(header[0])
    body = lines[1:]
    if len(body) != count:
        raise InvalidInputError(
            f"match_file: header of {str(path)!r} says N = {count} but {len(body)} match lines follow"
        )
    # Every line must hold exactly 7 fields (counted per line, cheap); the numbers are then parsed
    # in one C pass (`np.fromstring` with a separator), most of a large file's time otherwise.
    counts = [len(line.split()) for line in body]
    if any(c != 7 for c in counts):
        number = next(i for i, c in enumerate(counts) if c != 7)
        raise InvalidInputError(
            f"match_file: line {number + 2} of {str(path)!r} has {counts[number]} fields, expected 7 "
            f"(x1 y1 z1 x2 y2 z2 prior): {body[number]!r}"
        )
    with warnings.catch_warnings():
        # On a field that is not a number it stops early (a DeprecationWarning, or a ValueError
        # where warnings are errors); a short result sends us to the line-by-line message below.
        warnings.simplefilter("ignore", DeprecationWarning)
        try:
            values = np.fromstring("\n".join(body), dtype=np.float64, sep=" ")
        except ValueError:
            values = np.empty(0)
    if values.size != 7 * count:
        for number, line in enumerate(body, start=2):
            try:
                [float(field) for field in line.split()]
            except ValueError:
                raise InvalidInputError(f"match_file: line {number} of {str(path)!r} is not numeric: {line!r}") from None
        raise InvalidInputError(f"match_file: {str(path)!r} could not be read as numbers")
    rows = values.reshape(count, 7)
    bad = ~np.isfinite(rows)
    if bad.any():
        row = int(np.argmax(bad.any(axis=1)))
        raise InvalidInputError(f"match_file: line {row + 2} of {str(path)!r} holds a non-finite value: {body[row]!r}")
    return MatchFile(points_source=rows[:, 0:3].copy(), points_target=rows[:, 3:6].copy(), values=rows[:, 6].copy())


def write_atomically(path: str | os.PathLike[str], text: str, *, protect: tuple[Path, ...] = ()) -> None:
    """Writes `text` to `path` through a temporary file and a rename, so a reader never sees half a
    file; refuses to replace any path in `protect` (the user's inputs)."""
    path = Path(path)
    target = path.resolve()
    for guarded in protect:
        if guarded.exists() and target.exists() and os.path.samefile(guarded, target):
            raise InvalidInputError(f"output: {str(path)!r} is an input file; refusing to overwrite it")
    directory = target.parent
    if not directory.is_dir():
        raise InvalidInputError(f"output: directory {str(directory)!r} does not exist")
    handle, temporary = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(handle, "w", encoding="utf-8") as stream:
            stream.write(text)
        publish_mode(temporary)
        os.replace(temporary, target)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def format_match_file(points_source: NDArray[np.float64], points_target: NDArray[np.float64], values: NDArray[np.float64]) -> str:
    """The match-file text; `repr`-exact floats so a round trip loses nothing."""
    lines = [str(len(values))]
    for p, q, value in zip(points_source.tolist(), points_target.tolist(), values.tolist()):
        lines.append(f"{p[0]!r} {p[1]!r} {p[2]!r}\t{q[0]!r} {q[1]!r} {q[2]!r}\t{value!r}")
    return "\n".join(lines) + "\n"


def write_match_file(
    path: str | os.PathLike[str],
    points_source: NDArray[np.float64],
    points_target: NDArray[np.float64],
    values: NDArray[np.float64],
    *,
    protect: tuple[Path, ...] = (),
) -> None:
    """Writes a match file atomically (never replacing a path in `protect`)."""
    source = np.asarray(points_source, dtype=np.float64).reshape(-1, 3)
    target = np.asarray(points_target, dtype=np.float64).reshape(-1, 3)
    value = np.asarray(values, dtype=np.float64).reshape(-1)
    if not (len(source) == len(target) == len(value)):
        raise InvalidInputError(
            f"values: expected {len(source)} rows like points_source, got points_target {target.shape}, values {value.shape}"
        )
    write_atomically(path, format_match_file(source, target, value), protect=protect)
