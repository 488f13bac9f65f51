"""RGB-D sequences in the 3DMatch / 7-Scenes folder layout.

A sequence folder holds, for each frame id `XXXXXX` (six digits in 7-Scenes, any count here):

- `frame-XXXXXX.depth.png`: uint16 depth, `depth_scale` units per metre (1000: millimetres),
  0 = no depth (65535, the Kinect "invalid" code 7-Scenes also uses, is read as 0 too);
- `frame-XXXXXX.pose.txt`: the 4x4 camera-to-world pose `T_world_camera`, metres;
- `frame-XXXXXX.color.jpg` or `.png` (optional): 8-bit RGB;

and one `camera-intrinsics.txt`, the 3x3 matrix K of the depth camera. In 7-Scenes the colour
and depth cameras are not registered to each other: a colour pixel and the depth pixel at the
same index can be a few pixels apart, and this module does not correct for it.

Images are read with Open3D (imported here, not by `import rmbp_rs`).
"""

from __future__ import annotations

import os
import re
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rmbp_rs._core import InvalidInputError

__all__ = ["RGBDSequence", "FrameRange"]

#: What `RGBDSequence.select` accepts: a `range` of frame ids or a `(start, stop)` pair, stop
#: exclusive.
FrameRange = range | tuple[int, int]

_FRAME_FILE = re.compile(r"^frame-(\d+)\.(depth\.png|pose\.txt|color\.jpg|color\.png)$")
_INTRINSICS_FILE = "camera-intrinsics.txt"
# Kinect v1 (7-Scenes) marks pixels without a measurement 65535 rather than 0.
_INVALID_DEPTH = np.uint16(65535)
# 7-Scenes poses are stored with 8 significant digits and drift from orthonormal by up to 4e-4;
# 1e-2 accepts such rounding and still refuses a scaled or sheared matrix.
_RIGID_TOLERANCE = 1e-2


def _open3d() -> Any:
    """The `open3d` module, imported on first use (`import rmbp_rs` stays light) and typed `Any`:
    Open3D's bundled stubs disagree with its runtime signatures (e.g. `Tensor(ndarray)`)."""
    import open3d as o3d

    return o3d


def _read_image(path: Path, what: str) -> NDArray[Any]:
    """An image file as a NumPy array, or InvalidInputError naming the file."""
    o3d = _open3d()
    if not path.is_file():
        raise InvalidInputError(f"{what}: no such file {str(path)!r}")
    _check_image_complete(path, what)
    # Open3D reports a failed read as a warning on stdout and an empty image; silence the warning
    # and turn the empty image into an error that names the file.
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        image = o3d.io.read_image(str(path))
    array = np.asarray(image)
    # A failed read gives an empty image, which NumPy sees as a 0-d object array.
    if array.dtype == object or array.size == 0:
        raise InvalidInputError(f"{what}: cannot read image {str(path)!r} (corrupt or not a PNG/JPEG)")
    return array


# A PNG ends with its IEND chunk, a JPEG with its end-of-image marker. Open3D decodes a truncated
# file as far as it goes and returns the rest of the image as zeros, without an error (a depth PNG
# cut to half its size kept 45% of its valid pixels); a missing end is how such a file is told apart.
_PNG_SIGNATURE, _PNG_END = b"\x89PNG\r\n\x1a\n", b"IEND\xaeB`\x82"
_JPEG_SIGNATURE, _JPEG_END = b"\xff\xd8", b"\xff\xd9"


def _check_image_complete(path: Path, what: str) -> None:
    """InvalidInputError when a PNG or JPEG file lacks its end (a truncated copy or download)."""
    try:
        with open(path, "rb") as handle:
            head = handle.read(8)
            handle.seek(max(0, path.stat().st_size - 1024))
            tail = handle.read()
    except OSError as exc:
        raise InvalidInputError(f"{what}: cannot read {str(path)!r} ({exc})") from None
    for signature, end, kind in ((_PNG_SIGNATURE, _PNG_END, "PNG"), (_JPEG_SIGNATURE, _JPEG_END, "JPEG")):
        if head.startswith(signature) and end not in tail:
            raise InvalidInputError(f"{what}: {str(path)!r} is a truncated {kind} (no end of image in its last kilobyte)")


def _read_matrix(path: Path, what: str, shape: tuple[int, int]) -> NDArray[np.float64]:
    """A whitespace-separated text matrix of `shape`, finite, or InvalidInputError naming the file."""
    if not path.is_file():
        raise InvalidInputError(f"{what}: no such file {str(path)!r}")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InvalidInputError(f"{what}: cannot read {str(path)!r} ({exc})") from None
    try:
        rows = [[float(field) for field in line.split()] for line in text.splitlines() if line.strip()]
    except ValueError:
        raise InvalidInputError(f"{what}: {str(path)!r} is not a numeric matrix: {text[:200]!r}") from None
    if len(rows) != shape[0] or any(len(row) != shape[1] for row in rows):
        found = f"{len(rows)} rows of {sorted({len(row) for row in rows})} values"
        raise InvalidInputError(f"{what}: {str(path)!r} must hold a {shape[0]}x{shape[1]} matrix, found {found}")
    matrix = np.array(rows, dtype=np.float64)
    if not np.isfinite(matrix).all():
        raise InvalidInputError(f"{what}: {str(path)!r} holds a non-finite value: {matrix.tolist()}")
    return matrix


def check_rigid(name: str, T: NDArray[np.float64]) -> None:
    """Raises InvalidInputError unless `T` is a 4x4 rigid transform (rotation within rounding)."""
    if T.shape != (4, 4):
        raise InvalidInputError(f"{name}: expected a 4x4 matrix, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise InvalidInputError(f"{name}: holds a non-finite value: {T.tolist()}")
    if np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-6:
        raise InvalidInputError(f"{name}: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    error = float(np.abs(R.T @ R - np.eye(3)).max())
    determinant = float(np.linalg.det(R))
    if error > _RIGID_TOLERANCE or determinant < 0:
        raise InvalidInputError(
            f"{name}: rotation part is not a rotation (max |R^T R - I| = {error:.3g}, det = {determinant:.3g})"
        )


class RGBDSequence:
    """An RGB-D sequence folder (3DMatch / 7-Scenes layout); frames are read on demand.

    Build it with `RGBDSequence.open(folder)`, which checks the layout (every frame has its depth
    and pose file, the intrinsics are a valid 3x3 K); image and pose contents are checked when
    they are read. Frame ids are the integers in the file names, sorted.
    """

    def __init__(
        self,
        folder: Path,
        frame_ids: list[int],
        intrinsics: NDArray[np.float64],
        depth_scale: float,
        names: dict[int, str],
        colors: dict[int, str],
    ) -> None:
        # Use `open`: this constructor trusts its arguments.
        self._folder = folder
        self._frame_ids = frame_ids
        self._id_set = frozenset(frame_ids)
        self._intrinsics = intrinsics
        self._intrinsics.setflags(write=False)
        self._depth_scale = depth_scale
        self._names = names
        self._colors = colors
        self._pose_cached = lru_cache(maxsize=None)(self._read_pose)

    @classmethod
    def open(cls, folder: str | os.PathLike[str], *, depth_scale: float = 1000.0) -> RGBDSequence:
        """Scans `folder`; `depth_scale` is the depth-image units per metre (1000: millimetres)."""
        path = Path(folder)
        if not path.exists():
            raise InvalidInputError(f"folder: no such directory {str(path)!r}")
        if not path.is_dir():
            raise InvalidInputError(f"folder: {str(path)!r} is not a directory")
        if (
            isinstance(depth_scale, bool)
            or not isinstance(depth_scale, (int, float, np.integer, np.floating))
            or not np.isfinite(depth_scale)
            or depth_scale <= 0
        ):
            raise InvalidInputError(f"depth_scale: expected a positive number, got {depth_scale!r}")
        path = path.resolve()

        kinds: dict[int, dict[str, str]] = {}
        names: dict[int, str] = {}
        for entry in os.listdir(path):
            match = _FRAME_FILE.match(entry)
            if match is None:
                continue
            frame_id = int(match.group(1))
            kind = match.group(2).split(".")[0]
            if kind in kinds.setdefault(frame_id, {}):
                # frame-000001 and frame-1 would both be frame 1; refuse rather than pick one.
                raise InvalidInputError(
                    f"folder: frame {frame_id} has two {kind} files in {str(path)!r}: "
                    f"{kinds[frame_id][kind]!r} and {entry!r}"
                )
            kinds[frame_id][kind] = entry
            names[frame_id] = "frame-" + match.group(1)
        if not kinds:
            raise InvalidInputError(
                f"folder: no frames in {str(path)!r} (expected files like frame-000000.depth.png and frame-000000.pose.txt)"
            )
        frame_ids = sorted(kinds)
        for frame_id in frame_ids:
            for kind, suffix in (("depth", ".depth.png"), ("pose", ".pose.txt")):
                if kind not in kinds[frame_id]:
                    missing = path / (names[frame_id] + suffix)
                    raise InvalidInputError(f"folder: frame {frame_id} has no {kind} file {str(missing)!r}")
        colors = {frame_id: kinds[frame_id]["color"] for frame_id in frame_ids if "color" in kinds[frame_id]}

        K = _read_matrix(path / _INTRINSICS_FILE, "intrinsics", (3, 3))
        fx, fy = float(K[0, 0]), float(K[1, 1])
        if fx <= 0 or fy <= 0:
            raise InvalidInputError(
                f"intrinsics: focal lengths must be positive, got fx = {fx!r}, fy = {fy!r} in {str(path / _INTRINSICS_FILE)!r}"
            )
        if np.abs(K[2] - [0.0, 0.0, 1.0]).max() > 1e-9 or K[1, 0] != 0:
            raise InvalidInputError(
                f"intrinsics: {str(path / _INTRINSICS_FILE)!r} is not a pinhole K (last row must be [0, 0, 1], "
                f"K[1, 0] = 0), got {K.tolist()}"
            )
        return cls(path, frame_ids, K, float(depth_scale), names, colors)

    # --- properties -----------------------------------------------------------------------------

    @property
    def folder(self) -> Path:
        """The sequence folder, resolved."""
        return self._folder

    @property
    def frame_ids(self) -> list[int]:
        """Frame ids, sorted ascending (a copy)."""
        return list(self._frame_ids)

    @property
    def intrinsics(self) -> NDArray[np.float64]:
        """The 3x3 pinhole matrix K of the depth camera (read-only)."""
        return self._intrinsics

    @property
    def depth_scale(self) -> float:
        """Depth-image units per metre."""
        return self._depth_scale

    def __len__(self) -> int:
        return len(self._frame_ids)

    def __repr__(self) -> str:
        first, last = self._frame_ids[0], self._frame_ids[-1]
        return f"RGBDSequence({str(self._folder)!r}, {len(self)} frames {first}..{last})"

    # --- files ------------------------------------------------------------------------------------

    def _check_frame(self, frame_id: int) -> int:
        if isinstance(frame_id, bool) or not isinstance(frame_id, (int, np.integer)):
            raise InvalidInputError(f"frame_id: expected an integer, got {frame_id!r}")
        if int(frame_id) not in self._id_set:
            raise InvalidInputError(
                f"frame_id: {frame_id} is not in the sequence {str(self._folder)!r} "
                f"(frames {self._frame_ids[0]}..{self._frame_ids[-1]}, {len(self)} of them)"
            )
        return int(frame_id)

    def depth_path(self, frame_id: int) -> Path:
        """The depth image file of `frame_id`."""
        return self._folder / (self._names[self._check_frame(frame_id)] + ".depth.png")

    def pose_path(self, frame_id: int) -> Path:
        """The pose file of `frame_id`."""
        return self._folder / (self._names[self._check_frame(frame_id)] + ".pose.txt")

    def color_path(self, frame_id: int) -> Path | None:
        """The colour image file of `frame_id`, or None when the frame has none."""
        name = self._colors.get(self._check_frame(frame_id))
        return None if name is None else self._folder / name

    @property
    def intrinsics_path(self) -> Path:
        """The `camera-intrinsics.txt` file."""
        return self._folder / _INTRINSICS_FILE

    # --- frame contents ---------------------------------------------------------------------------

    def depth_raw(self, frame_id: int) -> NDArray[np.uint16]:
        """The depth image of `frame_id` as stored, (H, W) uint16, with 65535 set to 0 (missing)."""
        path = self.depth_path(frame_id)
        raw = _read_image(path, "depth")
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise InvalidInputError(
                f"depth: {str(path)!r} must be a single-channel 16-bit PNG, got dtype {raw.dtype} shape {raw.shape}"
            )
        raw = np.array(raw, copy=True)
        raw[raw == _INVALID_DEPTH] = 0
        return raw

    def depth(self, frame_id: int) -> NDArray[np.float32]:
        """The depth image of `frame_id` in metres, (H, W) float32, 0 = missing."""
        return (self.depth_raw(frame_id).astype(np.float32) / np.float32(self._depth_scale)).astype(np.float32)

    def color(self, frame_id: int) -> NDArray[np.uint8]:
        """The colour image of `frame_id`, (H, W, 3) uint8 RGB (grey images are repeated, alpha dropped)."""
        path = self.color_path(frame_id)
        if path is None:
            expected = self._folder / (self._names[int(frame_id)] + ".color.jpg")
            raise InvalidInputError(f"color: frame {frame_id} has no colour file {str(expected)!r} (nor .png)")
        image = _read_image(path, "color")
        if image.dtype != np.uint8:
            raise InvalidInputError(f"color: {str(path)!r} must be an 8-bit image, got dtype {image.dtype}")
        if image.ndim == 2:
            image = np.repeat(image[:, :, None], 3, axis=2)
        elif image.ndim != 3 or image.shape[2] not in (3, 4):
            raise InvalidInputError(f"color: {str(path)!r} must be RGB, RGBA or grey, got shape {image.shape}")
        return np.ascontiguousarray(image[:, :, :3])

    def gray(self, frame_id: int) -> NDArray[np.uint8]:
        """The colour image of `frame_id` as (H, W) uint8 luma (ITU-R BT.601 weights, as OpenCV)."""
        rgb = self.color(frame_id).astype(np.float32)
        luma = rgb @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
        return np.clip(np.rint(luma), 0, 255).astype(np.uint8)

    def _read_pose(self, frame_id: int) -> NDArray[np.float64]:
        path = self.pose_path(frame_id)
        T = _read_matrix(path, "pose", (4, 4))
        check_rigid(f"pose: {str(path)!r}", T)
        T.setflags(write=False)
        return T

    def pose(self, frame_id: int) -> NDArray[np.float64]:
        """The camera-to-world pose `T_world_camera` of `frame_id`, (4, 4) float64, metres (a copy)."""
        return np.array(self._pose_cached(self._check_frame(frame_id)))

    # --- ranges -------------------------------------------------------------------------------------

    def select(self, frames: FrameRange) -> tuple[int, ...]:
        """The frame ids of the sequence inside `frames` (a `range`, or `(start, stop)` with stop
        exclusive), in order. Raises when the range reaches outside the sequence or selects nothing."""
        if isinstance(frames, range):
            span = frames
        elif (
            isinstance(frames, tuple)
            and len(frames) == 2
            and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in frames)
        ):
            span = range(int(frames[0]), int(frames[1]))
        else:
            raise InvalidInputError(f"frames: expected a range or a (start, stop) pair of ints, got {frames!r}")
        first, last = self._frame_ids[0], self._frame_ids[-1]
        valid = f"the sequence has frames {first}..{last} (stop may be up to {last + 1})"
        if span.step <= 0:
            raise InvalidInputError(f"frames: step must be positive, got {span!r}")
        if len(span) == 0:
            raise InvalidInputError(f"frames: {span!r} is empty; {valid}")
        if span.start < first or span[-1] > last:
            raise InvalidInputError(f"frames: {span!r} reaches outside the sequence; {valid}")
        selected = tuple(frame_id for frame_id in self._frame_ids if frame_id in span)
        if not selected:
            raise InvalidInputError(f"frames: {span!r} holds no frame of the sequence; {valid}")
        return selected
