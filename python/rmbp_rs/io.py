"""The authors' match-file format (zlthinker/RMBP), read and written exactly.

A match file holds a first line N, then N lines `x1 y1 z1 x2 y2 z2 value`: a source point, its
matched target point, and a per-match value (the prior on input; the authors' program writes the
belief there on output). `rmbp register --matches` writes an 8th field, the belief beside the prior;
such files are read too, when every line has the 8 fields. ASCII whitespace separates fields, as in
the authors' C++ reader.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from rmbp_rs import _core
from rmbp_rs._core import InvalidInputError
from rmbp_rs._files import publish_mode, read_text, write_atomically
from rmbp_rs._validate import as_float_matrix, as_float_vector

__all__ = ["MatchFile", "format_match_file", "publish_mode", "read_match_file", "read_text", "write_match_file", "write_atomically"]


@dataclass(frozen=True)
class MatchFile:
    """The content of a match file.

    Attributes:
        points_source, points_target: (N, 3) matched points.
        values: (N,) the 7th column: the prior of an input file, the belief of a filter's output.
        belief: (N,) the 8th column of a file that has one on every line (`rmbp register
            --matches` writes `prior belief`), else None.
    """

    points_source: NDArray[np.float64]
    points_target: NDArray[np.float64]
    values: NDArray[np.float64]
    belief: NDArray[np.float64] | None = None


def read_match_file(path: str | os.PathLike[str]) -> MatchFile:
    """Reads a match file of 7 columns (`x1 y1 z1 x2 y2 z2 value`) or 8 (`... prior belief`, as
    `rmbp register --matches` writes); every line must have the first line's count, and the
    header's N must equal the number of match lines. Parsed by the engine
    (`rust/src/match_file.rs`), whose errors give the file's line number and the line."""
    path = Path(path)
    text = read_text(path, "match_file")
    points_source, points_target, values, belief = _core.parse_match_text(text, repr(str(path)))
    return MatchFile(points_source=points_source, points_target=points_target, values=values, belief=belief)


def format_match_file(points_source: NDArray[np.float64], points_target: NDArray[np.float64], values: NDArray[np.float64]) -> str:
    """The match-file text; every float as Python's `repr` writes it (but for the last digit of an
    exact tie between two equally short spellings), so a round trip loses nothing. Points (N, 3),
    values (N,), all finite, else `InvalidInputError`."""
    # Checked as `rmbp` checks its input: a file the reader would refuse is never written.
    source = as_float_matrix("points_source", points_source, dtype=np.float64, columns=3, min_rows=0)
    target = as_float_matrix("points_target", points_target, dtype=np.float64, columns=3, min_rows=0)
    if target.shape != source.shape:
        raise InvalidInputError(f"points_target: expected shape {source.shape} like points_source, got {target.shape}")
    value = np.asarray(values)
    if value.dtype.kind in "biu":
        value = value.astype(np.float64)  # a mask or 0/1 priors, written as the reader reads them back
    if value.size == len(source):
        value = value.reshape(-1)  # a column (N, 1) as well as a vector
    value = as_float_vector("values", value, length=len(source), low=-np.inf, high=np.inf)
    return _core.format_match_text(source, target, value)


def write_match_file(
    path: str | os.PathLike[str],
    points_source: NDArray[np.float64],
    points_target: NDArray[np.float64],
    values: NDArray[np.float64],
    *,
    protect: tuple[Path, ...] = (),
) -> None:
    """Writes a match file atomically (never replacing a path in `protect`). The values are
    priors or beliefs, so they must lie in [0, 1] (what `rmbp filter` takes as priors)."""
    text = format_match_file(points_source, points_target, values)
    as_float_vector("values", np.asarray(values, dtype=np.float64).reshape(-1), length=len(np.asarray(points_source)), low=0.0, high=1.0)
    write_atomically(path, text, protect=protect)
