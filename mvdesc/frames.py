"""Posed RGB-D frames of a 7-Scenes-style folder, as the arrays `mvdesc.patches` takes.

The layout (7-Scenes, 3DMatch's RGB-D sequences, rmbp_rs's rendered demo scenes):
`frame-XXXXXX.color.jpg|png` (RGB), `frame-XXXXXX.depth.png` (uint16, `depth_scale` units per
metre, 0 or 65535 = missing), `frame-XXXXXX.pose.txt` (4x4 camera-to-world) and
`camera-intrinsics.txt` (3x3 K). Images are read with Pillow; nothing here imports rmbp_rs.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = ["Frames", "load_frames", "to_gray"]


@dataclass(frozen=True)
class Frames:
    """`gray` (F, H, W) uint8, `depth` (F, H, W) float32 metres, `intrinsics` (3, 3),
    `T_world_camera` (F, 4, 4), `frame_ids` (F,)."""

    gray: NDArray[np.uint8]
    depth: NDArray[np.float32]
    intrinsics: NDArray[np.float64]
    T_world_camera: NDArray[np.float64]
    frame_ids: NDArray[np.int64]


def to_gray(rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """(H, W, 3) RGB as (H, W) luma with ITU-R BT.601 weights (OpenCV's)."""
    if rgb.ndim == 2:
        return rgb.astype(np.uint8)
    luma = rgb[..., :3].astype(np.float32) @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    return np.clip(np.rint(luma), 0, 255).astype(np.uint8)


def _read_frame(folder: Path, frame_id: int, depth_scale: float) -> tuple[NDArray[np.uint8], NDArray[np.float32], NDArray[np.float64]]:
    from PIL import Image

    stem = folder / f"frame-{frame_id:06d}"
    color = stem.with_name(stem.name + ".color.jpg")
    if not color.is_file():
        color = stem.with_name(stem.name + ".color.png")
    depth_path = stem.with_name(stem.name + ".depth.png")
    pose_path = stem.with_name(stem.name + ".pose.txt")
    for path, what in ((color, "colour image"), (depth_path, "depth image"), (pose_path, "pose")):
        if not path.is_file():
            raise FileNotFoundError(f"frames: frame {frame_id} has no {what} {str(path)!r}")
    try:
        with Image.open(color) as image:
            gray = to_gray(np.asarray(image.convert("RGB")))
        with Image.open(depth_path) as image:
            raw = np.asarray(image).astype(np.uint16)
        T = np.loadtxt(pose_path, dtype=np.float64)
    except (OSError, ValueError) as error:
        raise ValueError(f"frames: frame {frame_id} of {str(folder)!r} is unreadable: {error}") from error
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"frames: {str(pose_path)!r} is not a finite 4x4 matrix (shape {T.shape})")
    # A camera pose is rigid: a scaled or sheared matrix would put every point elsewhere, silently.
    # The tolerance is rmbp_rs.sequence's (7-Scenes poses drift from orthonormal by up to 4e-4).
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-2 or np.linalg.det(R) < 0 or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-6:
        raise ValueError(f"frames: {str(pose_path)!r} is not a rigid camera pose (its rotation part is not a rotation, or its last row is not 0 0 0 1)")
    raw = np.where(raw == 65535, 0, raw)
    return gray, (raw.astype(np.float32) / np.float32(depth_scale)), T


def load_frames(
    folder: str | os.PathLike[str],
    frame_ids: list[int] | range | NDArray[np.int64],
    *,
    depth_scale: float = 1000.0,
    threads: int = 4,
) -> Frames:
    """Reads the given frames (all must exist); colour and depth must have the same size."""
    folder = Path(folder)
    intrinsics_path = folder / "camera-intrinsics.txt"
    if not intrinsics_path.is_file():
        raise FileNotFoundError(f"frames: no camera-intrinsics.txt in {str(folder)!r}")
    try:
        K = np.loadtxt(intrinsics_path, dtype=np.float64)
    except ValueError as error:
        raise ValueError(f"frames: {str(intrinsics_path)!r} is not a numeric matrix: {error}") from None
    if K.shape != (3, 3):
        raise ValueError(f"frames: {str(intrinsics_path)!r} is not a 3x3 matrix")
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"frames: {str(intrinsics_path)!r} is not a camera matrix (expected finite values and focal lengths > 0, got {K.tolist()})")
    ids = [int(i) for i in frame_ids]
    if not ids:
        raise ValueError("frame_ids: expected at least one frame")
    with ThreadPoolExecutor(max_workers=threads) as pool:
        read = list(pool.map(lambda i: _read_frame(folder, i, depth_scale), ids))
    shapes = {r[0].shape for r in read} | {r[1].shape for r in read}
    if len(shapes) != 1:
        raise ValueError(f"frames: colour and depth images of {str(folder)!r} differ in size: {sorted(shapes)}")
    return Frames(
        gray=np.stack([r[0] for r in read]),
        depth=np.stack([r[1] for r in read]),
        intrinsics=K,
        T_world_camera=np.stack([r[2] for r in read]),
        frame_ids=np.asarray(ids, dtype=np.int64),
    )
