"""MVDesc in the pipeline: descriptors of a fragment's keypoints from the RGB-D frames it was fused from.

A cloud can be described by MVDesc only when its views are known: a `Fragment` (built by
`rmbp_rs.fragments.build_fragment`, or by the CLI from `DIR:A:B`) keeps its sequence folder, frame
ids, intrinsics and the pose of every frame in the fragment's coordinates. A bare cloud (a file, an
array, a PointCloud) has no images, and asking for MVDesc on it is an `InvalidInputError`.

Keypoints that no frame sees (the occlusion test of `mvdesc.patches`) get a seeded random
descriptor 100 units from every unit-length MVDesc descriptor: no mutual match can pick them, and
the count is reported (`RegistrationResult.parameters["descriptor_views_source"]`, keypoints by
number of distinct views: 3, 2, 1, 0).
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rmbp_rs._core import InvalidInputError

__all__ = ["MVDescExtractor", "describe_fragment", "has_views"]

_FAR = 100.0


def has_views(original: Any) -> bool:
    """Whether `original` carries RGB-D views with poses (a Fragment or anything shaped like one)."""
    return all(hasattr(original, name) for name in ("sequence_dir", "frame_ids", "intrinsics", "T_first_camera", "depth_scale"))


@functools.lru_cache(maxsize=8)
def _describer(weights: str) -> Any:
    try:
        import mvdesc
    except ImportError as error:  # torch missing
        raise InvalidInputError(
            f"descriptors.kind='mvdesc' needs torch (pip install 'rmbp_rs[mvdesc]'): {error}"
        ) from error
    try:
        return mvdesc.Describer(weights)
    except (FileNotFoundError, ValueError) as error:
        raise InvalidInputError(f"descriptors.mvdesc_weights: {error}") from error


def describe_fragment(
    fragment: Any, keypoints: NDArray[np.float64], *, weights: str, seed: int = 0, name: str = "cloud"
) -> tuple[NDArray[np.float32], NDArray[np.int64]]:
    """(K, dim) MVDesc descriptors of `keypoints` (fragment coordinates) and each one's number of
    distinct views (0 = unseen, described far from everything)."""
    if not has_views(fragment):
        raise InvalidInputError(
            f"{name}: descriptors.kind='mvdesc' needs the RGB-D views the cloud was fused from; got a bare "
            f"{type(fragment).__name__} with no images. Pass a Fragment (rmbp_rs.fragments.build_fragment, or "
            "`DIR:A:B` on the command line) or use descriptors.kind='fpfh'"
        )
    from mvdesc.frames import load_frames

    describer = _describer(weights)
    try:
        frames = load_frames(fragment.sequence_dir, list(fragment.frame_ids), depth_scale=float(fragment.depth_scale))
    except (FileNotFoundError, ValueError) as error:
        raise InvalidInputError(f"{name}: the fragment's frames cannot be read for MVDesc: {error}") from error
    descriptors, selection = describer.describe(
        np.asarray(keypoints, dtype=np.float64), frames.gray, frames.depth, np.asarray(fragment.intrinsics),
        np.asarray(fragment.T_first_camera), seed=seed,
    )  # fmt: skip
    unseen = selection.num_distinct == 0
    if unseen.any():
        rng = np.random.default_rng(seed + 7919)
        far = rng.normal(size=(int(unseen.sum()), descriptors.shape[1]))
        descriptors[unseen] = (_FAR * far / np.linalg.norm(far, axis=1, keepdims=True)).astype(np.float32)
    return descriptors, selection.num_distinct


class MVDescExtractor:
    """The pipeline's `"mvdesc"` descriptor (`DescriptorConfig.mvdesc_weights` picks the model)."""

    def __init__(self, weights: str) -> None:
        self.weights = weights

    def __call__(self, cloud_points: NDArray[np.float64], keypoints: NDArray[np.float64], context: Any) -> NDArray[np.float32]:
        descriptors, views = describe_fragment(
            context.original, keypoints, weights=self.weights, seed=context.config.mvdesc_seed, name=context.side
        )
        context.report[f"descriptor_views_{context.side}"] = {str(v): int(np.count_nonzero(views == v)) for v in (3, 2, 1, 0)}
        return descriptors
