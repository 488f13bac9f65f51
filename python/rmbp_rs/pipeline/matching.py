"""Putative matches by nearest descriptor, and the filter that decides which go to the solver."""

from __future__ import annotations

from dataclasses import replace
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rmbp_rs._engine import PutativeMatches, putative_matches, rmbp
from rmbp_rs.pipeline.config import FilterConfig, MatchConfig
from rmbp_rs.pipeline.results import FilterResult

__all__ = ["descriptor_prior", "filter_matches", "match", "unite_matches"]


def match(
    desc_source: ArrayLike, desc_target: ArrayLike, config: MatchConfig = MatchConfig(), *, mutual: bool | None = None
) -> PutativeMatches:
    """Putative matches by nearest descriptor; `mutual` overrides `config.mutual` (default True)."""
    flag = mutual if mutual is not None else (config.mutual if config.mutual is not None else True)
    return putative_matches(desc_source, desc_target, mutual=flag, ratio=config.ratio)


def unite_matches(sets: Sequence[PutativeMatches]) -> PutativeMatches:
    """The union of several descriptors' putative matches (the paper's MVDesc + FPFH), sorted by
    source index then target index.

    One set is returned as it is. With several, a match's `distances` entry becomes its rank
    fraction within its own set (0 = that descriptor's closest match, 1 = its farthest; the best
    over the sets that found it), since raw distances of different descriptors share no scale;
    `descriptor_prior` ranks them again, so priors stay comparable.
    """
    if len(sets) == 1:
        return sets[0]
    if not sets:
        raise ValueError("sets: expected at least one PutativeMatches")
    pairs, scores = [], []
    for found in sets:
        if len(found) == 0:
            continue
        ranks = np.empty(len(found), dtype=np.float64)
        ranks[np.argsort(found.distances, kind="stable")] = np.arange(len(found))
        pairs.append(found.pairs)
        scores.append(ranks / max(len(found) - 1, 1))
    if not pairs:
        return sets[0]
    every = np.concatenate(pairs)
    score = np.concatenate(scores)
    # Best score first, so np.unique's first occurrence of each pair is its best.
    order = np.lexsort((score, every[:, 1], every[:, 0]))
    every, score = every[order], score[order]
    keep = np.ones(len(every), dtype=bool)
    keep[1:] = np.any(every[1:] != every[:-1], axis=1)
    return PutativeMatches(pairs=np.ascontiguousarray(every[keep]), distances=score[keep].astype(np.float32))


def descriptor_prior(distances: ArrayLike, *, low: float = 0.3, high: float = 0.7) -> NDArray[np.float64]:
    """A unary inlier likelihood per match from its descriptor distance: linear in the distance's
    rank, `high` for the closest match and `low` for the farthest.

    Ranks, not raw distances, so the prior means the same for any descriptor's scale (FPFH
    histograms vs unit-norm MVDesc); a mild range so it nudges the graph's verdict, not replaces it.
    """
    d = np.asarray(distances, dtype=np.float64).reshape(-1)
    if len(d) < 2:
        return np.full(len(d), 0.5 * (low + high))
    ranks = np.empty(len(d), dtype=np.float64)
    ranks[np.argsort(d, kind="stable")] = np.arange(len(d))
    return high - (high - low) * ranks / (len(d) - 1)


def filter_matches(
    keypoints_source: NDArray[np.float64],
    keypoints_target: NDArray[np.float64],
    matches: PutativeMatches,
    config: FilterConfig = FilterConfig(),
    *,
    voxel_size: float | None = None,
) -> FilterResult:
    """Decides which putative matches go to the solver (see `FilterConfig.method`); `voxel_size`
    scales `FilterConfig.rigid_distance_factor` (no absolute test without it)."""
    count = len(matches)
    if config.prior == "descriptor":
        prior = descriptor_prior(matches.distances)
    else:
        prior = np.full(count, 0.5)
    if config.method != "rmbp":
        return FilterResult(kept=np.ones(count, dtype=bool), prior=prior, belief=None)
    points_source = keypoints_source[matches.pairs[:, 0]]
    points_target = keypoints_target[matches.pairs[:, 1]]
    rmbp_config = config.rmbp
    if voxel_size is not None and rmbp_config.algorithm == "rmbp_rs":
        if config.rigid_distance_factor is not None and rmbp_config.rigid_distance is None:
            rmbp_config = replace(rmbp_config, rigid_distance=config.rigid_distance_factor * voxel_size)
        # A config with the scale-free consensus step has its consensus already (one at a time).
        if config.consensus_factor is not None and rmbp_config.consensus_distance is None and not rmbp_config.similarity_consensus and count >= 3:
            rmbp_config = replace(rmbp_config, consensus_distance=config.consensus_factor * voxel_size)
    outcome = rmbp(points_source, points_target, None if config.prior == "uniform" else prior, config=rmbp_config)
    return FilterResult(kept=outcome.inliers, prior=prior, belief=outcome.belief, iterations=outcome.iterations)
