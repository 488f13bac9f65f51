"""MVDesc in the pipeline: descriptors of a fragment's keypoints from the RGB-D frames it was fused from.

A cloud can be described by MVDesc only when its views are known: a `Fragment` (built by
`rmbp_rs.fragments.build_fragment`, or by `rmbp register SEQ SEQ --frames A:B C:D`) keeps its sequence folder, frame
ids, intrinsics and the pose of every frame in the fragment's coordinates. A bare cloud (a file, an
array, a PointCloud) has no images, and asking for MVDesc on it is an `InvalidInputError`.

Keypoints that no frame sees (the occlusion test of `mvdesc.patches`) get a descriptor 100 units
from every unit-length MVDesc descriptor, on the first axis, the source's on its positive side and
the target's on its negative side, so 200 units from each other: a unit descriptor is always
nearer, and no mutual match can pick an unseen keypoint while the other cloud has one seen
keypoint. The count is reported (`RegistrationResult.parameters["descriptor_views_source"]`,
keypoints by number of distinct views: 3, 2, 1, 0).
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rmbp_rs._core import InvalidInputError

__all__ = ["MVDescExtractor", "describe_fragment", "has_views", "require_views", "stand_in_for_unseen"]

_FAR = 100.0


def has_views(original: Any) -> bool:
    """Whether `original` carries RGB-D views with poses (a Fragment or anything shaped like one)."""
    return all(hasattr(original, name) for name in ("sequence_dir", "frame_ids", "intrinsics", "T_first_camera", "depth_scale"))


def require_views(original: Any, name: str) -> None:
    """InvalidInputError naming `name` unless `original` carries its RGB-D views (`has_views`)."""
    if not has_views(original):
        raise InvalidInputError(
            f"{name}: descriptors.kind='mvdesc' needs the RGB-D views the cloud was fused from; got a bare "
            f"{type(original).__name__} with no images. Pass a Fragment (rmbp_rs.fragments.build_fragment, or "
            "an RGB-D sequence folder with --frames A:B C:D on the command line) or use descriptors.kind='fpfh'"
        )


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
    fragment: Any, keypoints: NDArray[np.float64], *, weights: str, side: str, seed: int = 0, name: str | None = None
) -> tuple[NDArray[np.float32], NDArray[np.int64]]:
    """(K, dim) MVDesc descriptors of `keypoints` (fragment coordinates) and each one's number of
    distinct views (0 = unseen, described far from everything and from the other side's unseen
    keypoints). `side` is `"source"` or `"target"`: which side of the first axis the unseen ones
    take (see the module's docstring); `name` (default `side`) names the argument in errors."""
    if side not in ("source", "target"):
        raise InvalidInputError(f"side: expected 'source' or 'target', got {side!r}")
    name = side if name is None else name
    require_views(fragment, name)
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
    return stand_in_for_unseen(descriptors, selection.num_distinct, side=side, name=name), selection.num_distinct


def stand_in_for_unseen(descriptors: NDArray[np.float32], views: NDArray[np.int64], *, side: str, name: str) -> NDArray[np.float32]:
    """`descriptors` with the rows of `views == 0` replaced, in place, by the stand-in of the
    module's docstring: `_FAR` along the first axis, positive for the source, negative for the
    target. It keeps the stand-ins out of every mutual match while the described rows' norms stay
    below `_FAR / 3` (MVDesc's are 1, TFeat's about 9). A cloud none of whose keypoints is seen is
    an `InvalidInputError`."""
    unseen = views == 0
    if unseen.any():
        # Not random directions: drawn from one seeded stream on both sides, the k-th unseen
        # keypoint of the source and of the target got the same vector, a mutual match at
        # distance 0 (152 wrong matches of 1,014 on 7-Scenes 650->600); independent directions
        # would still meet now and then (cosines above 0.6 in 32-d).
        if unseen.all():
            raise InvalidInputError(
                f"{name}: none of the {len(unseen)} keypoints is seen by the fragment's frames (inside an image, "
                "depth agreeing), so MVDesc describes none of them; use descriptors.kind='fpfh'"
            )
        descriptors[unseen] = 0.0
        descriptors[unseen, 0] = _FAR if side == "source" else -_FAR
    return descriptors


class MVDescExtractor:
    """The pipeline's `"mvdesc"` descriptor (`DescriptorConfig.mvdesc_weights` picks the model)."""

    def __init__(self, weights: str) -> None:
        self.weights = weights

    def __call__(self, cloud_points: NDArray[np.float64], keypoints: NDArray[np.float64], context: Any) -> NDArray[np.float32]:
        descriptors, views = describe_fragment(
            context.original, keypoints, weights=self.weights, side=context.side, seed=context.config.mvdesc_seed
        )
        context.report[f"descriptor_views_{context.side}"] = {str(v): int(np.count_nonzero(views == v)) for v in (3, 2, 1, 0)}
        return descriptors
