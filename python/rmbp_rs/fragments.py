"""Fragments: point clouds fused (TSDF) from runs of consecutive RGB-D frames, 3DMatch style.

A fragment is expressed in its FIRST frame's camera coordinates and keeps what later stages need
to look back at the images: the sequence folder, the frame ids, the intrinsics and each frame's
pose relative to the first frame, `T_first_camera[k] = inv(T_world_first) @ T_world_camera_k`.
The ground truth between two fragments a and b of one sequence is
`T_a_b = inv(a.T_world_fragment) @ b.T_world_fragment` (`fragment_ground_truth`).

Fusion uses Open3D's tensor `VoxelBlockGrid` on the CPU: the legacy `ScalableTSDFVolume` of
open3d-cpu 0.20.0 returned no points at all on 7-Scenes. Its hash map returns the points in a
run-dependent order, so they are sorted: the same frames give the same array. Built fragments are
cached on disk (`$RMBP_CACHE/fragments`, else `$XDG_CACHE_HOME/rmbp_rs/fragments`, else
`~/.cache/rmbp_rs/fragments`), keyed by the sequence, the frames, the parameters and the sizes and
modification times of the files read, so building the same fragment again is a load.

On disk a fragment is two files side by side: `NAME.ply` (binary PLY, the points and optional
colours) and `NAME.json` (the manifest: frames, intrinsics, poses, parameters, point count). The
manifest is written last, so its presence means the pair is complete.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from rmbp_rs._core import InvalidInputError
from rmbp_rs.io import publish_mode
from rmbp_rs.sequence import _FRAME_FILE, _INTRINSICS_FILE, FrameRange, RGBDSequence, check_rigid, _open3d

__all__ = [
    "Fragment",
    "build_fragment",
    "build_fragments",
    "default_cache_dir",
    "fragment_cache_path",
    "fragment_ground_truth",
    "fragment_overlap",
    "load_fragment",
    "save_fragment",
]

_log = logging.getLogger(__name__)

_MANIFEST_FORMAT = "rmbp_rs.fragment"
_MANIFEST_VERSION = 1
# Bump when fusion changes in a way that changes the points: old cache entries then stop matching.
_CACHE_VERSION = "fusion-v2"
# Open3D's defaults, fixed here so they are part of the cache key: 16^3 voxels per block, a
# truncation of 8 voxels (8 cm at 1 cm voxels, the usual 3DMatch-like setting), and surface points
# kept where more than 3 observations were fused (drops few-frame sensor noise; see `_fuse`).
_BLOCK_RESOLUTION = 16
_TRUNC_VOXEL_MULTIPLIER = 8.0
_WEIGHT_THRESHOLD = 3.0


def _flag(name: str, value: Any) -> bool:
    """`value` if it is a bool (a string such as 'no' would otherwise be true)."""
    if not isinstance(value, (bool, np.bool_)):
        raise InvalidInputError(f"{name}: expected True or False, got {value!r}")
    return bool(value)


def _folder(name: str, value: Any) -> Path:
    """`value` as a Path, if it is a non-empty path."""
    if not isinstance(value, (str, os.PathLike)) or not str(value):
        raise InvalidInputError(f"{name}: expected a folder path, got {value!r}")
    return Path(value)


def _matrix(name: str, value: Any, shape: tuple[int, ...]) -> NDArray[np.float64]:
    try:
        array = np.array(value, dtype=np.float64, copy=True)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name}: expected numbers of shape {shape}, got {type(value).__name__} {str(value)[:80]}") from None
    if array.shape != shape:
        raise InvalidInputError(f"{name}: expected shape {shape}, got {array.shape}")
    if not np.isfinite(array).all():
        raise InvalidInputError(f"{name}: holds a non-finite value")
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class Fragment:
    """A fused point cloud in its first frame's camera coordinates, with the views it came from.

    Arrays are read-only. `T_first_camera[k]` maps camera k's coordinates into the fragment's
    (`T_first_camera[0]` is the identity); `T_world_fragment` is the first frame's camera-to-world
    pose. Points are in metres.
    """

    points: NDArray[np.float64]
    """(N, 3) float64 points, fragment (first camera) coordinates."""
    colors: NDArray[np.float64] | None
    """(N, 3) float64 RGB in [0, 1], or None when fused without colour."""
    sequence_dir: Path
    """The RGB-D sequence folder the fragment was fused from."""
    frame_ids: tuple[int, ...]
    """The fused frames, in order."""
    intrinsics: NDArray[np.float64]
    """(3, 3) pinhole K of the depth camera."""
    T_first_camera: NDArray[np.float64]
    """(F, 4, 4) pose of each frame's camera in the fragment's frame."""
    T_world_fragment: NDArray[np.float64]
    """(4, 4) the fragment's (first camera's) pose in the sequence's world frame."""
    voxel_size: float
    """TSDF voxel edge, metres."""
    depth_scale: float
    """Depth-image units per metre of the sequence."""
    depth_max: float
    """Depth beyond which measurements were not fused, metres."""

    def __post_init__(self) -> None:
        shape = np.shape(self.points)
        if len(shape) != 2 or shape[1] != 3:
            raise InvalidInputError(f"points: expected shape (N, 3), got {shape}")
        points = _matrix("points", self.points, shape)
        object.__setattr__(self, "points", points)
        if self.colors is not None:
            colors = _matrix("colors", self.colors, points.shape)
            if colors.size and (colors.min() < 0 or colors.max() > 1):
                raise InvalidInputError(f"colors: values must lie in [0, 1], got [{colors.min()}, {colors.max()}]")
            object.__setattr__(self, "colors", colors)
        if len(points) == 0:
            raise InvalidInputError("points: a fragment needs at least one point, got shape (0, 3)")
        if not isinstance(self.sequence_dir, (str, os.PathLike)):
            raise InvalidInputError(f"sequence_dir: expected a folder path, got {type(self.sequence_dir).__name__}")
        object.__setattr__(self, "sequence_dir", Path(self.sequence_dir))
        # Whole frame numbers only: a string ("01234") or 0.5 would otherwise be read as frames.
        if isinstance(self.frame_ids, (str, bytes)) or not hasattr(self.frame_ids, "__iter__"):
            raise InvalidInputError(f"frame_ids: expected a sequence of frame numbers, got {self.frame_ids!r}")
        given = tuple(self.frame_ids)  # read once: an iterator would be spent by a second pass
        if not all(isinstance(f, (int, np.integer)) and not isinstance(f, bool) for f in given):
            raise InvalidInputError(f"frame_ids: expected whole frame numbers, got {[str(f) for f in given[:10]]}")
        frame_ids = tuple(int(f) for f in given)
        if not frame_ids:
            raise InvalidInputError("frame_ids: a fragment needs at least one frame, got ()")
        object.__setattr__(self, "frame_ids", frame_ids)
        intrinsics = _matrix("intrinsics", self.intrinsics, (3, 3))
        if intrinsics[0, 0] <= 0 or intrinsics[1, 1] <= 0:
            raise InvalidInputError(f"intrinsics: focal lengths must be > 0, got fx {intrinsics[0, 0]}, fy {intrinsics[1, 1]}")
        object.__setattr__(self, "intrinsics", intrinsics)
        poses = _matrix("T_first_camera", self.T_first_camera, (len(frame_ids), 4, 4))
        for k, T in enumerate(poses):
            check_rigid(f"T_first_camera[{k}]", T)
        object.__setattr__(self, "T_first_camera", poses)
        T_world = _matrix("T_world_fragment", self.T_world_fragment, (4, 4))
        check_rigid("T_world_fragment", T_world)
        object.__setattr__(self, "T_world_fragment", T_world)
        for name in ("voxel_size", "depth_scale", "depth_max"):
            value = float(getattr(self, name))
            if not math.isfinite(value) or value <= 0:
                raise InvalidInputError(f"{name}: expected a positive number, got {getattr(self, name)!r}")
            object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def __repr__(self) -> str:
        return (
            f"Fragment({len(self)} points, frames {self.frame_ids[0]}..{self.frame_ids[-1]} of "
            f"{str(self.sequence_dir)!r}, voxel_size={self.voxel_size})"
        )

    @property
    def T_world_camera(self) -> NDArray[np.float64]:
        """(F, 4, 4) each frame's camera-to-world pose (`T_world_fragment @ T_first_camera[k]`)."""
        return np.einsum("ij,fjk->fik", self.T_world_fragment, self.T_first_camera)

    def to_open3d(self) -> Any:
        """The points (and colours) as an `open3d.geometry.PointCloud`."""
        o3d = _open3d()

        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(self.points, dtype=np.float64, order="C")))
        if self.colors is not None:
            cloud.colors = o3d.utility.Vector3dVector(np.array(self.colors, dtype=np.float64, order="C"))
        return cloud


def _inverse(T: NDArray[np.float64]) -> NDArray[np.float64]:
    # The true inverse, not [R^T | -R^T t]: 7-Scenes rotations are off orthonormal by up to 4e-4,
    # and only the true inverse keeps T_world_fragment @ T_first_camera[k] == T_world_camera_k.
    return np.asarray(np.linalg.inv(T), dtype=np.float64)


def fragment_ground_truth(a: Fragment, b: Fragment) -> NDArray[np.float64]:
    """`T_a_b`, the (4, 4) transform mapping b's points into a's frame, from the camera poses.

    Both fragments must come from the same sequence (one world frame)."""
    if Path(a.sequence_dir) != Path(b.sequence_dir):
        raise InvalidInputError(
            f"b: fragments of different sequences have no common ground truth: "
            f"{str(a.sequence_dir)!r} vs {str(b.sequence_dir)!r}"
        )
    return _inverse(a.T_world_fragment) @ b.T_world_fragment


def _fraction_within(query: NDArray[np.float64], reference: NDArray[np.float64], distance: float) -> float:
    o3d = _open3d()

    if len(query) == 0 or len(reference) == 0:
        return 0.0
    q = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(query, dtype=np.float64, order="C")))
    r = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(reference, dtype=np.float64, order="C")))
    # Nearest-neighbour distance of each query point (Open3D KD-tree, parallel).
    nearest = np.asarray(q.compute_point_cloud_distance(r))
    return float(np.mean(nearest <= distance))


def fragment_overlap(
    a: Fragment,
    b: Fragment,
    *,
    distance: float = 0.05,
    direction: Literal["max", "min", "a_in_b", "b_in_a"] = "max",
) -> float:
    """The overlap of two fragments of one sequence under the ground-truth poses, in [0, 1].

    With b mapped into a's frame by `fragment_ground_truth(a, b)`, `"b_in_a"` is the fraction of
    b's points that have a point of a within `distance` metres, `"a_in_b"` the same for a's points,
    `"max"` (the default) the larger of the two, which is (nearly always) the overlap as a
    fraction of the smaller fragment: a small fragment lying entirely inside a large one overlaps
    it 100%; `"min"` the smaller, the stricter reading. The 3DMatch protocol evaluates pairs whose
    overlap exceeds 0.3; on 7-Scenes redkitchen frames 600-999 (8 fragments of 50 frames) 19 pairs
    pass with `"max"` and 17 with `"min"`.
    """
    if isinstance(distance, bool) or not isinstance(distance, (int, float)) or not distance > 0 or not math.isfinite(distance):
        raise InvalidInputError(f"distance: expected a positive number of metres, got {distance!r}")
    if direction not in ("max", "min", "a_in_b", "b_in_a"):
        raise InvalidInputError(f"direction: expected 'max', 'min', 'a_in_b' or 'b_in_a', got {direction!r}")
    T_a_b = fragment_ground_truth(a, b)
    points_b_in_a = b.points @ T_a_b[:3, :3].T + T_a_b[:3, 3]
    if direction == "b_in_a":
        return _fraction_within(points_b_in_a, a.points, float(distance))
    if direction == "a_in_b":
        return _fraction_within(a.points, points_b_in_a, float(distance))
    both = (
        _fraction_within(points_b_in_a, a.points, float(distance)),
        _fraction_within(a.points, points_b_in_a, float(distance)),
    )
    return max(both) if direction == "max" else min(both)


# --- saving and loading ---------------------------------------------------------------------------


def _split_path(path: str | os.PathLike[str]) -> tuple[Path, Path]:
    """(NAME.ply, NAME.json) for NAME, NAME.ply or NAME.json."""
    if not isinstance(path, (str, os.PathLike)) or not str(path):
        raise InvalidInputError(f"path: expected a fragment file path, got {path!r}")
    path = Path(path)
    base = path.parent / path.stem if path.suffix in (".ply", ".json") else path
    return base.parent / (base.name + ".ply"), base.parent / (base.name + ".json")


def _is_sequence_input(path: Path, sequence_dir: Path) -> bool:
    """Whether `path` is (or links to) one of the sequence's own files."""
    if not path.exists():
        return False
    resolved = path.resolve()
    try:
        same_dir = resolved.parent.samefile(sequence_dir)
    except OSError:
        return False
    return same_dir and (_FRAME_FILE.match(resolved.name) is not None or resolved.name == _INTRINSICS_FILE)


def _replace_atomically(temporary: Path, target: Path) -> None:
    try:
        publish_mode(temporary)
        os.replace(temporary, target)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def _points_digest(points: NDArray[np.float64]) -> str:
    # The PLY stores doubles, so the loaded points hash the same; a truncated PLY can read back
    # with the right count (Open3D fills the rest), which only a digest catches.
    return hashlib.sha256(np.ascontiguousarray(points, dtype="<f8").tobytes()).hexdigest()


def save_fragment(fragment: Fragment, path: str | os.PathLike[str]) -> Path:
    """Writes `fragment` as `NAME.ply` (binary) and `NAME.json` (manifest); returns the .ply path.

    `path` is NAME, NAME.ply or NAME.json; its folder must exist. Each file is written to a
    temporary name and renamed, the manifest last; a sequence's own files are never replaced.
    """
    o3d = _open3d()

    if not isinstance(fragment, Fragment):
        raise InvalidInputError(f"fragment: expected a Fragment, got {type(fragment).__name__}")
    ply_path, manifest_path = _split_path(path)
    directory = ply_path.parent
    if not directory.is_dir():
        raise InvalidInputError(f"path: directory {str(directory)!r} does not exist")
    for target in (ply_path, manifest_path):
        if _is_sequence_input(target, fragment.sequence_dir):
            raise InvalidInputError(f"path: {str(target)!r} is an input file of the sequence; refusing to overwrite it")

    # Open3D picks the writer from the suffix, so the temporary name ends in .ply too.
    handle, temporary_name = tempfile.mkstemp(prefix=f".{ply_path.name}.", suffix=".tmp.ply", dir=directory)
    os.close(handle)
    temporary = Path(temporary_name)
    try:
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            written = o3d.io.write_point_cloud(str(temporary), fragment.to_open3d(), write_ascii=False)
        if not written:
            raise InvalidInputError(f"path: Open3D could not write {str(ply_path)!r}")
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    _replace_atomically(temporary, ply_path)

    manifest = {
        "format": _MANIFEST_FORMAT,
        "version": _MANIFEST_VERSION,
        "ply": ply_path.name,
        "point_count": len(fragment),
        "has_colors": fragment.colors is not None,
        "sequence_dir": str(fragment.sequence_dir),
        "frame_ids": list(fragment.frame_ids),
        "intrinsics": fragment.intrinsics.tolist(),
        "T_world_fragment": fragment.T_world_fragment.tolist(),
        "T_first_camera": fragment.T_first_camera.tolist(),
        "points_sha256": _points_digest(fragment.points),
        "voxel_size": fragment.voxel_size,
        "depth_scale": fragment.depth_scale,
        "depth_max": fragment.depth_max,
    }
    handle, temporary_name = tempfile.mkstemp(prefix=f".{manifest_path.name}.", suffix=".tmp", dir=directory)
    temporary = Path(temporary_name)
    try:
        with os.fdopen(handle, "w", encoding="utf-8") as stream:
            json.dump(manifest, stream, indent=1)
            stream.write("\n")
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    _replace_atomically(temporary, manifest_path)
    return ply_path


def load_fragment(path: str | os.PathLike[str]) -> Fragment:
    """Reads a fragment written by `save_fragment`; `path` is NAME, NAME.ply or NAME.json.

    Raises InvalidInputError naming the file when the manifest or the PLY is missing, unreadable,
    or the two disagree (point count, colours)."""
    o3d = _open3d()

    _, manifest_path = _split_path(path)
    if not manifest_path.is_file():
        raise InvalidInputError(f"path: no fragment manifest {str(manifest_path)!r}")
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InvalidInputError(f"path: fragment manifest {str(manifest_path)!r} is not readable JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != _MANIFEST_FORMAT:
        raise InvalidInputError(f"path: {str(manifest_path)!r} is not a fragment manifest (format {_MANIFEST_FORMAT!r})")
    if manifest.get("version") != _MANIFEST_VERSION:
        raise InvalidInputError(
            f"path: fragment manifest {str(manifest_path)!r} has version {manifest.get('version')!r}, "
            f"this library reads version {_MANIFEST_VERSION}"
        )
    required = (
        "ply", "point_count", "has_colors", "sequence_dir", "frame_ids", "intrinsics",
        "T_world_fragment", "T_first_camera", "points_sha256", "voxel_size", "depth_scale", "depth_max",
    )  # fmt: skip
    missing = [key for key in required if key not in manifest]
    if missing:
        raise InvalidInputError(f"path: fragment manifest {str(manifest_path)!r} lacks {missing}")
    ply_name = manifest["ply"]
    if not isinstance(ply_name, str) or Path(ply_name).name != ply_name:
        raise InvalidInputError(f"path: manifest {str(manifest_path)!r} names an invalid PLY file {ply_name!r}")
    ply_path = manifest_path.parent / ply_name
    if not ply_path.is_file():
        raise InvalidInputError(f"path: fragment point cloud {str(ply_path)!r} is missing (named by {str(manifest_path)!r})")
    # A truncated PLY reads with its missing points as zeros: the header check names it; other
    # corruption is caught by the point count and the digest below.
    from rmbp_rs._cloud_files import check_cloud_file

    check_cloud_file(ply_path, "path", format="ply")
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        cloud = o3d.io.read_point_cloud(str(ply_path), format="ply")
    points = np.asarray(cloud.points, dtype=np.float64)
    if points.shape[0] != manifest["point_count"]:
        raise InvalidInputError(
            f"path: fragment point cloud {str(ply_path)!r} holds {points.shape[0]} points, its manifest "
            f"{str(manifest_path)!r} says {manifest['point_count']!r} (corrupt or replaced file)"
        )
    if _points_digest(points) != manifest["points_sha256"]:
        raise InvalidInputError(
            f"path: fragment point cloud {str(ply_path)!r} does not match the points_sha256 of its manifest "
            f"{str(manifest_path)!r} (corrupt or replaced file)"
        )
    colors: NDArray[np.float64] | None = None
    if manifest["has_colors"]:
        if not cloud.has_colors():
            raise InvalidInputError(f"path: fragment point cloud {str(ply_path)!r} has no colours, its manifest says it has")
        colors = np.asarray(cloud.colors, dtype=np.float64)
    try:
        return Fragment(
            points=points,
            colors=colors,
            sequence_dir=Path(manifest["sequence_dir"]),
            frame_ids=tuple(manifest["frame_ids"]),
            intrinsics=np.asarray(manifest["intrinsics"], dtype=np.float64),
            T_first_camera=np.asarray(manifest["T_first_camera"], dtype=np.float64),
            T_world_fragment=np.asarray(manifest["T_world_fragment"], dtype=np.float64),
            voxel_size=manifest["voxel_size"],
            depth_scale=manifest["depth_scale"],
            depth_max=manifest["depth_max"],
        )
    except (InvalidInputError, TypeError, ValueError) as exc:
        raise InvalidInputError(f"path: fragment manifest {str(manifest_path)!r} is invalid: {exc}") from None


# --- progress ---------------------------------------------------------------------------------


class _Progress:
    """tqdm on stderr when it is installed, else a plain textual bar; silent when disabled."""

    def __init__(self, total: int, description: str, enabled: bool) -> None:
        self._total = total
        self._description = description
        self._enabled = enabled
        self._done = 0
        self._start = time.monotonic()
        self._last_print = -math.inf
        self._bar: Any = None
        if not enabled:
            return
        try:
            from tqdm import tqdm
        except ImportError:
            return
        self._bar = tqdm(total=total, desc=description, file=sys.stderr, unit="frame" if "frame" in description else "it")

    def update(self, count: int = 1) -> None:
        self._done += count
        if not self._enabled:
            return
        if self._bar is not None:
            self._bar.update(count)
            return
        now = time.monotonic()
        # At most about one line a second when stderr is a file or a pipe (logs stay short).
        if self._done < self._total and now - self._last_print < 1.0:
            return
        self._last_print = now
        width = 30
        filled = width * self._done // max(self._total, 1)
        line = (
            f"{self._description}: [{'#' * filled}{'.' * (width - filled)}] "
            f"{self._done}/{self._total} {now - self._start:.1f}s"
        )
        end = "\n" if self._done >= self._total or not sys.stderr.isatty() else ""
        sys.stderr.write(("\r" if sys.stderr.isatty() else "") + line + end)
        sys.stderr.flush()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


# --- building ---------------------------------------------------------------------------------


def default_cache_dir() -> Path:
    """`$RMBP_CACHE/fragments`, else `$XDG_CACHE_HOME/rmbp_rs/fragments`, else `~/.cache/rmbp_rs/fragments`."""
    if os.environ.get("RMBP_CACHE"):
        return Path(os.environ["RMBP_CACHE"]) / "fragments"
    if os.environ.get("XDG_CACHE_HOME"):
        return Path(os.environ["XDG_CACHE_HOME"]) / "rmbp_rs" / "fragments"
    return Path.home() / ".cache" / "rmbp_rs" / "fragments"


@dataclass(frozen=True)
class _Params:
    voxel_size: float
    depth_max: float
    integrate_color: bool


def _positive(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InvalidInputError(f"{name}: expected a positive number, got {value!r}")
    if not math.isfinite(float(value)) or float(value) <= 0:
        raise InvalidInputError(f"{name}: expected a positive number, got {value!r}")
    return float(value)


def _open_sequence(sequence: RGBDSequence | str | os.PathLike[str], depth_scale: float | None) -> RGBDSequence:
    if isinstance(sequence, RGBDSequence):
        if depth_scale is not None and float(depth_scale) != sequence.depth_scale:
            raise InvalidInputError(
                f"depth_scale: {depth_scale!r} differs from the sequence's own depth_scale {sequence.depth_scale!r}; "
                "open the sequence with the scale you want"
            )
        return sequence
    if not isinstance(sequence, (str, os.PathLike)):
        raise InvalidInputError(f"sequence: expected an RGBDSequence or a folder path, got {type(sequence).__name__}")
    return RGBDSequence.open(sequence, depth_scale=1000.0 if depth_scale is None else depth_scale)


def _input_files(sequence: RGBDSequence, frame_ids: tuple[int, ...], integrate_color: bool) -> list[Path]:
    files = [sequence.intrinsics_path]
    for frame_id in frame_ids:
        files.append(sequence.depth_path(frame_id))
        files.append(sequence.pose_path(frame_id))
        if integrate_color:
            color = sequence.color_path(frame_id)
            if color is None:
                raise InvalidInputError(
                    f"integrate_color: frame {frame_id} of {str(sequence.folder)!r} has no colour image; "
                    "fuse depth only (integrate_color=False)"
                )
            files.append(color)
    return files


def _cache_base(sequence: RGBDSequence, frame_ids: tuple[int, ...], params: _Params, cache_dir: Path) -> Path:
    o3d = _open3d()

    # Sizes and modification times stand in for the file contents: hashing 50 images would cost
    # about as much as a load, and a rewritten frame changes its mtime.
    stamps = []
    for path in _input_files(sequence, frame_ids, params.integrate_color):
        stat = path.stat()
        stamps.append([path.name, stat.st_size, stat.st_mtime_ns])
    key = {
        "cache": _CACHE_VERSION,
        "open3d": o3d.__version__,
        "sequence": str(sequence.folder),
        "frame_ids": list(frame_ids),
        "depth_scale": sequence.depth_scale,
        "intrinsics": sequence.intrinsics.tolist(),
        "voxel_size": params.voxel_size,
        "depth_max": params.depth_max,
        "integrate_color": params.integrate_color,
        "block_resolution": _BLOCK_RESOLUTION,
        "trunc_voxel_multiplier": _TRUNC_VOXEL_MULTIPLIER,
        "weight_threshold": _WEIGHT_THRESHOLD,
        "files": stamps,
    }
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode("utf-8")).hexdigest()[:24]
    return cache_dir / f"{sequence.folder.name}_{frame_ids[0]}-{frame_ids[-1]}_{digest}"


def fragment_cache_path(
    sequence: RGBDSequence | str | os.PathLike[str],
    frames: FrameRange,
    *,
    voxel_size: float = 0.01,
    depth_max: float = 3.0,
    integrate_color: bool = False,
    depth_scale: float | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
) -> Path:
    """The `.ply` path under which `build_fragment` with these arguments caches its fragment
    (whether or not it exists yet); the manifest sits beside it as `.json`."""
    seq = _open_sequence(sequence, depth_scale)
    params = _Params(_positive("voxel_size", voxel_size), _positive("depth_max", depth_max), _flag("integrate_color", integrate_color))
    directory = default_cache_dir() if cache_dir is None else _folder("cache_dir", cache_dir)
    base = _cache_base(seq, seq.select(frames), params, directory)
    return base.parent / (base.name + ".ply")


def _fuse(
    sequence: RGBDSequence,
    frame_ids: tuple[int, ...],
    T_first_camera: NDArray[np.float64],
    params: _Params,
    block_count: int,
    progress: bool,
) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
    """TSDF fusion of the frames in the first camera's coordinates: (points, colours or None)."""
    o3d = _open3d()
    o3c = o3d.core

    device = o3c.Device("CPU:0")
    if params.integrate_color:
        grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=((1), (1), (3)),
            voxel_size=params.voxel_size,
            block_resolution=_BLOCK_RESOLUTION,
            block_count=block_count,
            device=device,
        )
    else:
        grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight"),
            attr_dtypes=(o3c.float32, o3c.float32),
            attr_channels=((1), (1)),
            voxel_size=params.voxel_size,
            block_resolution=_BLOCK_RESOLUTION,
            block_count=block_count,
            device=device,
        )
    K = o3c.Tensor(np.ascontiguousarray(sequence.intrinsics), o3c.float64)
    scale = sequence.depth_scale
    shape: tuple[int, ...] | None = None
    integrated = 0
    bar = _Progress(len(frame_ids), f"fusing frames {frame_ids[0]}..{frame_ids[-1]}", progress)
    try:
        for frame_id, T in zip(frame_ids, T_first_camera):
            raw = sequence.depth_raw(frame_id)
            if shape is None:
                shape = raw.shape
            elif raw.shape != shape:
                raise InvalidInputError(
                    f"depth: {str(sequence.depth_path(frame_id))!r} is {raw.shape[1]}x{raw.shape[0]}, "
                    f"frame {frame_ids[0]}'s depth is {shape[1]}x{shape[0]}"
                )
            if not np.any((raw > 0) & (raw <= params.depth_max * scale)):
                # No depth within range (a sensor dropout, or a depth_max below the scene): the frame
                # adds nothing, and Open3D would abort on it ("No block is touched").
                bar.update()
                continue
            depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(raw)))
            # Open3D's extrinsic maps the volume's frame (here: the first camera) into the camera.
            extrinsic = o3c.Tensor(_inverse(T), o3c.float64)
            blocks = grid.compute_unique_block_coordinates(
                depth, K, extrinsic, scale, params.depth_max, _TRUNC_VOXEL_MULTIPLIER
            )
            if params.integrate_color:
                color = sequence.color(frame_id)
                if color.shape[:2] != raw.shape:
                    raise InvalidInputError(
                        f"color: {str(sequence.color_path(frame_id))!r} is {color.shape[1]}x{color.shape[0]}, "
                        f"its depth image is {raw.shape[1]}x{raw.shape[0]}"
                    )
                image = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(color)))
                grid.integrate(blocks, depth, image, K, K, extrinsic, scale, params.depth_max, _TRUNC_VOXEL_MULTIPLIER)
            else:
                grid.integrate(blocks, depth, K, extrinsic, scale, params.depth_max, _TRUNC_VOXEL_MULTIPLIER)
            integrated += 1
            bar.update()
    finally:
        bar.close()
    # Open3D keeps voxels whose weight is strictly above the threshold, so a fragment of F fused
    # frames can use at most F - 1 (F counts the frames with depth in range).
    threshold = min(_WEIGHT_THRESHOLD, float(max(integrated, 1) - 1))
    try:
        cloud = grid.extract_point_cloud(weight_threshold=threshold)
    except RuntimeError:
        # open3d 0.20 raises (SetPointColors on a shape-{0} tensor) instead of returning an empty cloud.
        cloud = None
    if cloud is None or cloud.is_empty():
        return np.zeros((0, 3)), (np.zeros((0, 3)) if params.integrate_color else None)
    points = cloud.point.positions.numpy().astype(np.float64)
    # The voxel-block hash map hands its surface points out in an order that changes from run to
    # run (its threads fill it), though the points are the same; sorted, the same frames give the
    # same array, and everything downstream (voxel averages, keypoints, matches) the same result.
    order = np.lexsort((points[:, 2], points[:, 1], points[:, 0]))
    points = points[order]
    colors = None
    if params.integrate_color:
        # Quantised to 8 bits now, as the PLY stores them, so a saved fragment loads back equal.
        colors = np.rint(np.clip(cloud.point.colors.numpy().astype(np.float64)[order], 0.0, 1.0) * 255.0) / 255.0
    return points, colors


def build_fragment(
    sequence: RGBDSequence | str | os.PathLike[str],
    frames: FrameRange,
    *,
    voxel_size: float = 0.01,
    depth_max: float = 3.0,
    integrate_color: bool = False,
    depth_scale: float | None = None,
    block_count: int = 4096,
    cache: bool = True,
    cache_dir: str | os.PathLike[str] | None = None,
    progress: bool = False,
) -> Fragment:
    """Fuses the frames of `sequence` in `frames` (a `range` of frame ids, or `(start, stop)`,
    stop exclusive) into one fragment, by TSDF fusion in the first frame's camera coordinates.

    `voxel_size` (metres) is the TSDF voxel; depths above `depth_max` metres are not fused.
    `integrate_color` also fuses the colour images (about 60% slower; 7-Scenes colour is a few
    pixels off the depth, so the colours are slightly misplaced near edges). `depth_scale` is used
    when `sequence` is a path (default 1000). `block_count` is the voxel-block hash map's initial
    capacity (it grows on the CPU). With `cache`, the fragment is looked up in and stored to
    `cache_dir` (default `default_cache_dir()`); `progress` shows a per-frame bar on stderr.
    """
    seq = _open_sequence(sequence, depth_scale)
    params = _Params(_positive("voxel_size", voxel_size), _positive("depth_max", depth_max), _flag("integrate_color", integrate_color))
    if isinstance(block_count, bool) or not isinstance(block_count, (int, np.integer)) or block_count <= 0:
        raise InvalidInputError(f"block_count: expected a positive integer, got {block_count!r}")
    frame_ids = seq.select(frames)
    # Every pose is read (and checked) before the slow fusion starts.
    T_world = np.stack([seq.pose(frame_id) for frame_id in frame_ids])
    T_world_first = T_world[0]
    T_first_camera = np.einsum("ij,fjk->fik", _inverse(T_world_first), T_world)
    T_first_camera[0] = np.eye(4)

    cache_base: Path | None = None
    if cache:
        directory = default_cache_dir() if cache_dir is None else _folder("cache_dir", cache_dir)
        cache_base = _cache_base(seq, frame_ids, params, directory)
        if (cache_base.parent / (cache_base.name + ".json")).is_file():
            try:
                fragment = load_fragment(cache_base)
            except InvalidInputError as exc:
                _log.warning("fragment cache entry %s is unusable (%s); rebuilding it", cache_base, exc)
            else:
                _log.info("fragment cache hit: %s", cache_base)
                return fragment

    started = time.perf_counter()
    points, colors = _fuse(seq, frame_ids, T_first_camera, params, int(block_count), progress)
    if len(points) == 0:
        raise InvalidInputError(
            f"frames: fusing frames {frame_ids[0]}..{frame_ids[-1]} of {str(seq.folder)!r} gave no points "
            f"(depth_scale {seq.depth_scale}, depth_max {params.depth_max} m: are depths in range?)"
        )
    fragment = Fragment(
        points=points,
        colors=colors,
        sequence_dir=seq.folder,
        frame_ids=frame_ids,
        intrinsics=seq.intrinsics,
        T_first_camera=T_first_camera,
        T_world_fragment=T_world_first,
        voxel_size=params.voxel_size,
        depth_scale=seq.depth_scale,
        depth_max=params.depth_max,
    )
    _log.info("fused %d frames into %d points in %.1f s", len(frame_ids), len(points), time.perf_counter() - started)
    if cache_base is not None:
        try:
            cache_base.parent.mkdir(parents=True, exist_ok=True)
            save_fragment(fragment, cache_base)
        except OSError as exc:
            # A read-only or full cache must not cost the user the fragment just built.
            _log.warning("could not store fragment in cache %s: %s", cache_base, exc)
    return fragment


def build_fragments(
    sequence_dir: RGBDSequence | str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    *,
    frames_per_fragment: int = 50,
    start: int | None = None,
    stop: int | None = None,
    voxel_size: float = 0.01,
    depth_max: float = 3.0,
    integrate_color: bool = False,
    depth_scale: float | None = None,
    cache: bool = True,
    cache_dir: str | os.PathLike[str] | None = None,
    progress: bool = True,
) -> list[Path]:
    """Cuts the sequence's frames with ids in [start, stop) into runs of `frames_per_fragment`
    consecutive frames, fuses each (see `build_fragment`) and saves it as
    `out_dir/fragment_000.ply` + `.json`, ...; returns the .ply paths in order.

    A last run shorter than `frames_per_fragment` is left out, so every fragment covers the same
    number of frames (as in 3DMatch). `out_dir` is created if needed. `progress` shows a
    per-fragment bar on stderr (tqdm when installed).
    """
    seq = _open_sequence(sequence_dir, depth_scale)
    if isinstance(frames_per_fragment, bool) or not isinstance(frames_per_fragment, (int, np.integer)) or frames_per_fragment <= 0:
        raise InvalidInputError(f"frames_per_fragment: expected a positive integer, got {frames_per_fragment!r}")
    ids = seq.frame_ids
    first = ids[0] if start is None else start
    end = ids[-1] + 1 if stop is None else stop
    selected = list(seq.select((first, end)))
    runs = [
        selected[i : i + frames_per_fragment]
        for i in range(0, len(selected) - frames_per_fragment + 1, frames_per_fragment)
    ]
    if not runs:
        raise InvalidInputError(
            f"frames_per_fragment: {frames_per_fragment} is more than the {len(selected)} frames in [{first}, {end})"
        )
    out = _folder("out_dir", out_dir)
    if out.exists() and not out.is_dir():
        raise InvalidInputError(f"out_dir: {str(out)!r} is not a directory")
    # The fragments are never written among the frames they are made of.
    try:
        out.resolve().relative_to(seq.folder.resolve())
    except ValueError:
        pass
    else:
        raise InvalidInputError(f"out_dir: {str(out)!r} lies inside the sequence folder {str(seq.folder)!r}; refusing to write into an input")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InvalidInputError(f"out_dir: cannot create {str(out)!r} ({exc.strerror or exc})") from None
    paths = []
    bar = _Progress(len(runs), f"fragments of {seq.folder.name}", progress)
    try:
        for index, run in enumerate(runs):
            # A run is consecutive in the sequence's own id list, so (first, last + 1) selects it
            # exactly even where ids have gaps.
            fragment = build_fragment(
                seq,
                (run[0], run[-1] + 1),
                voxel_size=voxel_size,
                depth_max=depth_max,
                integrate_color=integrate_color,
                cache=cache,
                cache_dir=cache_dir,
            )
            paths.append(save_fragment(fragment, out / f"fragment_{index:03d}"))
            bar.update()
    finally:
        bar.close()
    return paths
