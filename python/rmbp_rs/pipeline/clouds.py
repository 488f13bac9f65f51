"""The pipeline's first stages: loading a cloud, voxel downsampling and keypoint detection."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Union

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rmbp_rs._cloud_files import check_cloud_file
from rmbp_rs._core import InvalidInputError
from rmbp_rs._validate import as_float_matrix
from rmbp_rs.pipeline.config import DownsampleConfig, KeypointConfig

__all__ = ["CloudLike", "POINT_CLOUD_SUFFIXES", "detect_keypoints", "downsample", "load_cloud"]


# A point cloud as the pipeline accepts it: a file path (.ply/.pcd/.xyz/.pts), an (N, 3) array,
# an `open3d.geometry.PointCloud`, or any object with a `.points` (N, 3) attribute (a Fragment).
CloudLike = Union[str, "os.PathLike[str]", ArrayLike, Any]

POINT_CLOUD_SUFFIXES = (".ply", ".pcd", ".xyz", ".pts", ".xyzn", ".xyzrgb")


def load_cloud(cloud: CloudLike, *, name: str = "cloud") -> Any:
    """`cloud` as an `open3d.geometry.PointCloud` with at least one finite point.

    Accepts a path (`.ply`, `.pcd`, `.xyz`, `.pts`, read by `open3d.io.read_point_cloud`), an
    (N, 3) float array, a PointCloud (used as is, never modified), or any object with a `.points`
    (N, 3) attribute. Errors name `name` and the path or shape. A file is first checked against
    its own header: a truncated file, a malformed header or a data line that is not numbers is an
    `InvalidInputError` saying what is wrong (`rmbp_rs._cloud_files.check_cloud_file`).
    """
    import open3d as o3d

    if isinstance(cloud, (str, os.PathLike)):
        path = Path(cloud)
        if path.is_dir():
            raise InvalidInputError(
                f"{name}: {str(path)!r} is a directory; build a fragment from it first "
                "(rmbp_rs.fragments.build_fragment) or pass a point-cloud file"
            )
        if not path.is_file():
            raise InvalidInputError(f"{name}: no such file {str(path)!r}")
        if path.suffix.lower() not in POINT_CLOUD_SUFFIXES:
            raise InvalidInputError(
                f"{name}: {str(path)!r} is not a point-cloud file (expected one of {', '.join(POINT_CLOUD_SUFFIXES)})"
            )
        # Open3D reads a truncated or malformed file without an error (missing points as zeros or
        # uninitialised memory, bad lines dropped): the file is checked first, sizes against its header.
        declared = check_cloud_file(path, name)
        loaded = o3d.io.read_point_cloud(path)
        points = np.asarray(loaded.points)
        if len(points) == 0:
            raise InvalidInputError(f"{name}: {str(path)!r} holds no points (empty or unreadable)")
        if len(points) != declared:
            raise InvalidInputError(
                f"{name}: Open3D read {len(points):,} points from {str(path)!r}, the file declares {declared:,}"
            )
        _check_finite_points(name, path, points)
        as_float_matrix(name, points, dtype=np.float64, columns=3)
        return loaded
    if isinstance(cloud, o3d.geometry.PointCloud):
        points = np.asarray(cloud.points)
        if points.shape[0] == 0:
            raise InvalidInputError(f"{name}: the PointCloud holds no points")
        as_float_matrix(name, points, dtype=np.float64, columns=3)
        return cloud
    if hasattr(cloud, "points") and not isinstance(cloud, np.ndarray):
        points = as_float_matrix(f"{name}.points", np.asarray(cloud.points), dtype=np.float64, columns=3)
    else:
        points = as_float_matrix(name, cloud, dtype=np.float64, columns=3)
    # Vector3dVector needs a writeable buffer; read-only inputs (e.g. a Fragment's) are copied.
    if not points.flags.writeable:
        points = points.copy()
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


def _check_finite_points(name: str, path: Path, points: NDArray[np.float64]) -> None:
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        first = int(np.argmin(finite))
        raise InvalidInputError(
            f"{name}: {str(path)!r} holds {int((~finite).sum()):,} points with a non-finite coordinate, the first "
            f"point {first} = {points[first].tolist()} (drop them, e.g. with PointCloud.remove_non_finite_points)"
        )


# Open3D indexes a voxel grid's cells with 32-bit ints per axis and refuses a grid wider than that.
_MAX_VOXELS_PER_AXIS = 2**31 - 1


def downsample(cloud: Any, config: DownsampleConfig = DownsampleConfig(), *, name: str = "cloud") -> Any:
    """Voxel-grid downsampling: one point (the centroid) per occupied voxel; a new PointCloud.

    A cloud wider than 2^31 - 1 voxels on an axis (e.g. a few stray points a billion units out,
    as some scanners write for a missing return) is an `InvalidInputError` naming `name` and
    the extent, instead of Open3D's `RuntimeError`."""
    if len(cloud.points):
        extent = float(np.max(cloud.get_max_bound() - cloud.get_min_bound())) + config.voxel_size
        if config.voxel_size * _MAX_VOXELS_PER_AXIS < extent:
            raise InvalidInputError(
                f"{name}: the cloud spans {extent:.6g} on its widest axis, more than 2^31 - 1 voxels of "
                f"DownsampleConfig.voxel_size = {config.voxel_size:g}; drop far outliers or give a larger voxel_size"
            )
    return cloud.voxel_down_sample(config.voxel_size)


def detect_keypoints(cloud: Any, config: KeypointConfig = KeypointConfig(), *, voxel_size: float) -> NDArray[np.int64]:
    """Keypoint rows of the downsampled `cloud`, ascending, at most `config.max_count`."""
    import open3d as o3d

    points = np.asarray(cloud.points)
    if config.method == "voxel":
        indices = np.arange(len(points), dtype=np.int64)
    else:
        detected = o3d.geometry.keypoint.compute_iss_keypoints(
            cloud,
            salient_radius=config.iss_salient_factor * voxel_size,
            non_max_radius=config.iss_non_max_factor * voxel_size,
            gamma_21=config.iss_gamma_21,
            gamma_32=config.iss_gamma_32,
            min_neighbors=config.iss_min_neighbors,
        )
        # ISS returns copies of cloud points; their rows are found back exactly by a 1-NN search.
        tree = o3d.geometry.KDTreeFlann(cloud)
        found = [tree.search_knn_vector_3d(p, 1)[1][0] for p in np.asarray(detected.points)]
        indices = np.unique(np.asarray(found, dtype=np.int64))
    if config.max_count is not None and len(indices) > config.max_count:
        rng = np.random.default_rng(config.seed)
        indices = np.sort(rng.choice(indices, size=config.max_count, replace=False))
    return indices
