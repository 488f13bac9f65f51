"""Pictures and merged clouds that show a registration at a glance.

`render_registration_png` draws, with matplotlib's Agg backend (no display needed), the two
clouds before and after alignment and the kept vs rejected correspondences; `write_aligned_ply`
writes both clouds in the target frame in two colours for a 3-D viewer. Both write atomically
(temporary file + rename) and refuse to replace a protected (input) file.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any, Iterator
from contextlib import contextmanager

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rmbp_rs._core import InvalidInputError
from rmbp_rs._validate import as_float_matrix
from rmbp_rs.io import publish_mode

__all__ = ["render_registration_png", "write_aligned_ply"]

SOURCE_COLOR = (0.93, 0.49, 0.12)  # orange
TARGET_COLOR = (0.16, 0.42, 0.80)  # blue
KEPT_COLOR = (0.10, 0.65, 0.20)
REJECTED_COLOR = (0.85, 0.12, 0.12)


@contextmanager
def _atomic_path(path: str | os.PathLike[str], protect: tuple[Path, ...], suffix: str) -> Iterator[str]:
    """Yields a temporary path beside `path` to write to; renames it onto `path` on success."""
    final = Path(path).resolve()
    for guarded in protect:
        if final.exists() and Path(guarded).exists() and os.path.samefile(final, guarded):
            raise InvalidInputError(f"output: {str(path)!r} is an input file; refusing to overwrite it")
    if not final.parent.is_dir():
        raise InvalidInputError(f"output: directory {str(final.parent)!r} does not exist")
    # The suffix stays last so writers that pick the format from the name (Open3D) still can.
    handle, temporary = tempfile.mkstemp(prefix=f".{final.name}.", suffix=f".tmp{suffix}", dir=final.parent)
    os.close(handle)
    try:
        yield temporary
        publish_mode(temporary)
        os.replace(temporary, final)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def _transform(points: NDArray[np.float64], T: NDArray[np.float64]) -> NDArray[np.float64]:
    return points @ T[:3, :3].T + T[:3, 3]


def _subsample(count: int, limit: int, rng: np.random.Generator) -> NDArray[np.int64]:
    if count <= limit:
        return np.arange(count, dtype=np.int64)
    return np.sort(rng.choice(count, size=limit, replace=False)).astype(np.int64)


def _pairs(name: str, value: ArrayLike | None) -> NDArray[np.int64]:
    if value is None:
        return np.zeros((0, 2), dtype=np.int64)
    array = np.asarray(value)
    if array.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    if array.ndim != 2 or array.shape[1] != 2 or array.dtype.kind not in "iu":
        raise InvalidInputError(f"{name}: expected an (K, 2) integer array, got shape {array.shape} dtype {array.dtype}")
    return array.astype(np.int64)


def render_registration_png(
    path: str | os.PathLike[str],
    points_source: ArrayLike,
    points_target: ArrayLike,
    T_target_source: ArrayLike,
    *,
    keypoints_source: ArrayLike | None = None,
    keypoints_target: ArrayLike | None = None,
    correspondence_set_kept: ArrayLike | None = None,
    correspondence_set_rejected: ArrayLike | None = None,
    title: str = "",
    max_points: int = 20_000,
    max_rejected: int = 150,
    protect: tuple[Path, ...] = (),
    seed: int = 0,
) -> None:
    """Writes a PNG of a registration: two views (rows) x three panels (columns).

    Panels: source (orange) and target (blue) as given, before alignment; the same after mapping
    the source by `T_target_source`; and the matches as line segments between the target and a
    copy of the aligned source shifted aside, kept ones green and rejected ones red (at most
    `max_rejected`). Under a correct transform the green segments are all parallel, so a wrong
    one shows at a glance. The views are orthographic projections on the target's principal axes
    (1-2: the widest view, 1-3: seen from the side). Clouds are subsampled to `max_points` in all.
    `correspondence_set_*` are (K, 2) rows `[source keypoint, target keypoint]`.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    source = as_float_matrix("points_source", points_source, dtype=np.float64, columns=3)
    target = as_float_matrix("points_target", points_target, dtype=np.float64, columns=3)
    T = np.asarray(T_target_source, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise InvalidInputError(f"T_target_source: expected a finite (4, 4) array, got shape {T.shape}")
    kept = _pairs("correspondence_set_kept", correspondence_set_kept)
    rejected = _pairs("correspondence_set_rejected", correspondence_set_rejected)
    has_matches = len(kept) + len(rejected) > 0
    if has_matches:
        if keypoints_source is None or keypoints_target is None:
            raise InvalidInputError("keypoints_source: required with correspondence sets")
        kp_source = as_float_matrix("keypoints_source", keypoints_source, dtype=np.float64, columns=3)
        kp_target = as_float_matrix("keypoints_target", keypoints_target, dtype=np.float64, columns=3)
        for name, pairs in (("correspondence_set_kept", kept), ("correspondence_set_rejected", rejected)):
            if len(pairs) and (pairs.min() < 0 or pairs[:, 0].max() >= len(kp_source) or pairs[:, 1].max() >= len(kp_target)):
                raise InvalidInputError(f"{name}: indices out of range of the keypoints ({len(kp_source)}, {len(kp_target)})")

    rng = np.random.default_rng(seed)
    rejected = rejected[_subsample(len(rejected), max_rejected, rng)]
    pick_source = _subsample(len(source), max_points // 2, rng)
    pick_target = _subsample(len(target), max_points // 2, rng)
    source_view, target_view = source[pick_source], target[pick_target]
    aligned_view = _transform(source_view, T)

    # Principal axes of the target (its frame is where the result lives): a view-independent
    # choice that shows the widest extent of a scan whatever its coordinate convention.
    centre = target_view.mean(axis=0)
    _, _, axes = np.linalg.svd(target_view - centre, full_matrices=False)
    views = ((axes[0], axes[1], "principal axes 1-2"), (axes[0], axes[2], "principal axes 1-3"))
    extent = np.ptp((target_view - centre) @ axes[0])
    shift = 1.15 * extent * axes[0]  # shifted copy of the aligned source for the match panel

    def draw_clouds(
        ax: Any, first: NDArray[np.float64], second: NDArray[np.float64], u: NDArray[np.float64], v: NDArray[np.float64], alpha: float = 0.7
    ) -> None:
        both = np.vstack([first, second]) - centre
        colors = np.vstack([np.tile(SOURCE_COLOR, (len(first), 1)), np.tile(TARGET_COLOR, (len(second), 1))])
        # One scatter in random order, so neither cloud hides the other where they overlap.
        order = rng.permutation(len(both))
        ax.scatter(both[order] @ u, both[order] @ v, s=1.0, c=colors[order], alpha=alpha, linewidths=0)

    figure, grid = plt.subplots(2, 3, figsize=(18, 10.5), dpi=80)
    for row, (u, v, label) in enumerate(views):
        draw_clouds(grid[row, 0], source_view, target_view, u, v)
        grid[row, 0].set_title(f"before alignment ({label})")
        draw_clouds(grid[row, 1], aligned_view, target_view, u, v)
        grid[row, 1].set_title(f"after alignment ({label})")
        ax = grid[row, 2]
        draw_clouds(ax, aligned_view + shift, target_view, u, v, alpha=0.25)
        if has_matches:
            start_points = _transform(kp_source, T) + shift - centre
            end_points = kp_target - centre
            for pairs, color, width, opacity in ((rejected, REJECTED_COLOR, 0.4, 0.45), (kept, KEPT_COLOR, 0.8, 0.9)):
                if len(pairs):
                    a, b = start_points[pairs[:, 0]], end_points[pairs[:, 1]]
                    segments = np.stack([np.stack([a @ u, a @ v], 1), np.stack([b @ u, b @ v], 1)], axis=1)
                    ax.add_collection(LineCollection(list(segments), colors=[color], linewidths=width, alpha=opacity))
        # The same names as the text and JSON of `rmbp demo` / `rmbp register`: the green set is
        # the kept matches that agree with the pose (`num_kept_agreeing`).
        ax.set_title(f"matches: {len(kept)} kept and agreeing (green), {len(rejected)} others shown (red)")
    for ax in grid.ravel():
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xticks([])
        ax.set_yticks([])
    handles = [
        plt.Line2D([], [], color=SOURCE_COLOR, marker="o", linestyle="", label="source"),
        plt.Line2D([], [], color=TARGET_COLOR, marker="o", linestyle="", label="target"),
        plt.Line2D([], [], color=KEPT_COLOR, label="kept and agreeing with the pose"),
        plt.Line2D([], [], color=REJECTED_COLOR, label="other putative match"),
    ]
    figure.legend(handles=handles, loc="lower center", ncol=4, frameon=False)
    if title:
        figure.suptitle(title)
    # Fixed margins rather than tight_layout, which draws the whole figure once more to measure it.
    figure.subplots_adjust(left=0.01, right=0.99, bottom=0.05, top=0.92, wspace=0.03, hspace=0.12)
    try:
        with _atomic_path(path, protect, ".png") as temporary:
            figure.savefig(temporary, format="png")
    finally:
        plt.close(figure)


def write_aligned_ply(
    path: str | os.PathLike[str],
    points_source: ArrayLike,
    points_target: ArrayLike,
    T_target_source: ArrayLike,
    *,
    protect: tuple[Path, ...] = (),
) -> None:
    """Writes one PLY with the source mapped into the target frame (orange) and the target (blue)."""
    import open3d as o3d

    source = as_float_matrix("points_source", points_source, dtype=np.float64, columns=3)
    target = as_float_matrix("points_target", points_target, dtype=np.float64, columns=3)
    T = np.asarray(T_target_source, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise InvalidInputError(f"T_target_source: expected a finite (4, 4) array, got shape {T.shape}")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.vstack([_transform(source, T), target])))
    colors = np.vstack([np.tile(SOURCE_COLOR, (len(source), 1)), np.tile(TARGET_COLOR, (len(target), 1))])
    cloud.colors = o3d.utility.Vector3dVector(colors)
    with _atomic_path(path, protect, ".ply") as temporary:
        if not o3d.io.write_point_cloud(Path(temporary), cloud):
            raise InvalidInputError(f"output: Open3D could not write {str(path)!r}")
