"""The embedded defaults: the project's own scenes, with known truth.

- `run_registration_demo` (`rmbp demo`): a textured room rendered to RGB-D, fused into two
  fragments, registered by the whole pipeline; prints the pose error against the camera poses.
- `run_demo` (`rmbp demo --stress`): the engine alone. A sampled room is scanned twice, the second
  scan moved by a known transform; true matches plus uniform outliers at a low inlier ratio go
  through RMBP, then RANSAC; prints what RMBP kept and the pose error.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from rmbp_rs._engine import ransac, rmbp
from rmbp_rs.config import RansacConfig, RMBPConfig
from rmbp_rs.stress import match_quality, pose_errors, stress_matches, transform_points

__all__ = ["DemoReport", "RegistrationDemoReport", "synthetic_room", "rotation_about", "run_demo", "run_registration_demo"]


def rotation_about(axis: NDArray[np.float64], degrees: float) -> NDArray[np.float64]:
    """Rodrigues' rotation matrix about `axis` by `degrees`."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    angle = np.radians(degrees)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def _box_surface(rng: np.random.Generator, low: NDArray[np.float64], high: NDArray[np.float64], density: float) -> NDArray[np.float64]:
    """Points uniformly on the five visible faces (no bottom) of an axis-aligned box."""
    size = high - low
    faces = []
    for axis in range(3):
        for side in (0, 1):
            if axis == 2 and side == 0:
                continue  # the bottom face rests on the floor
            other = [a for a in range(3) if a != axis]
            area = size[other[0]] * size[other[1]]
            count = max(1, int(area * density))
            face = np.empty((count, 3))
            face[:, other[0]] = rng.uniform(low[other[0]], high[other[0]], count)
            face[:, other[1]] = rng.uniform(low[other[1]], high[other[1]], count)
            face[:, axis] = high[axis] if side else low[axis]
            faces.append(face)
    return np.concatenate(faces)


def synthetic_room(seed: int = 0, density: float = 2500.0) -> NDArray[np.float64]:
    """A 4 m x 3 m room (floor and two walls) with four boxes, sampled at `density` points/m^2."""
    rng = np.random.default_rng(seed)
    floor = np.column_stack([rng.uniform(0, 4, int(12 * density)), rng.uniform(0, 3, int(12 * density)), np.zeros(int(12 * density))])
    wall_x = np.column_stack([np.zeros(int(7.5 * density)), rng.uniform(0, 3, int(7.5 * density)), rng.uniform(0, 2.5, int(7.5 * density))])
    wall_y = np.column_stack([rng.uniform(0, 4, int(10 * density)), np.full(int(10 * density), 3.0), rng.uniform(0, 2.5, int(10 * density))])
    boxes = [
        _box_surface(rng, np.array([0.5, 0.5, 0.0]), np.array([1.3, 1.1, 0.8]), density),
        _box_surface(rng, np.array([2.2, 1.8, 0.0]), np.array([2.8, 2.9, 1.4]), density),
        _box_surface(rng, np.array([3.0, 0.4, 0.0]), np.array([3.6, 1.0, 0.5]), density),
        _box_surface(rng, np.array([1.5, 2.3, 0.0]), np.array([1.9, 2.7, 0.4]), density),
    ]
    return np.concatenate([floor, wall_x, wall_y, *boxes])


@dataclass(frozen=True)
class DemoReport:
    """What the demo measured."""

    num_matches: int
    num_true: int
    num_kept: int
    num_kept_true: int
    inlier_precision: float
    inlier_recall: float
    rotation_error_deg: float
    translation_error: float
    rmbp_seconds: float
    ransac_seconds: float
    rmbp_iterations: int


def run_demo(inlier_ratio: float = 1 / 64, seed: int = 0) -> DemoReport:
    """Two overlapping scans of the synthetic room, stress matches at `inlier_ratio`, RMBP, RANSAC."""
    rng = np.random.default_rng(seed)
    room = synthetic_room(seed)
    # Two scans that overlap in the middle of the room, each with 3 mm sensor noise.
    scan_source = room[room[:, 0] < 3.0]
    scan_target_world = room[room[:, 0] > 1.0]
    T_target_source = np.eye(4)
    T_target_source[:3, :3] = rotation_about(np.array([0.3, -0.5, 1.0]), 35.0)
    T_target_source[:3, 3] = [0.8, -0.4, 0.25]
    # The target scan lives in its own frame: world = source frame, target = T * world.
    scan_target = transform_points(T_target_source, scan_target_world)
    scan_source = scan_source + rng.normal(0, 0.003, scan_source.shape)
    scan_target = scan_target + rng.normal(0, 0.003, scan_target.shape)
    matches = stress_matches(scan_source, scan_target, T_target_source, inlier_ratio=inlier_ratio, seed=seed)

    start = time.perf_counter()
    filtered = rmbp(matches.points_source, matches.points_target, config=RMBPConfig())
    rmbp_seconds = time.perf_counter() - start
    kept = filtered.inliers
    quality = match_quality(kept, matches.is_inlier)

    start = time.perf_counter()
    if quality.num_kept >= 3:
        estimate = ransac(
            matches.points_source[kept],
            matches.points_target[kept],
            max_correspondence_distance=0.05,
            config=RansacConfig(seed=seed),
        )
        rotation_error, translation_error = pose_errors(estimate.T_target_source, T_target_source)
    else:
        rotation_error, translation_error = float("nan"), float("nan")
    ransac_seconds = time.perf_counter() - start
    return DemoReport(
        num_matches=len(matches.is_inlier),
        num_true=int(matches.is_inlier.sum()),
        num_kept=quality.num_kept,
        num_kept_true=quality.num_kept_inliers,
        inlier_precision=quality.inlier_precision,
        inlier_recall=quality.inlier_recall,
        rotation_error_deg=rotation_error,
        translation_error=translation_error,
        rmbp_seconds=rmbp_seconds,
        ransac_seconds=ransac_seconds,
        rmbp_iterations=filtered.iterations,
    )


@dataclass(frozen=True)
class RegistrationDemoReport:
    """What `rmbp demo` measured on the generated RGB-D scene."""

    converged: bool
    reason: str | None
    rotation_error_deg: float
    translation_error: float
    num_putative: int
    num_kept: int
    num_kept_agreeing: int
    num_inliers: int
    fitness: float
    inlier_rmse: float
    overlap: float
    seconds: dict[str, float]
    png: str | None


def run_registration_demo(
    workdir: str | os.PathLike[str] | None = None,
    *,
    png: str | os.PathLike[str] | None = None,
    seed: int = 0,
    inverse: bool = False,
    num_frames: int = 100,
    descriptor: str = "fpfh",
) -> RegistrationDemoReport:
    """The full pipeline on the project's own scene: a textured room rendered to RGB-D along a
    camera path (rmbp_rs.synthetic), fused into two fragments of `num_frames // 2` frames each,
    registered (FPFH + RMBP + RANSAC; `descriptor="mvdesc"` or `"mvdesc+fpfh"` describes the
    keypoints from the rendered images instead), and compared with the truth from the camera
    poses. `inverse` registers the first fragment into the second instead."""
    from rmbp_rs.fragments import build_fragment, fragment_ground_truth, fragment_overlap
    from rmbp_rs.pipeline import DescriptorConfig, RegistrationConfig, inlier_mask, register
    from rmbp_rs.synthetic import render_sequence

    config = RegistrationConfig(descriptors=DescriptorConfig(kind=descriptor))

    seconds: dict[str, float] = {}
    with contextlib.ExitStack() as stack:
        if workdir is None:
            workdir = stack.enter_context(tempfile.TemporaryDirectory(prefix="rmbp-demo-"))
        workdir = Path(workdir)
        start = time.perf_counter()
        sequence_dir = render_sequence(workdir / "sequence", num_frames=num_frames, seed=seed)
        seconds["render"] = time.perf_counter() - start
        start = time.perf_counter()
        half = num_frames // 2
        # The cache lives in the work folder: the demo never writes outside it (but the PNG).
        first = build_fragment(sequence_dir, (0, half), cache_dir=workdir / "cache")
        second = build_fragment(sequence_dir, (half, num_frames), cache_dir=workdir / "cache")
        seconds["fragments"] = time.perf_counter() - start
        source, target = (first, second) if inverse else (second, first)
        T_target_source_truth = fragment_ground_truth(target, source)
        overlap = fragment_overlap(target, source)
        result = register(source, target, config=config)
        seconds.update({f"register.{k}": v for k, v in result.timings.items()})
        rotation_error, translation_error = pose_errors(result.T_target_source, T_target_source_truth)
        mask = inlier_mask(result)
        if png is not None:
            from rmbp_rs.render import render_registration_png

            render_registration_png(
                png,
                np.asarray(source.points),
                np.asarray(target.points),
                result.T_target_source,
                keypoints_source=result.keypoints_source,
                keypoints_target=result.keypoints_target,
                correspondence_set_kept=result.correspondence_set[result.inliers],
                correspondence_set_rejected=result.putative_matches[~mask],
                title=(
                    f"rmbp demo ({descriptor}): rotation error {rotation_error:.2f} deg, translation error "
                    f"{translation_error * 100:.1f} cm; {result.num_putative} putative, {result.num_kept} kept by RMBP, "
                    f"{int(mask.sum())} kept and agreeing, {result.num_inliers} in the consensus"
                ),
            )
    return RegistrationDemoReport(
        converged=result.converged,
        reason=result.reason,
        rotation_error_deg=rotation_error,
        translation_error=translation_error,
        num_putative=result.num_putative,
        num_kept=result.num_kept,
        num_kept_agreeing=int(mask.sum()),
        num_inliers=result.num_inliers,
        fitness=result.fitness,
        inlier_rmse=result.inlier_rmse,
        overlap=overlap,
        seconds=seconds,
        png=None if png is None else str(png),
    )
