"""The verdict's free-space test, for clouds that carry their RGB-D views (Fragments).

A depth camera measures more than a surface: the space between the camera and that surface is
empty. Under the right pose, a point of one fragment seen from a camera of the other lies on the
surface that camera measured or behind it (hidden by it); under a wrong pose many points land in
front of it, in space the camera saw empty. Matches cannot tell these apart when a wrong pose is
supported by repeated structure (the harness's one wrong pose reported as converged had 48
supporting matches and a clear margin); the views can.

`free_space_violation` projects each cloud into a few frames of the other fragment and returns
the larger of the two fractions of projections that lie in front of the measured surface by more
than the tolerance. A projection counts only where the frame measured depth (inside the image,
depth > 0, within the fragment's `depth_max`); the measured depth at a pixel is the nearest of its
3 x 3 neighbourhood, so that a point on an object's silhouette, which may fall on a background
pixel, is not a violation.
"""

from __future__ import annotations

import functools
import os
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rmbp_rs._core import InvalidInputError

__all__ = ["free_space_violation"]


def free_space_violation(
    points_source: NDArray[np.float64],
    fragment_source: Any,
    points_target: NDArray[np.float64],
    fragment_target: Any,
    T_target_source: NDArray[np.float64],
    *,
    tolerance: float,
    num_frames: int = 3,
) -> tuple[float, int]:
    """(fraction, projections): the larger over both directions of the fraction of projections
    in front of the other fragment's measured surfaces by more than `tolerance` (metres, plus 2% of
    the depth for the sensor's noise), and the number of projections it was measured on.

    `points_*` are in their fragment's coordinates; `num_frames` frames of each fragment, evenly
    spread over its frames, are used. Where no point projects onto a measured pixel (no view
    overlap) the fraction is 0: no evidence against the pose. A fragment's frames that cannot be
    read are an `InvalidInputError` naming the side.
    """
    T = np.asarray(T_target_source, dtype=np.float64)
    T_source_target = np.asarray(np.linalg.inv(T), dtype=np.float64)
    results = [
        _one_way(points_source, T, fragment_target, tolerance, num_frames, "target"),
        _one_way(points_target, T_source_target, fragment_source, tolerance, num_frames, "source"),
    ]
    fraction = max(r[0] for r in results)
    return fraction, int(sum(r[1] for r in results))


def _one_way(
    points: NDArray[np.float64], T_fragment_points: NDArray[np.float64], fragment: Any, tolerance: float, num_frames: int, side: str
) -> tuple[float, int]:
    """(fraction of violations, projections) of `points` mapped into `fragment` by
    `T_fragment_points`, over `num_frames` of its frames."""
    frames = np.asarray(fragment.T_first_camera, dtype=np.float64)
    picks = np.unique(np.linspace(0, len(frames) - 1, min(num_frames, len(frames))).round().astype(int))
    K = np.asarray(fragment.intrinsics, dtype=np.float64)
    depth_max = float(getattr(fragment, "depth_max", np.inf))
    try:
        sequence = _sequence(str(fragment.sequence_dir), float(fragment.depth_scale))
        depths = [_frame_depth(sequence, int(fragment.frame_ids[k])) for k in picks]
    except (InvalidInputError, OSError) as error:
        raise InvalidInputError(f"{side}: the fragment's depth frames cannot be read for the free-space test: {error}") from error
    mapped = points @ T_fragment_points[:3, :3].T + T_fragment_points[:3, 3]
    violations = observed = 0
    for k, depth in zip(picks, depths):
        T_camera_fragment = np.linalg.inv(frames[k])
        camera = mapped @ T_camera_fragment[:3, :3].T + T_camera_fragment[:3, 3]
        z = camera[:, 2]
        ahead = z > 1e-3
        u = np.full(len(z), -1, dtype=np.int64)
        v = np.full(len(z), -1, dtype=np.int64)
        u[ahead] = np.floor(K[0, 0] * camera[ahead, 0] / z[ahead] + K[0, 2] + 0.5).astype(np.int64)
        v[ahead] = np.floor(K[1, 1] * camera[ahead, 1] / z[ahead] + K[1, 2] + 0.5).astype(np.int64)
        height, width = depth.shape
        inside = ahead & (u >= 0) & (u < width) & (v >= 0) & (v < height)
        measured = np.zeros(len(z), dtype=np.float64)
        measured[inside] = depth[v[inside], u[inside]]
        seen = inside & (measured > 0) & (measured <= depth_max)
        observed += int(np.count_nonzero(seen))
        violations += int(np.count_nonzero(seen & (z < measured - (tolerance + 0.02 * measured))))
    return (violations / observed if observed else 0.0), observed


@functools.lru_cache(maxsize=8)
def _sequence(folder: str, depth_scale: float) -> Any:
    """The opened sequence (listing a folder of 3,000 files took 7 ms, once per side and call)."""
    from rmbp_rs.sequence import RGBDSequence

    return RGBDSequence.open(folder, depth_scale=depth_scale)


def _frame_depth(sequence: Any, frame_id: int) -> NDArray[np.float32]:
    """The frame's depth, nearest of each 3 x 3 neighbourhood, read once per file version: a
    registration whose margin test checks a runner-up reads the same frames twice."""
    stat = os.stat(sequence.depth_path(frame_id))
    return _frame_depth_cached(sequence, frame_id, stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=12)
def _frame_depth_cached(sequence: Any, frame_id: int, mtime_ns: int, size: int) -> NDArray[np.float32]:
    depth = _nearest_of_neighbourhood(sequence.depth(frame_id))
    depth.setflags(write=False)
    return depth


def _nearest_of_neighbourhood(depth: NDArray[np.float32]) -> NDArray[np.float32]:
    """Each pixel's nearest measured depth among its 3 x 3 neighbours (0 where none measured)."""
    padded = np.pad(np.where(depth > 0, depth, np.inf), 1, constant_values=np.inf)
    height, width = depth.shape
    nearest = np.full((height, width), np.inf, dtype=np.float32)
    for dy in range(3):
        for dx in range(3):
            np.minimum(nearest, padded[dy : dy + height, dx : dx + width], out=nearest)
    nearest[~np.isfinite(nearest)] = 0
    return nearest
