"""The refine stage (point-to-plane ICP) and the overlap score of a pose on the downsampled clouds."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from rmbp_rs.pipeline.config import RefineConfig
from rmbp_rs.pipeline.results import RefineResult

__all__ = ["refine"]


def _normals(cloud: Any, radius: float) -> Any:
    import open3d as o3d

    if not cloud.has_normals():
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
    return cloud


def refine(
    cloud_source: Any,
    cloud_target: Any,
    T_target_source: NDArray[np.float64],
    config: RefineConfig = RefineConfig(),
    *,
    max_correspondence_distance: float,
    normal_radius: float,
) -> RefineResult:
    """Point-to-plane ICP from `T_target_source` (target normals estimated when missing)."""
    import open3d as o3d

    registration = o3d.pipelines.registration
    target = _normals(o3d.geometry.PointCloud(cloud_target), normal_radius)
    outcome = registration.registration_icp(
        cloud_source,
        target,
        max_correspondence_distance,
        np.asarray(T_target_source, dtype=np.float64),
        registration.TransformationEstimationPointToPlane(),
        registration.ICPConvergenceCriteria(max_iteration=config.max_iterations),
    )
    return RefineResult(
        T_target_source=np.asarray(outcome.transformation, dtype=np.float64).copy(),
        fitness=float(outcome.fitness),
        inlier_rmse=float(outcome.inlier_rmse),
    )


def _evaluate(cloud_source: Any, cloud_target: Any, T: NDArray[np.float64], distance: float) -> tuple[float, float]:
    import open3d as o3d

    outcome = o3d.pipelines.registration.evaluate_registration(cloud_source, cloud_target, distance, T)
    return float(outcome.fitness), float(outcome.inlier_rmse)
