"""File formats of the registration pipeline: the 3DMatch ground-truth log and the match file
with beliefs (the authors' match files themselves are read and written by `rmbp_rs.io`)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from rmbp_rs._core import InvalidInputError
from rmbp_rs.sequence import check_rigid

__all__ = ["format_belief_match_file", "read_3dmatch_log"]


def read_3dmatch_log(path: str | os.PathLike[str]) -> dict[tuple[int, int], NDArray[np.float64]]:
    """Reads a 3DMatch `.log` file: per entry a header `i j n`, then the 4 rows of the 4x4
    transform that maps fragment j into fragment i's frame. Returns `{(i, j): T}`."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InvalidInputError(f"log: no such file {str(path)!r}") from None
    lines = [line.split() for line in text.splitlines() if line.strip()]
    if len(lines) % 5 != 0:
        raise InvalidInputError(f"log: {str(path)!r} has {len(lines)} non-empty lines, expected a multiple of 5")
    entries: dict[tuple[int, int], NDArray[np.float64]] = {}
    for start in range(0, len(lines), 5):
        header = lines[start]
        try:
            i, j = int(header[0]), int(header[1])
            T = np.array([[float(v) for v in lines[start + r]] for r in range(1, 5)], dtype=np.float64)
        except (ValueError, IndexError):
            raise InvalidInputError(f"log: entry at line {start + 1} of {str(path)!r} is malformed: {' '.join(header)!r}") from None
        if T.shape != (4, 4):
            raise InvalidInputError(f"log: entry {i} {j} of {str(path)!r} is not a 4x4 matrix")
        # A ground truth that is no rigid motion (scaled, a reflection, NaN) would score every
        # method against an impossible pose; it is refused here, naming the entry.
        check_rigid(f"log: entry {i} {j} of {str(path)!r}", T)
        entries[(i, j)] = T
    return entries


def format_belief_match_file(
    points_source: NDArray[np.float64],
    points_target: NDArray[np.float64],
    prior: NDArray[np.float64],
    belief: NDArray[np.float64],
) -> str:
    """The authors' match-file layout with the belief as an 8th column: a first line N, then
    `x1 y1 z1 x2 y2 z2 prior belief` per match (`repr`-exact floats)."""
    lines = [str(len(prior))]
    for p, q, a, b in zip(points_source.tolist(), points_target.tolist(), prior.tolist(), belief.tolist()):
        lines.append(f"{p[0]!r} {p[1]!r} {p[2]!r}\t{q[0]!r} {q[1]!r} {q[2]!r}\t{a!r}\t{b!r}")
    return "\n".join(lines) + "\n"
