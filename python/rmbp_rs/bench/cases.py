"""The harness's inputs: fragment pairs from RGB-D sequences and 3DMatch-layout folders, their
ground truth and overlap, and the features every method shares, prepared once and cached.

A data spec is `DIR:A:B` (an RGB-D sequence folder, frames A..B-1 cut into 50-frame fragments with
`build_fragment`) or `DIR` (a 3DMatch benchmark folder: `cloud_bin_*.ply` + `gt.log`). Pairs are
named `DATASET/SOURCE->TARGET`; a pair's prepared inputs (downsampled clouds, keypoints, FPFH
descriptors, putative matches and their ground-truth labels) are written to
`OUT/cache/pairs/NAME.npz` by the main process, so that workers (processes or Ray tasks) only read.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import os
import re
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Iterable

import numpy as np
from numpy.typing import NDArray

from rmbp_rs._core import InvalidInputError
from rmbp_rs.stress import transform_points

__all__ = [
    "DEFAULT_DATA",
    "LABEL_DISTANCE",
    "NO_OVERLAP_SPLIT",
    "PairSpec",
    "PreparedPair",
    "discover_pairs",
    "load_prepared",
    "prepare_pair",
    "source_rows",
    "training_frames_used",
]

# The harness's default data: 7-Scenes redkitchen frames 600-999 (frames 0-599 are MVDesc's
# training data and are never evaluated by default) and the 3DMatch redkitchen fragments.
DEFAULT_DATA = ("7scenes-redkitchen:600:1000", "3dmatch-redkitchen")
# A putative match is a true match when the ground truth puts its two points this close (the
# field's 0.1 m for 3DMatch-scale data; feature-match recall and inlier ratios use it too).
LABEL_DISTANCE = 0.1
# Ground-truth correspondences for the registration RMSE: source points with a target point this
# close under the truth (as `rmbp_rs.evaluation.correspondence_rmse`), at most this many, seeded.
GT_CORRESPONDENCE_DISTANCE = 0.05
GT_CORRESPONDENCE_MAX = 20_000
FRAMES_PER_FRAGMENT = 50
MIN_OVERLAP = 0.1
HIGH_OVERLAP = 0.3
# Pairs that share no surface, for the verdict (registration suite only): the source cut to its
# points farther than APART_DISTANCE from the target under the truth, where at least
# APART_MIN_POINTS remain. No pose is right then, so every `converged=True` is a wrong pose
# reported as converged. 0.3 m lies beyond both success tests' bounds (RMSE 0.2 m, TE 0.3 m);
# 3,000 points are about 1,000 keypoints at the 5 cm voxel, a cloud a user would try to register.
NO_OVERLAP_SPLIT = "NoOverlap"
APART_DISTANCE = 0.3
APART_MIN_POINTS = 3000
# 7-Scenes redkitchen frames reserved for MVDesc training.
TRAINING_SEQUENCE, TRAINING_FRAMES = "7scenes-redkitchen", range(0, 600)


@dataclass(frozen=True)
class PairSpec:
    """One registration pair: `source` is registered into `target`'s frame.

    `kind` is `"sequence"` (ids are first frames of 50-frame fragments) or `"3dmatch"` (ids are
    `cloud_bin_ID.ply` numbers); `split` is `"3DMatch"` (overlap > 30%), `"3DLoMatch"` (10-30%) or
    `"NoOverlap"`; `apart`, when above 0, cuts the source to its points farther than that from the
    target under the truth (the `"NoOverlap"` pairs, named `... apart`, overlap 0).
    """

    name: str
    dataset: str
    kind: str
    folder: str
    source: int
    target: int
    overlap: float
    split: str
    T_target_source: tuple[tuple[float, ...], ...]
    apart: float = 0.0

    def truth(self) -> NDArray[np.float64]:
        return np.asarray(self.T_target_source, dtype=np.float64)


def _parse_spec(spec: str, data_root: Path) -> tuple[Path, tuple[int, int] | None]:
    """(folder, frames or None) of `DIR[:A:B]`; a bare name is looked up under `data_root`."""
    match = re.fullmatch(r"(.+?)(?::(\d+):(\d+))?", spec)
    assert match is not None
    folder = Path(match.group(1))
    if not folder.exists() and not folder.is_absolute() and (data_root / folder).exists():
        folder = data_root / folder
    if not folder.is_dir():
        raise InvalidInputError(f"--data: {spec!r} is not a folder (looked in . and {str(data_root)!r}; --data-root DIR or RMBP_DATA sets where names are looked up)")
    frames = (int(match.group(2)), int(match.group(3))) if match.group(2) is not None else None
    if frames is not None and frames[1] <= frames[0]:
        raise InvalidInputError(f"--data: frames A:B need A < B, got {spec!r}")
    return folder, frames


def _is_3dmatch(folder: Path) -> bool:
    return (folder / "gt.log").is_file() and any(folder.glob("cloud_bin_*.ply"))


def _split(overlap: float) -> str | None:
    if overlap > HIGH_OVERLAP:
        return "3DMatch"
    if overlap > MIN_OVERLAP:
        return "3DLoMatch"
    return None


def _overlap(points_source: NDArray[np.float64], points_target: NDArray[np.float64], T: NDArray[np.float64]) -> float:
    """The smaller of the two directions' fractions of points within 5 cm under the truth (the
    reading `fragment_overlap(direction="min")` uses)."""
    from rmbp_rs.fragments import _fraction_within

    moved = transform_points(T, points_source)
    return min(_fraction_within(moved, points_target, 0.05), _fraction_within(points_target, moved, 0.05))


def _apart_rows(points_source: NDArray[np.float64], points_target: NDArray[np.float64], T: NDArray[np.float64], distance: float) -> NDArray[np.bool_]:
    """Which source points lie farther than `distance` from every target point under `T`."""
    import open3d.core as o3c

    search = o3c.nns.NearestNeighborSearch(o3c.Tensor(np.ascontiguousarray(points_target, dtype=np.float64)))
    search.knn_index()
    _, squared = search.knn_search(o3c.Tensor(np.ascontiguousarray(transform_points(T, points_source))), 1)
    return np.asarray(squared.numpy().reshape(-1) > distance**2)


def _apart_pair(spec: PairSpec, points_source: NDArray[np.float64], points_target: NDArray[np.float64]) -> PairSpec | None:
    """The `NoOverlap` pair cut from `spec` (any overlap), or `None` when too few points stay."""
    kept = int(_apart_rows(points_source, points_target, spec.truth(), APART_DISTANCE).sum())
    if kept < APART_MIN_POINTS:
        return None
    return dataclasses.replace(spec, name=f"{spec.name} apart", overlap=0.0, split=NO_OVERLAP_SPLIT, apart=APART_DISTANCE)


@functools.lru_cache(maxsize=16)
def source_rows(spec: PairSpec, cache_dir: Path | None = None) -> NDArray[np.bool_] | None:
    """Which of the source fragment's full-resolution points the pair keeps (`None`: all)."""
    if spec.apart <= 0:
        return None
    points_source = fragment_points(spec.kind, spec.folder, spec.source, cache_dir)
    points_target = fragment_points(spec.kind, spec.folder, spec.target, cache_dir)
    return _apart_rows(points_source, points_target, spec.truth(), spec.apart)


def _fragment(folder: Path, first: int, cache_dir: Path | None) -> Any:
    from rmbp_rs.fragments import build_fragment

    return build_fragment(folder, (first, first + FRAMES_PER_FRAGMENT), cache_dir=cache_dir)


def _read_cloud(path: Path) -> NDArray[np.float64]:
    import open3d as o3d

    from rmbp_rs._cloud_files import check_cloud_file

    check_cloud_file(path, "--data")
    points = np.asarray(o3d.io.read_point_cloud(str(path)).points, dtype=np.float64)
    if len(points) == 0:
        raise InvalidInputError(f"--data: {str(path)!r} holds no points (empty or unreadable)")
    return points


def discover_pairs(specs: tuple[str, ...], *, data_root: Path, cache_dir: Path | None = None, cut_apart: bool = True) -> list[PairSpec]:
    """Every pair with ground-truth overlap above 10% in the given data, with its split, then (with
    `cut_apart`) the `NoOverlap` pairs cut from every pair of fragments (any overlap) of each dataset."""
    from rmbp_rs.fragments import fragment_ground_truth
    from rmbp_rs.pipeline import read_3dmatch_log

    pairs: list[PairSpec] = []
    for spec in specs:
        folder, frames = _parse_spec(spec, data_root)
        if _is_3dmatch(folder):
            if frames is not None:
                raise InvalidInputError(f"--data: {spec!r} is a 3DMatch folder; frames A:B apply to RGB-D sequences only")
            dataset = folder.name
            log = read_3dmatch_log(folder / "gt.log")
            clouds: dict[int, NDArray[np.float64]] = {}
            apart: list[PairSpec] = []
            for (i, j), T_i_j in sorted(log.items()):
                if not ((folder / f"cloud_bin_{i}.ply").is_file() and (folder / f"cloud_bin_{j}.ply").is_file()):
                    continue  # the log covers the whole scene; only the fragments present are pairs
                for k in (i, j):
                    if k not in clouds:
                        clouds[k] = _read_cloud(folder / f"cloud_bin_{k}.ply")
                overlap = _overlap(clouds[j], clouds[i], T_i_j)
                split = _split(overlap)
                pair = PairSpec(f"{dataset}/{j}->{i}", dataset, "3dmatch", str(folder), j, i, overlap, split or "", _tuple(T_i_j))
                if split is not None:
                    pairs.append(pair)
                apart.append(pair)
            if cut_apart:
                pairs += [p for p in (_apart_pair(s, clouds[s.source], clouds[s.target]) for s in apart) if p is not None]
            continue
        from rmbp_rs.sequence import RGBDSequence

        sequence = RGBDSequence.open(folder)
        ids = sequence.frame_ids
        start, stop = frames if frames is not None else (ids[0], ids[-1] + 1)
        dataset = f"{folder.name}:{start}:{stop}"
        firsts = list(range(start, stop - FRAMES_PER_FRAGMENT + 1, FRAMES_PER_FRAGMENT))
        if len(firsts) < 2:
            raise InvalidInputError(f"--data: {spec!r} gives fewer than two {FRAMES_PER_FRAGMENT}-frame fragments")
        fragments = {first: _fragment(folder, first, cache_dir) for first in firsts}
        apart = []  # every pair of fragments, cut apart below
        for a, b in itertools.combinations(firsts, 2):
            T_a_b = fragment_ground_truth(fragments[a], fragments[b])
            overlap = _overlap(np.asarray(fragments[b].points), np.asarray(fragments[a].points), T_a_b)
            split = _split(overlap)
            pair = PairSpec(f"{dataset}/{b}->{a}", dataset, "sequence", str(folder), b, a, overlap, split or "", _tuple(T_a_b))
            if split is not None:
                pairs.append(pair)
            apart.append(pair)
        if cut_apart:
            points = {first: np.asarray(fragment.points, dtype=np.float64) for first, fragment in fragments.items()}
            pairs += [p for p in (_apart_pair(s, points[s.source], points[s.target]) for s in apart) if p is not None]
    return pairs


def training_frames_used(specs: tuple[str, ...], *, data_root: Path) -> str | None:
    """The first spec that reads 7-Scenes redkitchen frames 0-599 (MVDesc's training data), or
    `None`; checked before any fragment is built."""
    for spec in specs:
        folder, frames = _parse_spec(spec, data_root)
        if _is_3dmatch(folder):
            continue
        if folder.resolve().name == TRAINING_SEQUENCE:
            start = frames[0] if frames is not None else 0
            if start < TRAINING_FRAMES.stop:
                return spec
        elif _links_to_training_frames(folder, frames):
            return spec
    return None


def _links_to_training_frames(folder: Path, frames: tuple[int, int] | None) -> bool:
    """Whether a folder of another name holds links to the training frames: each frame's depth
    image is followed to its file, whose folder and number are compared."""
    if frames is not None:
        ids: Iterable[int] = range(*frames)
    else:
        ids = (int(p.name[6:12]) for p in folder.glob("frame-*.depth.png") if p.name[6:12].isdigit())
    for frame_id in ids:
        target = (folder / f"frame-{frame_id:06d}.depth.png").resolve()
        number = target.name.split(".")[0].removeprefix("frame-")
        if target.parent.name == TRAINING_SEQUENCE and number.isdigit() and int(number) in TRAINING_FRAMES:
            return True
    return False


def _tuple(T: NDArray[np.float64]) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(v) for v in row) for row in np.asarray(T))


@dataclass(frozen=True)
class PreparedPair:
    """What every method of a pair sees (read from the pair's cache file).

    `keypoints_*` are the downsampled clouds' keypoints (the pipeline's default detection) with
    `desc_*` their FPFH rows; `mutual` (M, 2) the mutual putative matches, `nearest` (Ks, 2) every
    source keypoint's nearest target descriptor; `is_true` (M,) labels of `mutual` at 0.1 m;
    `ratio_pass` (M,) the mutual matches that also pass Lowe's ratio test (0.9); `gt_source`
    (G, 3) source points with a ground-truth correspondence, for the RMSE."""

    spec: PairSpec
    voxel_size: float
    down_source: NDArray[np.float64]
    down_target: NDArray[np.float64]
    keypoints_source: NDArray[np.float64]
    keypoints_target: NDArray[np.float64]
    desc_source: NDArray[np.float32]
    desc_target: NDArray[np.float32]
    mutual: NDArray[np.int64]
    nearest: NDArray[np.int64]
    is_true: NDArray[np.bool_]
    ratio_pass: NDArray[np.bool_]
    gt_source: NDArray[np.float64]
    feature_seconds: float

    @property
    def T_truth(self) -> NDArray[np.float64]:
        return self.spec.truth()

    def rmse(self, T_estimate: NDArray[np.float64]) -> float:
        """RMSE of the ground-truth correspondences under the estimate (3DMatch's < 0.2 m test)."""
        if len(self.gt_source) == 0:
            return float("inf")
        delta = transform_points(T_estimate, self.gt_source) - transform_points(self.T_truth, self.gt_source)
        return float(np.sqrt(np.mean(np.sum(delta**2, axis=1))))

    def match_points(self, pairs: NDArray[np.int64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return self.keypoints_source[pairs[:, 0]], self.keypoints_target[pairs[:, 1]]

    def labels(self, pairs: NDArray[np.int64]) -> NDArray[np.bool_]:
        """Whether each match's points lie within 0.1 m of each other under the truth."""
        p, q = self.match_points(pairs)
        return np.linalg.norm(transform_points(self.T_truth, p) - q, axis=1) < LABEL_DISTANCE


def _slug(name: str) -> str:
    digest = hashlib.sha1(name.encode()).hexdigest()[:8]
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name) + "-" + digest


def pair_cache_path(out_dir: Path, pair: PairSpec, voxel_size: float) -> Path:
    return out_dir / "cache" / "pairs" / f"{_slug(pair.name)}-v{voxel_size:g}.npz"


@functools.lru_cache(maxsize=16)
def fragment_points(kind: str, folder: str, index: int, cache_dir: Path | None = None) -> NDArray[np.float64]:
    """(N, 3) the full-resolution points of one fragment of a pair; memoised, since a fragment
    takes part in many pairs."""
    if kind == "3dmatch":
        return _read_cloud(Path(folder) / f"cloud_bin_{index}.ply")
    return np.asarray(_fragment(Path(folder), index, cache_dir).points, dtype=np.float64)


@functools.lru_cache(maxsize=16)
def _side(kind: str, folder: str, index: int, voxel_size: float, cache_dir: Path | None) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float32], float]:
    """(points, downsampled points, keypoints, descriptors, seconds) of one fragment; memoised."""
    points = fragment_points(kind, folder, index, cache_dir)
    return (points, *_features(points, voxel_size))


def _features(points: NDArray[np.float64], voxel_size: float) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float32], float]:
    """(downsampled points, keypoints, FPFH descriptors, seconds) by the pipeline's own steps."""
    import time

    from rmbp_rs.pipeline import DescriptorConfig, DownsampleConfig, KeypointConfig, compute_descriptors, detect_keypoints, downsample, load_cloud

    start = time.perf_counter()
    cloud = downsample(load_cloud(points), DownsampleConfig(voxel_size=voxel_size))
    rows = detect_keypoints(cloud, KeypointConfig(), voxel_size=voxel_size)
    descriptors = compute_descriptors(cloud, rows, DescriptorConfig(), voxel_size=voxel_size)
    down = np.asarray(cloud.points, dtype=np.float64)
    return down, down[rows], descriptors, time.perf_counter() - start


def prepare_pair(pair: PairSpec, out_dir: Path, *, voxel_size: float, cache_dir: Path | None = None) -> Path:
    """Writes the pair's shared inputs to its cache file (once) and returns its path."""
    from rmbp_rs._engine import putative_matches

    path = pair_cache_path(out_dir, pair, voxel_size)
    if path.is_file():
        return path
    rows_kept = source_rows(pair, cache_dir)
    if rows_kept is None:
        points_source, down_s, kp_s, desc_s, sec_s = _side(pair.kind, pair.folder, pair.source, voxel_size, cache_dir)
    else:
        # A pair cut apart: only the kept points are described (not the whole source, then again).
        points_source = fragment_points(pair.kind, pair.folder, pair.source, cache_dir)[rows_kept]
        down_s, kp_s, desc_s, sec_s = _features(points_source, voxel_size)
    points_target, down_t, kp_t, desc_t, sec_t = _side(pair.kind, pair.folder, pair.target, voxel_size, cache_dir)
    mutual = putative_matches(desc_s, desc_t, mutual=True)
    nearest = putative_matches(desc_s, desc_t, mutual=False)
    ratio = putative_matches(desc_s, desc_t, mutual=True, ratio=0.9)
    ratio_keys = set(map(tuple, ratio.pairs.tolist()))
    ratio_pass = np.array([tuple(row) in ratio_keys for row in mutual.pairs.tolist()], dtype=bool)
    T = pair.truth()
    is_true = np.linalg.norm(transform_points(T, kp_s[mutual.pairs[:, 0]]) - kp_t[mutual.pairs[:, 1]], axis=1) < LABEL_DISTANCE
    # Ground-truth correspondences of the full clouds, for the RMSE (seeded subsample).
    truth = transform_points(T, points_source)
    closest = putative_matches(truth, points_target, mutual=False)
    rows = closest.pairs[closest.distances <= GT_CORRESPONDENCE_DISTANCE**2, 0]
    if len(rows) > GT_CORRESPONDENCE_MAX:
        rows = np.sort(np.random.default_rng(0).choice(rows, GT_CORRESPONDENCE_MAX, replace=False))
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.name + f".{os.getpid()}.tmp.npz")
    np.savez(
        temporary,
        spec=json.dumps(asdict(pair)),
        voxel_size=voxel_size,
        down_source=down_s,
        down_target=down_t,
        keypoints_source=kp_s,
        keypoints_target=kp_t,
        desc_source=desc_s,
        desc_target=desc_t,
        mutual=mutual.pairs,
        nearest=nearest.pairs,
        is_true=is_true,
        ratio_pass=ratio_pass,
        gt_source=points_source[rows],
        feature_seconds=sec_s + sec_t,
    )
    os.replace(temporary, path)
    return path


def load_prepared(path: str | os.PathLike[str]) -> PreparedPair:
    """The pair written by `prepare_pair` (one array per `PreparedPair` field)."""
    with np.load(path, allow_pickle=False) as data:
        spec_fields = json.loads(str(data["spec"]))
        spec_fields["T_target_source"] = tuple(tuple(row) for row in spec_fields["T_target_source"])
        arrays = {f.name: data[f.name] for f in fields(PreparedPair) if f.name not in ("spec", "voxel_size", "feature_seconds")}
        return PreparedPair(
            spec=PairSpec(**spec_fields),
            voxel_size=float(data["voxel_size"]),
            feature_seconds=float(data["feature_seconds"]),
            **arrays,
        )
