"""Configuration of every engine stage: frozen dataclasses, every default and unit in this file.

Defaults of `RMBPConfig` follow the authors' implementation (zlthinker/RMBP) where the paper is
silent; `None` means "derived from the number of matches N" as documented per field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rmbp_rs._core import InvalidInputError

__all__ = ["RMBPConfig", "RansacConfig"]


def _check_int(owner: str, name: str, value: object, minimum: int, *, optional: bool = False) -> None:
    if value is None and optional:
        return
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvalidInputError(f"{owner}.{name}: expected an int, got {value!r}")
    if value < minimum:
        raise InvalidInputError(f"{owner}.{name}: expected an int >= {minimum}, got {value!r}")


def _check_float(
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


def _check_bool(owner: str, name: str, value: object) -> None:
    if not isinstance(value, bool):
        raise InvalidInputError(f"{owner}.{name}: expected a bool, got {value!r}")


@dataclass(frozen=True)
class RMBPConfig:
    """Robust matching by belief propagation (Zhou et al. 2018, section 4).

    Attributes:
        k: neighbourhood size by rank for compatible edges (rank < k). `None`: min(5, 1% of N),
            at least 1. Must be < N when given.
        l: rank beyond which two points count as far apart (min rank > l) for incompatible
            edges. `None`: clamp(2% of N, 100, 500), below N.
        max_compatible: cap on compatible edges per match.
        max_incompatible: cap on incompatible edges per match.
        lambda_: the compatibility bias λ > 1 of F+ and F-. `None`: from Simon's condition,
            exp(2 / largest degree), which guarantees convergence.
        max_iterations: most message-passing sweeps per round.
        tolerance: a round has converged when no belief moves by more than this in a sweep.
        belief_threshold: a match is kept when its inlier belief is >= this.
        mutual_neighbors: `True`: the paper's mutual k-NN (max of both ranks < k);
            `False`: the authors' code (j among i's k nearest in both clouds).
        cascade: re-run the filter on the upper half of the beliefs, round after round, until at
            most `cascade_min_matches` remain; the last round decides. `False`: one round, as in
            the paper.
        cascade_min_matches: where the cascade stops halving.
    """

    k: int | None = None
    l: int | None = None  # noqa: E741 (the paper's name)
    max_compatible: int = 10
    max_incompatible: int = 50
    lambda_: float | None = None
    max_iterations: int = 100
    tolerance: float = 1e-3
    belief_threshold: float = 0.5
    mutual_neighbors: bool = False
    cascade: bool = True
    cascade_min_matches: int = 300

    def __post_init__(self) -> None:
        owner = "RMBPConfig"
        _check_int(owner, "k", self.k, 1, optional=True)
        _check_int(owner, "l", self.l, 1, optional=True)
        _check_int(owner, "max_compatible", self.max_compatible, 0)
        _check_int(owner, "max_incompatible", self.max_incompatible, 0)
        _check_float(owner, "lambda_", self.lambda_, low=1.0, low_open=True, optional=True)
        _check_int(owner, "max_iterations", self.max_iterations, 1)
        _check_float(owner, "tolerance", self.tolerance, low=0.0, low_open=True)
        _check_float(owner, "belief_threshold", self.belief_threshold, low=0.0, high=1.0)
        _check_bool(owner, "mutual_neighbors", self.mutual_neighbors)
        _check_bool(owner, "cascade", self.cascade)
        _check_int(owner, "cascade_min_matches", self.cascade_min_matches, 2)
        if self.k is not None and self.l is not None and self.l < self.k:
            raise InvalidInputError(f"RMBPConfig.l: expected l >= k = {self.k}, got {self.l!r}")


@dataclass(frozen=True)
class RansacConfig:
    """RANSAC for a rigid transform from 3-point samples (Open3D's `RANSACConvergenceCriteria`).

    Attributes:
        max_iterations: most 3-point hypotheses drawn.
        confidence: stop early once the chance of having missed an all-inlier sample is below
            1 - confidence, given the best inlier ratio so far. 1.0 never stops early.
        seed: seed of the sampler; the same seed gives the same result for any thread count.
        refit: refit the best hypothesis by least squares on all its inliers, until the inlier
            set stops changing.
        edge_length_ratio: Open3D's edge-length pre-check: a sample is discarded unless, for each
            of its three edges, the shorter of the source and target lengths is at least this
            fraction of the longer. `None` turns it off.
    """

    max_iterations: int = 100_000
    confidence: float = 0.999
    seed: int = 0
    refit: bool = True
    edge_length_ratio: float | None = 0.9

    def __post_init__(self) -> None:
        owner = "RansacConfig"
        _check_int(owner, "max_iterations", self.max_iterations, 1)
        _check_float(owner, "confidence", self.confidence, low=0.0, high=1.0, low_open=True)
        _check_int(owner, "seed", self.seed, 0)
        if self.seed >= 2**64:
            raise InvalidInputError(f"RansacConfig.seed: expected an int below 2**64, got {self.seed!r}")
        _check_bool(owner, "refit", self.refit)
        _check_float(owner, "edge_length_ratio", self.edge_length_ratio, low=0.0, high=1.0, low_open=True, optional=True)
