"""Descriptors: a small protocol so FPFH, MVDesc and user code plug in the same way, the registry
of descriptor kinds, and the pipeline's descriptor stage (`compute_descriptors`)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Callable, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from rmbp_rs._core import InvalidInputError
from rmbp_rs._validate import as_float_matrix
from rmbp_rs.pipeline._registry import _DESCRIPTORS
from rmbp_rs.pipeline.config import DescriptorConfig

__all__ = [
    "DescriptorContext",
    "DescriptorExtractor",
    "FPFHExtractor",
    "compute_descriptor_sets",
    "compute_descriptors",
    "descriptor_extractor",
    "register_descriptor",
]


@dataclass(frozen=True)
class DescriptorContext:
    """What a descriptor extractor may need beyond the points.

    Attributes:
        cloud: the downsampled `open3d.geometry.PointCloud` (normals estimated when FPFH ran).
        keypoint_indices: (K,) int64 rows of `cloud_points` that are the keypoints, or `None`
            when the keypoints are arbitrary points (user-supplied).
        voxel_size: the pipeline's scale.
        config: the descriptor configuration.
        side: `"source"` or `"target"`.
        original: the object the caller passed (a path, array, PointCloud or Fragment); MVDesc
            reads the RGB-D views and poses of a Fragment from it.
        report: what the extractor wants the result to say (MVDesc: keypoints by number of
            views); `register` copies it into `RegistrationResult.parameters`.
    """

    cloud: Any
    keypoint_indices: NDArray[np.int64] | None
    voxel_size: float
    config: DescriptorConfig
    side: str
    original: Any = None
    report: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class DescriptorExtractor(Protocol):
    """Computes one descriptor per keypoint: `(K, D)` float32, row i describes keypoint i."""

    def __call__(
        self,
        cloud_points: NDArray[np.float64],
        keypoints: NDArray[np.float64],
        context: DescriptorContext,
    ) -> NDArray[np.float32]: ...


class FPFHExtractor:
    """Fast Point Feature Histograms (Rusu et al. 2009) through Open3D, 33-d.

    Normals are estimated on the downsampled cloud (radius `normal_radius_factor` x voxel) and the
    histogram uses `feature_radius_factor` x voxel. Keypoints that are not cloud points are added
    to the cloud for the computation so that each gets its own histogram.
    """

    def __call__(
        self,
        cloud_points: NDArray[np.float64],
        keypoints: NDArray[np.float64],
        context: DescriptorContext,
    ) -> NDArray[np.float32]:
        import open3d as o3d

        config = context.config
        voxel = context.voxel_size
        if context.keypoint_indices is not None:
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud_points))
            rows = context.keypoint_indices
        else:
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.vstack([cloud_points, keypoints])))
            rows = np.arange(len(cloud_points), len(cloud_points) + len(keypoints))
        cloud.estimate_normals(
            o3d.geometry.KDTreeSearchParamHybrid(radius=config.normal_radius_factor * voxel, max_nn=config.normal_max_nn)
        )
        feature = o3d.pipelines.registration.compute_fpfh_feature(
            cloud,
            o3d.geometry.KDTreeSearchParamHybrid(radius=config.feature_radius_factor * voxel, max_nn=config.feature_max_nn),
            # Every row, then a selection: Open3D 0.20's histograms for an index subset differ from
            # the same rows of the full computation.
            list(range(len(cloud.points))),
        )
        data = np.asarray(feature.data).T
        return np.ascontiguousarray(data[rows], dtype=np.float32)


def register_descriptor(kind: str, factory: Callable[[DescriptorConfig], DescriptorExtractor]) -> None:
    """Makes `DescriptorConfig(kind=kind)` valid; `factory(config)` builds the extractor."""
    if not isinstance(kind, str) or not kind:
        raise InvalidInputError(f"kind: expected a non-empty str, got {kind!r}")
    if not callable(factory):
        raise InvalidInputError(f"factory: expected a callable, got {factory!r}")
    _DESCRIPTORS[kind] = factory


def descriptor_extractor(config: DescriptorConfig) -> DescriptorExtractor:
    """The extractor registered for `config.kind` (a single kind; see `compute_descriptor_sets`)."""
    if len(config.kinds) != 1:
        raise InvalidInputError(f"config.kind: {config.kind!r} joins several descriptors; use compute_descriptor_sets")
    return _DESCRIPTORS[config.kind](config)


def compute_descriptors(
    cloud: Any,
    keypoints: NDArray[np.int64] | NDArray[np.float64],
    config: DescriptorConfig = DescriptorConfig(),
    *,
    voxel_size: float,
    extractor: DescriptorExtractor | None = None,
    side: str = "source",
    original: Any = None,
    report: dict[str, Any] | None = None,
) -> NDArray[np.float32]:
    """(K, D) float32 descriptors of the downsampled `cloud` at `keypoints`.

    `keypoints` is either (K,) integer rows of `cloud` (from `detect_keypoints`) or (K, 3) points.
    `extractor` overrides the one registered for `config.kind`. `report`, when given, receives
    what the extractor reports (see `DescriptorContext.report`).
    """
    points = np.asarray(cloud.points)
    keys = np.asarray(keypoints)
    if keys.ndim == 1 and keys.dtype.kind in "iu":
        indices: NDArray[np.int64] | None = keys.astype(np.int64)
        keypoint_points = points[keys]
    else:
        indices = None
        keypoint_points = as_float_matrix(f"keypoints_{side}", keys, dtype=np.float64, columns=3)
    context = DescriptorContext(
        cloud=cloud, keypoint_indices=indices, voxel_size=voxel_size, config=config, side=side, original=original,
        report=report if report is not None else {},
    )  # fmt: skip
    run = extractor if extractor is not None else descriptor_extractor(config)
    descriptors = np.asarray(run(points, keypoint_points, context))
    if descriptors.ndim != 2 or descriptors.shape[0] != len(keypoint_points):
        raise InvalidInputError(
            f"descriptors_{side}: the extractor returned shape {descriptors.shape}, expected ({len(keypoint_points)}, D)"
        )
    return np.ascontiguousarray(descriptors, dtype=np.float32)


def compute_descriptor_sets(
    cloud: Any,
    keypoints: NDArray[np.int64] | NDArray[np.float64],
    config: DescriptorConfig = DescriptorConfig(),
    *,
    voxel_size: float,
    extractor: DescriptorExtractor | None = None,
    side: str = "source",
    original: Any = None,
    report: dict[str, Any] | None = None,
) -> list[NDArray[np.float32]]:
    """One (K, D_i) descriptor array per kind of `config.kind` (`"mvdesc+fpfh"`: two), same rows.

    `extractor` replaces a single kind's extractor; it cannot stand for a joined kind.
    """
    if extractor is not None and len(config.kinds) > 1:
        raise InvalidInputError(f"extractor: replaces one descriptor kind, but config.kind is {config.kind!r}")
    return [
        compute_descriptors(
            cloud, keypoints, replace(config, kind=kind), voxel_size=voxel_size, extractor=extractor, side=side,
            original=original, report=report,
        )  # fmt: skip
        for kind in config.kinds
    ]
