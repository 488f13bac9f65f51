"""The engine facade: putative matching, RMBP and RANSAC on NumPy arrays.

Each function validates and normalises its input here (dtype, shape, contiguity), then calls the
Rust core (`rmbp_rs._core`) with the GIL released, and wraps the result in a frozen dataclass.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rmbp_rs import _core
from rmbp_rs._core import InvalidInputError
from rmbp_rs._validate import as_float_matrix, as_float_vector, positive_number
from rmbp_rs.config import RansacConfig, RMBPConfig

__all__ = [
    "PutativeMatches",
    "RMBPResult",
    "RansacResult",
    "putative_matches",
    "rmbp",
    "ransac",
]

# The descriptor kernel's limit; larger descriptors are not what any 3-D descriptor produces.
MAX_DESCRIPTOR_DIM = 1024


@dataclass(frozen=True)
class PutativeMatches:
    """Nearest-neighbour matches of two descriptor sets.

    Attributes:
        pairs: (M, 2) int64, `[source index, target index]`, sorted by source index.
        distances: (M,) float32, squared L2 distance of each pair's raw descriptors.
    """

    pairs: NDArray[np.int64] = field(repr=False)
    distances: NDArray[np.float32] = field(repr=False)

    def __len__(self) -> int:
        return int(self.pairs.shape[0])

    def __repr__(self) -> str:
        return f"PutativeMatches(num_matches={len(self)})"


@dataclass(frozen=True)
class RMBPResult:
    """What RMBP decided about each match.

    Attributes:
        belief: (M,) float64, inlier marginal of each match.
        inliers: (M,) bool, the kept matches (`belief >= belief_threshold`; with a consensus
            step, `RMBPConfig.consensus_distance` or `similarity_consensus`, the set that step
            found instead).
        iterations: message-passing sweeps of the last round.
        converged: whether the last round met the tolerance before `max_iterations`.
        num_compatible: compatible edges of the first graph.
        num_incompatible: incompatible edges of the first graph.
        lambda_: the λ used in the last round.
        similarity: (4, 4) float64 `T_target_source` of the similarity the scale-free consensus
            step found (`RMBPConfig.similarity_consensus`, as in `RMBPConfig.scale_free()`), with
            `scale x rotation` in its upper-left block (`scale` gives the scale); `None` when that
            step did not run or gave up.
    """

    belief: NDArray[np.float64] = field(repr=False)
    inliers: NDArray[np.bool_] = field(repr=False)
    iterations: int
    converged: bool
    num_compatible: int
    num_incompatible: int
    lambda_: float
    similarity: NDArray[np.float64] | None = field(default=None, repr=False)

    @property
    def scale(self) -> float | None:
        """The similarity's scale (target unit per source unit), or `None` without one."""
        if self.similarity is None:
            return None
        return float(np.cbrt(np.linalg.det(self.similarity[:3, :3])))

    @property
    def num_inliers(self) -> int:
        """Number of kept matches."""
        return int(np.count_nonzero(self.inliers))


@dataclass(frozen=True)
class RansacResult:
    """A rigid transform estimated from correspondences.

    Attributes:
        T_target_source: (4, 4) float64, maps source points into the target frame.
        inliers: (M,) bool, correspondences within `max_correspondence_distance` under it.
        iterations: hypotheses drawn.
        fitness: inliers / correspondences.
        inlier_rmse: RMS residual of the inliers, in the points' unit.
        converged: `False` when no hypothesis found 3 or more inliers; `T_target_source` is then
            the identity and must not be used.
        hypotheses: (H, 4, 4) float64, the best distinct hypotheses, refitted, best first
            (`hypotheses[0]` is `T_target_source`); H <= `RansacConfig.num_hypotheses`, 0 on
            failure.
        hypothesis_inliers: (H,) int64, the inlier count of each hypothesis.
    """

    T_target_source: NDArray[np.float64] = field(repr=False)
    inliers: NDArray[np.bool_] = field(repr=False)
    iterations: int
    fitness: float
    inlier_rmse: float
    hypotheses: NDArray[np.float64] = field(repr=False, default_factory=lambda: np.zeros((0, 4, 4)))
    hypothesis_inliers: NDArray[np.int64] = field(repr=False, default_factory=lambda: np.zeros(0, dtype=np.int64))

    @property
    def num_inliers(self) -> int:
        """Number of inlier correspondences."""
        return int(np.count_nonzero(self.inliers))

    @property
    def converged(self) -> bool:
        """Whether a transform supported by at least 3 inliers was found."""
        return self.num_inliers >= 3


def putative_matches(
    desc_source: ArrayLike,
    desc_target: ArrayLike,
    *,
    mutual: bool = True,
    ratio: float | None = None,
) -> PutativeMatches:
    """Nearest-neighbour matches of descriptors under squared L2 distance.

    For every source descriptor the nearest and second-nearest target descriptor are found
    exactly (ties go to the lower index). `mutual` keeps (i, j) only when i is also the nearest
    source descriptor of j; `ratio` applies Lowe's test on Euclidean distances (keep when
    d1 < ratio * d2). float64 input is converted to float32.
    """
    source = as_float_matrix("desc_source", desc_source, dtype=np.float32)
    target = as_float_matrix("desc_target", desc_target, dtype=np.float32)
    if source.shape[1] != target.shape[1]:
        raise InvalidInputError(
            f"desc_target: expected dimension {source.shape[1]} like desc_source, got shape {target.shape}"
        )
    if source.shape[1] > MAX_DESCRIPTOR_DIM:
        raise InvalidInputError(
            f"desc_source: expected at most {MAX_DESCRIPTOR_DIM} dimensions, got shape {source.shape}"
        )
    if not isinstance(mutual, (bool, np.bool_)):
        raise InvalidInputError(f"mutual: expected a bool, got {mutual!r}")
    if ratio is not None:
        ratio = positive_number("ratio", ratio)
        if ratio > 1.0:
            raise InvalidInputError(f"ratio: expected a number in (0, 1], got {ratio!r}")
    pairs, distances = _core.putative_matches(source, target, mutual=bool(mutual), ratio=ratio)
    return PutativeMatches(pairs=pairs, distances=distances)


def _correspondences(points_source: ArrayLike, points_target: ArrayLike, min_rows: int) -> tuple[Any, Any]:
    source = as_float_matrix("points_source", points_source, dtype=np.float64, columns=3, min_rows=min_rows)
    target = as_float_matrix("points_target", points_target, dtype=np.float64, columns=3, min_rows=min_rows)
    if source.shape[0] != target.shape[0]:
        raise InvalidInputError(
            f"points_target: expected {source.shape[0]} rows like points_source, got shape {target.shape}"
        )
    return source, target


def rmbp(
    points_source: ArrayLike,
    points_target: ArrayLike,
    prior: ArrayLike | None = None,
    *,
    config: RMBPConfig = RMBPConfig(),
) -> RMBPResult:
    """Rejects wrong matches by loopy belief propagation (Zhou et al. 2018, section 4).

    Row i of `points_source` (M, 3) is matched to row i of `points_target` (M, 3). `prior` (M,)
    is each match's own inlier likelihood in [0, 1] (e.g. from descriptor similarity); uniform
    0.5 when `None`. Returns the belief of every match and the kept ones.
    """
    if not isinstance(config, RMBPConfig):
        raise InvalidInputError(f"config: expected an RMBPConfig, got {type(config).__name__}")
    source, target = _correspondences(points_source, points_target, min_rows=2)
    count = source.shape[0]
    if config.k is not None and config.k >= count:
        raise InvalidInputError(f"RMBPConfig.k: expected k < number of matches {count}, got {config.k}")
    if config.l is not None and config.l >= count:
        raise InvalidInputError(f"RMBPConfig.l: expected l < number of matches {count}, got {config.l}")
    prior_array = None if prior is None else as_float_vector("prior", prior, length=count, low=0.0, high=1.0)
    *outcome, similarity = _core.rmbp(source, target, prior_array, config._engine_options())
    return RMBPResult(*outcome, similarity=None if similarity is None else np.array(similarity, dtype=np.float64))


def ransac(
    points_source: ArrayLike,
    points_target: ArrayLike,
    *,
    max_correspondence_distance: float,
    sampling_weights: ArrayLike | None = None,
    config: RansacConfig = RansacConfig(),
) -> RansacResult:
    """Estimates `T_target_source` from correspondences by 3-point RANSAC and a Kabsch refit.

    Row i of `points_source` (M, 3) corresponds to row i of `points_target` (M, 3). A
    correspondence is an inlier when its residual under the transform is below
    `max_correspondence_distance` (same unit as the points). `sampling_weights` (M,), e.g. RMBP
    beliefs, draws samples in proportion to them.
    """
    if not isinstance(config, RansacConfig):
        raise InvalidInputError(f"config: expected a RansacConfig, got {type(config).__name__}")
    source, target = _correspondences(points_source, points_target, min_rows=3)
    distance = positive_number("max_correspondence_distance", max_correspondence_distance)
    weights = None
    if sampling_weights is not None:
        weights = as_float_vector("sampling_weights", sampling_weights, length=source.shape[0], low=0.0, high=np.inf)
        positive = int(np.count_nonzero(weights > 0))
        if positive < 3:
            raise InvalidInputError(f"sampling_weights: expected at least 3 positive weights (a sample has 3), got {positive}")
    T_target_source, inliers, iterations, fitness, inlier_rmse, hypotheses, hypothesis_inliers = _core.ransac(
        source,
        target,
        max_correspondence_distance=distance,
        sampling_weights=weights,
        max_iterations=config.max_iterations,
        confidence=config.confidence,
        seed=config.seed,
        refit=config.refit,
        edge_length_ratio=config.edge_length_ratio,
        num_hypotheses=config.num_hypotheses,
    )
    return RansacResult(
        T_target_source=T_target_source,
        inliers=inliers,
        iterations=iterations,
        fitness=fitness,
        inlier_rmse=inlier_rmse,
        hypotheses=hypotheses,
        hypothesis_inliers=hypothesis_inliers,
    )
