"""The outlier-rejection stress protocol (paper section 5.2, after the authors' published test):
a fixed set of true matches between points that correspond under the ground truth, plus outliers
drawn uniformly inside each cloud's bounding box, at a chosen inlier ratio. Also the metrics the
paper reports (OP, OR, IP, IR) and pose errors. Used by the tests, the benchmarks and the demo."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rmbp_rs._core import InvalidInputError
from rmbp_rs._engine import putative_matches

__all__ = [
    "StressMatches",
    "MatchQuality",
    "stress_matches",
    "match_quality",
    "transform_points",
    "pose_errors",
]


@dataclass(frozen=True)
class StressMatches:
    """Matches `points_source[i] <-> points_target[i]`; `is_inlier[i]` is the truth."""

    points_source: NDArray[np.float64]
    points_target: NDArray[np.float64]
    is_inlier: NDArray[np.bool_]


@dataclass(frozen=True)
class MatchQuality:
    """Outlier precision/recall (OP, OR) and inlier precision/recall (IP, IR), paper section 5.2."""

    outlier_precision: float
    outlier_recall: float
    inlier_precision: float
    inlier_recall: float
    num_kept: int
    num_kept_inliers: int


def transform_points(T: NDArray[np.float64], points: NDArray[np.float64]) -> NDArray[np.float64]:
    """Applies a 4x4 rigid transform to (N, 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def pose_errors(T_estimate: NDArray[np.float64], T_truth: NDArray[np.float64]) -> tuple[float, float]:
    """(rotation error in degrees, translation error in the points' unit) of an estimate."""
    delta = np.linalg.inv(T_truth) @ T_estimate
    cos_angle = np.clip((np.trace(delta[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos_angle))), float(np.linalg.norm(T_estimate[:3, 3] - T_truth[:3, 3]))


def stress_matches(
    cloud_source: NDArray[np.float64],
    cloud_target: NDArray[np.float64],
    T_target_source: NDArray[np.float64],
    *,
    inlier_ratio: float,
    num_inliers: int = 150,
    max_pair_distance: float = 0.02,
    seed: int = 0,
) -> StressMatches:
    """Draws `num_inliers` true matches and enough uniform outliers for `inlier_ratio`.

    True matches pair a source point with its nearest target point under the ground truth
    `T_target_source` when that neighbour is within `max_pair_distance`. Outliers pair a point
    drawn uniformly in the source cloud's bounding box with one drawn uniformly in the target's.
    """
    if not 0 < inlier_ratio <= 1:
        raise InvalidInputError(f"inlier_ratio: expected a number in (0, 1], got {inlier_ratio!r}")
    rng = np.random.default_rng(seed)
    source = np.asarray(cloud_source, dtype=np.float64)
    target = np.asarray(cloud_target, dtype=np.float64)
    # Exact nearest neighbours of the aligned source points, by the engine's own matcher (3-D
    # points are descriptors of dimension 3 here).
    nearest = putative_matches(transform_points(T_target_source, source), target, mutual=False)
    close = nearest.distances <= max_pair_distance**2
    candidates = nearest.pairs[close]
    if len(candidates) < num_inliers:
        raise InvalidInputError(
            f"cloud_source: only {len(candidates)} points have a partner within {max_pair_distance}, "
            f"need num_inliers = {num_inliers}"
        )
    chosen = candidates[rng.choice(len(candidates), size=num_inliers, replace=False)]
    num_outliers = int(round(num_inliers / inlier_ratio)) - num_inliers
    low_s, high_s = source.min(axis=0), source.max(axis=0)
    low_t, high_t = target.min(axis=0), target.max(axis=0)
    outlier_source = rng.uniform(low_s, high_s, size=(num_outliers, 3))
    outlier_target = rng.uniform(low_t, high_t, size=(num_outliers, 3))
    points_source = np.concatenate([source[chosen[:, 0]], outlier_source])
    points_target = np.concatenate([target[chosen[:, 1]], outlier_target])
    is_inlier = np.concatenate([np.ones(num_inliers, bool), np.zeros(num_outliers, bool)])
    order = rng.permutation(len(is_inlier))
    return StressMatches(points_source[order], points_target[order], is_inlier[order])


def match_quality(kept: NDArray[np.bool_], is_inlier: NDArray[np.bool_]) -> MatchQuality:
    """OP = true rejections / rejections, OR = true rejections / outliers,
    IP = kept inliers / kept, IR = kept inliers / inliers (1.0 where the denominator is 0)."""
    kept = np.asarray(kept, dtype=bool)
    is_inlier = np.asarray(is_inlier, dtype=bool)
    rejected = ~kept
    true_rejections = int(np.count_nonzero(rejected & ~is_inlier))
    kept_inliers = int(np.count_nonzero(kept & is_inlier))

    def ratio(a: int, b: int) -> float:
        return a / b if b else 1.0

    return MatchQuality(
        outlier_precision=ratio(true_rejections, int(np.count_nonzero(rejected))),
        outlier_recall=ratio(true_rejections, int(np.count_nonzero(~is_inlier))),
        inlier_precision=ratio(kept_inliers, int(np.count_nonzero(kept))),
        inlier_recall=ratio(kept_inliers, int(np.count_nonzero(is_inlier))),
        num_kept=int(np.count_nonzero(kept)),
        num_kept_inliers=kept_inliers,
    )
