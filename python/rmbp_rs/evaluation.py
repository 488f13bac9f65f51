"""The registration evaluation protocol (3DMatch, paper section 5.3, adapted to our data):
fragment pairs with more than 30% ground-truth overlap; a registration is correct when the RMSE
of ground-truth correspondences under the estimate is below 0.2 m. Shared by the tests and the
benchmarks so that both measure the same thing."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from rmbp_rs._engine import putative_matches
from rmbp_rs.stress import transform_points

__all__ = [
    "PairOutcome",
    "correspondence_rmse",
    "fpfh_features",
    "open3d_feature_ransac",
    "registration_recall",
]

# 3DMatch's success threshold on the RMSE of ground-truth correspondences.
RECALL_RMSE = 0.2


@dataclass(frozen=True)
class PairOutcome:
    """One registration attempt of fragment `source` into fragment `target`."""

    source: int
    target: int
    overlap: float
    rmse: float
    seconds: float
    num_inliers: int

    @property
    def success(self) -> bool:
        return self.rmse < RECALL_RMSE


def correspondence_rmse(
    points_source: NDArray[np.float64],
    points_target: NDArray[np.float64],
    T_estimate: NDArray[np.float64],
    T_truth: NDArray[np.float64],
    *,
    distance: float = 0.05,
) -> float:
    """RMSE over the ground-truth correspondences (source points with a target point within
    `distance` under the truth) of how far the estimate moves them from where the truth does."""
    truth = transform_points(T_truth, points_source)
    nearest = putative_matches(truth, points_target, mutual=False)
    corresponding = nearest.pairs[nearest.distances <= distance**2, 0]
    if len(corresponding) == 0:
        return float("inf")
    moved = transform_points(T_estimate, points_source[corresponding])
    return float(np.sqrt(np.mean(np.sum((moved - truth[corresponding]) ** 2, axis=1))))


def fpfh_features(points: NDArray[np.float64], voxel_size: float) -> tuple[NDArray[np.float64], NDArray[np.float32]]:
    """Voxel-downsampled keypoints and their FPFH descriptors, computed by the pipeline's own
    steps, so that every method compared sees the same features."""
    from rmbp_rs.pipeline import DescriptorConfig, DownsampleConfig, compute_descriptors, downsample, load_cloud

    cloud = downsample(load_cloud(points), DownsampleConfig(voxel_size=voxel_size))
    rows = np.arange(len(cloud.points))
    descriptors = compute_descriptors(cloud, rows, DescriptorConfig(), voxel_size=voxel_size)
    return np.asarray(cloud.points), descriptors


def open3d_feature_ransac(
    keypoints_source: NDArray[np.float64],
    keypoints_target: NDArray[np.float64],
    desc_source: NDArray[np.float32],
    desc_target: NDArray[np.float32],
    *,
    max_correspondence_distance: float,
    max_iteration: int = 1_000_000,
    confidence: float = 0.999,
    seed: int | None = 0,
) -> Any:
    """Open3D's `registration_ransac_based_on_feature_matching` with its usual checkers (edge
    length 0.9 and distance), as in Open3D's global registration tutorial. `seed` fixes Open3D's
    global random generator first so that a run can be repeated (`None`: leave it)."""
    import open3d as o3d

    if seed is not None:
        o3d.utility.random.seed(seed)

    registration = o3d.pipelines.registration

    def cloud(points: NDArray[np.float64]) -> Any:
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))

    def feature(desc: NDArray[np.float32]) -> Any:
        f = registration.Feature()
        f.data = np.ascontiguousarray(desc.T, dtype=np.float64)
        return f

    return registration.registration_ransac_based_on_feature_matching(
        cloud(keypoints_source),
        cloud(keypoints_target),
        feature(desc_source),
        feature(desc_target),
        True,
        max_correspondence_distance,
        registration.TransformationEstimationPointToPoint(False),
        3,
        [
            registration.CorrespondenceCheckerBasedOnEdgeLength(0.9),
            registration.CorrespondenceCheckerBasedOnDistance(max_correspondence_distance),
        ],
        registration.RANSACConvergenceCriteria(max_iteration, confidence),
    )


def registration_recall(outcomes: Sequence[PairOutcome]) -> float:
    """Fraction of attempted pairs registered correctly."""
    return sum(outcome.success for outcome in outcomes) / len(outcomes) if outcomes else float("nan")


def timed(function: Any, *args: Any, **kwargs: Any) -> tuple[Any, float]:
    """(result, seconds) of one call."""
    start = time.perf_counter()
    result = function(*args, **kwargs)
    return result, time.perf_counter() - start
