"""The solve stage: a rigid transform from correspondences, the keypoint fitness that verifies
RANSAC's hypotheses, and the runner-up pose of another basin behind the verdict's margin."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from rmbp_rs._core import InvalidInputError
from rmbp_rs._engine import ransac
from rmbp_rs._validate import as_float_matrix, positive_number
from rmbp_rs.pipeline.config import SolveConfig
from rmbp_rs.pipeline.results import SolveResult

__all__ = ["keypoint_fitness", "solve"]


def solve(
    points_source: NDArray[np.float64],
    points_target: NDArray[np.float64],
    config: SolveConfig = SolveConfig(),
    *,
    max_correspondence_distance: float,
    sampling_weights: NDArray[np.float64] | None = None,
) -> SolveResult:
    """`T_target_source` from correspondences (row i of each (K, 3) array is one match)."""
    import open3d as o3d

    if config.method == "ransac":
        found = ransac(
            points_source,
            points_target,
            max_correspondence_distance=max_correspondence_distance,
            sampling_weights=sampling_weights,
            config=config.ransac,
        )
        return SolveResult(
            T_target_source=np.asarray(found.T_target_source, dtype=np.float64),
            inliers=np.asarray(found.inliers, dtype=bool),
            iterations=found.iterations,
            max_correspondence_distance=max_correspondence_distance,
            hypotheses=np.asarray(found.hypotheses, dtype=np.float64),
            hypothesis_support=np.asarray(found.hypothesis_inliers, dtype=np.int64),
        )
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points_source, dtype=np.float64)))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points_target, dtype=np.float64)))
    rows = np.arange(len(points_source), dtype=np.int32)
    correspondences = o3d.utility.Vector2iVector(np.stack([rows, rows], axis=1))
    option = o3d.pipelines.registration.FastGlobalRegistrationOption(
        maximum_correspondence_distance=max_correspondence_distance,
        iteration_number=config.fgr_iterations,
    )
    outcome = o3d.pipelines.registration.registration_fgr_based_on_correspondence(source, target, correspondences, option)
    T = np.asarray(outcome.transformation, dtype=np.float64).copy()
    residual = np.linalg.norm(points_source @ T[:3, :3].T + T[:3, 3] - points_target, axis=1)
    return SolveResult(
        T_target_source=T,
        inliers=residual < max_correspondence_distance,
        iterations=config.fgr_iterations,
        max_correspondence_distance=max_correspondence_distance,
    )


def keypoint_fitness(
    keypoints_source: NDArray[np.float64],
    keypoints_target: NDArray[np.float64],
    hypotheses: NDArray[np.float64],
    *,
    max_correspondence_distance: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(fitness, inlier_rmse) of each (4, 4) hypothesis: the fraction of source keypoints with a
    target keypoint within `max_correspondence_distance` once moved, and their RMS distance
    (Open3D's `evaluate_registration` on the keypoint clouds, the score Open3D's feature RANSAC
    gives every hypothesis). One nearest-neighbour index over the target serves all hypotheses."""
    import open3d.core as o3c

    source = as_float_matrix("keypoints_source", keypoints_source, dtype=np.float64, columns=3)
    target = as_float_matrix("keypoints_target", keypoints_target, dtype=np.float64, columns=3)
    poses = np.asarray(hypotheses)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or not np.issubdtype(poses.dtype, np.floating) or not np.isfinite(poses).all():
        raise InvalidInputError(f"hypotheses: expected a finite float (H, 4, 4) array, got shape {poses.shape} of {poses.dtype}")
    limit = positive_number("max_correspondence_distance", max_correspondence_distance) ** 2
    index = o3c.nns.NearestNeighborSearch(o3c.Tensor(target))
    index.knn_index()
    fitness = np.zeros(len(poses))
    rmse = np.zeros(len(poses))
    for h, T in enumerate(poses.astype(np.float64)):
        moved = np.ascontiguousarray(source @ T[:3, :3].T + T[:3, 3])
        _, squared = index.knn_search(o3c.Tensor(moved), 1)
        d2 = squared.numpy().reshape(-1)
        close = d2 < limit
        fitness[h] = np.count_nonzero(close) / len(source)
        rmse[h] = float(np.sqrt(d2[close].mean())) if close.any() else 0.0
    return fitness, rmse


def _rows_in(pool: NDArray[np.int64], pairs: NDArray[np.int64], num_source: int) -> NDArray[np.int64]:
    """Row of each of `pairs` in `pool` (both (., 2) [source, target]; `pool` holds at most one
    row per source keypoint), or -1 where `pool` lacks it."""
    row_of = np.full(num_source, -1, dtype=np.int64)
    row_of[pool[:, 0]] = np.arange(len(pool))
    rows = row_of[pairs[:, 0]]
    found = rows >= 0
    rows[found & (pool[np.maximum(rows, 0), 1] != pairs[:, 1])] = -1
    return rows


def _runner_up(
    T_chosen: NDArray[np.float64],
    first: SolveResult,
    keypoints_source: NDArray[np.float64],
    keypoints_target: NDArray[np.float64],
    *,
    distance: float,
    basin_distance: float,
    min_support: int,
    chosen_support: int,
    rival_support_ratio: float,
    parameters: dict[str, Any],
) -> tuple[float, NDArray[np.float64] | None]:
    """(margin, runner-up pose): the best-fitting of RANSAC's hypotheses that lies in another
    basin and has at least `min_support` supporting matches and `rival_support_ratio` x the
    chosen pose's support; margin 1 when there is none.

    Only RANSAC's own hypotheses compete. A second RANSAC on the matches that disagree with the
    chosen pose was tried: on the generated rooms it was tuned on it found rivals for nearly every
    pair (floors and repeated boxes), and no threshold then separated right poses from wrong ones
    (at min_margin 0.3 recall fell from 78 to 58 of 90; benches/RESULTS.md)."""
    supported = first.hypothesis_support >= max(min_support, rival_support_ratio * chosen_support)
    rivals_all = first.hypotheses[supported]
    rival_support = first.hypothesis_support[supported]
    pool = np.concatenate([np.asarray(T_chosen, dtype=np.float64)[None], rivals_all])
    rivals = np.flatnonzero(_other_basins(pool, 0, keypoints_source, basin_distance))
    fitness, _ = keypoint_fitness(keypoints_source, keypoints_target, pool[np.concatenate([[0], rivals])], max_correspondence_distance=distance)
    best = float(fitness[0])
    parameters["chosen_keypoint_fitness"] = best
    parameters["num_runner_up_candidates"] = int(len(rivals))
    if not len(rivals):
        parameters["runner_up_keypoint_fitness"] = 0.0
        return 1.0, None
    top = int(np.argmax(fitness[1:]))
    runner_up_fitness = float(fitness[1 + top])
    parameters["runner_up_keypoint_fitness"] = runner_up_fitness
    parameters["runner_up_support"] = int(rival_support[rivals[top] - 1])
    margin = (best - runner_up_fitness) / best if best > 0 else 0.0
    return margin, pool[rivals[top]].copy()


def _other_basins(
    hypotheses: NDArray[np.float64], chosen: int, keypoints_source: NDArray[np.float64], distance: float
) -> NDArray[np.bool_]:
    """(H,) whether each hypothesis moves the source keypoints (RMS) more than `distance` away
    from where hypothesis `chosen` puts them: a different basin, a different answer."""
    # RMS displacement of the points under T_a vs T_b equals that of (T_a - T_b) applied to them:
    # computed from the keypoints' mean and scatter, one 4x4 difference per hypothesis.
    centred = keypoints_source - keypoints_source.mean(axis=0)
    scatter = centred.T @ centred / max(1, len(centred))
    mean = keypoints_source.mean(axis=0)
    delta = hypotheses - hypotheses[chosen]
    A, b = delta[:, :3, :3], delta[:, :3, 3] + np.einsum("hij,j->hi", delta[:, :3, :3], mean)
    squared = np.einsum("hij,jk,hik->h", A, scatter, A) + np.einsum("hi,hi->h", b, b)
    return np.sqrt(np.maximum(squared, 0.0)) > distance
