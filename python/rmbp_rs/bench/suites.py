"""The six suites: which (case, method) tasks each runs, and how one task becomes one row.

A task is a plain dict (JSON-able, so it travels to a pool worker or a Ray task unchanged):
`{"suite", "case", "method", "input": {...}}`. `run_task` never raises: a failure is a row whose
`error` holds the message, so one bad case never aborts a run.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rmbp_rs.bench.cases import LABEL_DISTANCE, NO_OVERLAP_SPLIT, fragment_points, load_prepared
from rmbp_rs.bench.peers import CORRESPONDENCE_METHODS, REGISTRATION_METHODS, availability
from rmbp_rs.stress import match_quality, pose_errors, transform_points

__all__ = [
    "RECALL_RE_DEG",
    "RECALL_RMSE",
    "RECALL_TE_M",
    "ROW_FIELDS",
    "SUITES",
    "empty_row",
    "read_correspondence_file",
    "run_task",
]

SUITES = ("registration", "correspondences", "outliers", "speed", "descriptors", "hpatches")
# 3DMatch's success test, and the later papers' (RE < 15 deg and TE < 0.3 m).
RECALL_RMSE = 0.2
RECALL_RE_DEG = 15.0
RECALL_TE_M = 0.3
ROW_FIELDS = (
    "suite",
    "case",
    "method",
    "num_input",
    "input_inlier_ratio",
    "num_kept",
    "inlier_precision",
    "inlier_recall",
    "rotation_error_deg",
    "translation_error_m",
    "rmse_m",
    "success",
    "converged",
    "seconds",
    "error",
)
OUTLIER_RATIOS = tuple(1 / 2**k for k in range(1, 10))  # 1/2 ... 1/512
OUTLIER_TRUE_MATCHES = 150
# Where the true matches of an outlier set come from. "fpfh": the pair's own true FPFH matches at
# the 0.1 m label distance, so their residuals reach 0.1 m (median about 4 cm at 5 cm voxels).
# "nearest": the paper's kind of set as issue 10 describes it ("150 true matches from a real pair,
# each with a few millimetres of residual"): source keypoints with their nearest point of the
# full-resolution target fragment under the truth, kept where that residual is under 1 cm, the
# bound the authors' published files have (sensor noise, sampling and the ground truth's own error).
OUTLIER_TRUTHS = ("fpfh", "nearest")
OUTLIER_KINDS = ("uniform", "structured", "cloud")
NEAREST_RESIDUAL = 0.01
# The inlier distance every method gets on "nearest" sets, fixed by construction, not tuned: the
# distances between two true matches' points differ by at most the sum of their residuals.
NEAREST_DISTANCE = 2 * NEAREST_RESIDUAL
OUTLIER_METHODS = ("rmbp", "rmbp-no-consensus", "rmbp-relative", "rmbp-scale-free", "rmbp-ranks-only", "rmbp-paper", "rmbp-authors", "sc2pcr", "engine-ransac")


def empty_row(task: dict[str, Any]) -> dict[str, Any]:
    row: dict[str, Any] = {name: None for name in ROW_FIELDS}
    row.update(suite=task["suite"], case=task["case"], method=task["method"])
    return row


def _finite(value: float) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None


def _pose_fields(T: NDArray[np.float64], T_truth: NDArray[np.float64]) -> dict[str, Any]:
    re, te = pose_errors(np.asarray(T, dtype=np.float64), T_truth)
    return {
        "rotation_error_deg": _finite(re),
        "translation_error_m": _finite(te),
        "success_re_te": bool(re < RECALL_RE_DEG and te < RECALL_TE_M),
    }


def _kept_fields(kept: NDArray[np.bool_], is_true: NDArray[np.bool_]) -> dict[str, Any]:
    n_kept = int(kept.sum())
    n_true = int(is_true.sum())
    hits = int((kept & is_true).sum())
    ip = hits / n_kept if n_kept else None
    ir = hits / n_true if n_true else None
    f1 = 2 * ip * ir / (ip + ir) if ip is not None and ir is not None and ip + ir > 0 else (0.0 if n_true else None)
    return {"num_kept": n_kept, "num_kept_true": hits, "inlier_precision": ip, "inlier_recall": ir, "f1": f1}


# ----------------------------------------------------------------------------------------------
# 1. registration
# ----------------------------------------------------------------------------------------------


def _registration(task: dict[str, Any], row: dict[str, Any]) -> None:
    pair = load_prepared(task["input"]["path"])
    run, _ = REGISTRATION_METHODS[task["method"]]
    row.update(split=pair.spec.split, overlap=pair.spec.overlap, dataset=pair.spec.dataset)
    start = time.perf_counter()
    estimate = run(pair)
    # Reading a method's inputs (ours reads the RGB-D fragments) is not the method's time.
    row["seconds"] = time.perf_counter() - start - float(estimate.extra.get("input_seconds", 0.0))
    putative = estimate.putative if estimate.putative is not None else pair.mutual
    labels = pair.labels(putative) if estimate.putative is not None else pair.is_true
    row.update(num_input=int(len(putative)), input_inlier_ratio=float(labels.mean()) if len(labels) else None)
    if estimate.kept is not None:
        row.update(_kept_fields(np.asarray(estimate.kept, dtype=bool), labels))
    rmse = pair.rmse(estimate.T_target_source)
    row.update(_pose_fields(estimate.T_target_source, pair.T_truth))
    if pair.spec.split == NO_OVERLAP_SPLIT:
        # No pose registers clouds that share no surface, the truth's included (its overlap is 0).
        row["success_re_te"] = False
    row.update(
        rmse_m=_finite(rmse),
        success=bool(rmse < RECALL_RMSE) and pair.spec.split != NO_OVERLAP_SPLIT,
        converged=bool(estimate.converged),
        num_inliers=estimate.num_inliers,
        reason=estimate.reason,
        feature_seconds=pair.feature_seconds,
        **estimate.extra,
    )


# ----------------------------------------------------------------------------------------------
# 2. correspondences
# ----------------------------------------------------------------------------------------------


def read_correspondence_file(corr: str | os.PathLike[str], gt: str | os.PathLike[str]) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """(points_source, points_target, T) from the exchange format: rows `x1 y1 z1 x2 y2 z2` (extra
    columns ignored; an optional first line holding the row count, as in the authors' match files)
    and a 4x4 `T` mapping the first cloud into the second (16 numbers, optionally after a 3DMatch
    `i j n` header)."""
    from rmbp_rs._core import InvalidInputError

    from rmbp_rs.io import read_text

    def numbers(path: Path, what: str) -> list[list[float]]:
        text = read_text(path, what)
        rows = []
        for number, line in enumerate(text.splitlines(), start=1):
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            try:
                rows.append([float(v) for v in line.replace(",", " ").split()])
            except ValueError:
                raise InvalidInputError(f"{what}: line {number} of {str(path)!r} is not numeric: {line!r}") from None
        return rows

    corr_path, gt_path = Path(corr), Path(gt)
    rows = numbers(corr_path, "--corr")
    if rows and len(rows[0]) == 1:
        count = int(rows[0][0])
        rows = rows[1:]
        if count != len(rows):
            raise InvalidInputError(f"--corr: {str(corr_path)!r} says {count} rows but holds {len(rows)}")
    if len(rows) < 3:
        raise InvalidInputError(f"--corr: {str(corr_path)!r} holds {len(rows)} correspondences, need at least 3")
    short = [i for i, r in enumerate(rows) if len(r) < 6]
    if short:
        raise InvalidInputError(f"--corr: row {short[0] + 1} of {str(corr_path)!r} has {len(rows[short[0]])} values, expected x1 y1 z1 x2 y2 z2")
    matrix = np.array([r[:6] for r in rows], dtype=np.float64)
    if not np.isfinite(matrix).all():
        raise InvalidInputError(f"--corr: {str(corr_path)!r} holds a non-finite value")
    flat = [v for r in numbers(gt_path, "--gt") for v in r]
    if len(flat) == 19:
        flat = flat[3:]
    if len(flat) != 16:
        raise InvalidInputError(f"--gt: {str(gt_path)!r} holds {len(flat)} numbers, expected a 4x4 matrix (16)")
    T = np.array(flat, dtype=np.float64).reshape(4, 4)
    if (
        not np.isfinite(T).all()
        or not np.allclose(T[3], [0, 0, 0, 1])
        or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-3)
        or np.linalg.det(T[:3, :3]) < 0  # a reflection: no rigid motion maps one scan onto the other so
    ):
        raise InvalidInputError(f"--gt: {str(gt_path)!r} is not a rigid 4x4 transform: {T.tolist()}")
    return matrix[:, :3].copy(), matrix[:, 3:].copy(), T


def _correspondence_input(spec: dict[str, Any]) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_] | None, Any]:
    """(p, q, T_truth, ratio_pass, prepared pair or None) of a correspondences case."""
    if spec["kind"] == "pair":
        pair = load_prepared(spec["path"])
        p, q = pair.match_points(pair.mutual)
        return p, q, pair.T_truth, pair.ratio_pass, pair
    p, q, T = read_correspondence_file(spec["corr"], spec["gt"])
    return p, q, T, None, None


def _correspondences(task: dict[str, Any], row: dict[str, Any]) -> None:
    spec = task["input"]
    p, q, T_truth, ratio_pass, pair = _correspondence_input(spec)
    distance = float(spec.get("distance", LABEL_DISTANCE))
    is_true = np.linalg.norm(transform_points(T_truth, p) - q, axis=1) < distance
    row.update(num_input=len(p), input_inlier_ratio=float(is_true.mean()), distance=distance)
    if pair is not None:
        row.update(split=pair.spec.split, overlap=pair.spec.overlap, dataset=pair.spec.dataset)
    run, _ = CORRESPONDENCE_METHODS[task["method"]]
    outcome = run(p, q, distance, ratio_pass)
    row.update(_kept_fields(outcome.kept, is_true))
    row.update(_pose_fields(outcome.T_target_source, T_truth))
    if pair is not None:
        rmse = pair.rmse(outcome.T_target_source)
    elif is_true.any():
        delta = transform_points(outcome.T_target_source, p[is_true]) - transform_points(T_truth, p[is_true])
        rmse = float(np.sqrt(np.mean(np.sum(delta**2, axis=1))))
    else:
        rmse = float("inf")
    row.update(
        rmse_m=_finite(rmse),
        success=row["success_re_te"],
        converged=bool(outcome.converged),
        seconds=outcome.filter_seconds + outcome.solve_seconds,
        filter_seconds=outcome.filter_seconds,
        solve_seconds=outcome.solve_seconds,
    )


# ----------------------------------------------------------------------------------------------
# 3. outliers (the paper's section 5.2, with real localisation noise)
# ----------------------------------------------------------------------------------------------


def _descriptor_neighbours(desc_source: NDArray[np.float32], desc_target: NDArray[np.float32], k: int) -> NDArray[np.int64]:
    """(Ks, k) the k nearest target descriptors of each source descriptor, nearest first."""
    k = min(k, len(desc_target))
    target_sq = np.einsum("ij,ij->i", desc_target, desc_target)
    out = np.empty((len(desc_source), k), dtype=np.int64)
    for start in range(0, len(desc_source), 1024):
        block = desc_source[start : start + 1024]
        d = target_sq[None, :] - 2.0 * (block @ desc_target.T)
        part = np.argpartition(d, k - 1, axis=1)[:, :k]
        order = np.argsort(np.take_along_axis(d, part, axis=1), axis=1, kind="stable")
        out[start : start + len(block)] = np.take_along_axis(part, order, axis=1)
    return out


def _nearest_true_matches(pair: Any, rng: np.random.Generator) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Up to 150 (source keypoint, nearest full-resolution target point under the truth) pairs
    whose residual is under `NEAREST_RESIDUAL` (the "nearest" true matches)."""
    from rmbp_rs._engine import putative_matches

    spec = pair.spec
    points_target = fragment_points(spec.kind, spec.folder, spec.target)
    nearest = putative_matches(transform_points(pair.T_truth, pair.keypoints_source), points_target, mutual=False)
    rows = np.flatnonzero(nearest.distances < NEAREST_RESIDUAL**2)  # squared distances
    if len(rows) > OUTLIER_TRUE_MATCHES:
        rows = np.sort(rng.choice(rows, OUTLIER_TRUE_MATCHES, replace=False))
    matches = nearest.pairs[rows]
    return pair.keypoints_source[matches[:, 0]], points_target[matches[:, 1]]


def outlier_set(
    path: str, ratio: float, kind: str, seed: int, truth: str = "fpfh"
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_], NDArray[np.float64]]:
    """(p, q, is_true, T_truth): up to 150 true matches of the pair (`truth`, see
    `OUTLIER_TRUTHS`: the pair's own true FPFH matches, or keypoints with their nearest target
    point; real noise either way) plus outliers for `ratio` true / all. `kind="uniform"`: points
    drawn uniformly in the true matches' bounding boxes (the overlap), as the paper;
    `"structured"`: the descriptor's own wrong matches (the source keypoints' nearest target
    descriptors whose points lie over 0.1 m apart under the truth); `"cloud"`: random points of
    the two downsampled clouds paired at random, as the authors' published files draw theirs."""
    if truth not in OUTLIER_TRUTHS:
        raise ValueError(f"truth: expected one of {OUTLIER_TRUTHS}, got {truth!r}")
    pair = load_prepared(path)
    stream = [seed, int(round(1 / ratio)), OUTLIER_KINDS.index(kind)]
    # The "fpfh" sets keep the stream they always had, so earlier rows stay comparable.
    rng = np.random.default_rng(stream if truth == "fpfh" else stream + [1])
    if truth == "fpfh":
        true_rows = np.flatnonzero(pair.is_true)
        if len(true_rows) > OUTLIER_TRUE_MATCHES:
            true_rows = np.sort(rng.choice(true_rows, OUTLIER_TRUE_MATCHES, replace=False))
        p_true, q_true = pair.match_points(pair.mutual[true_rows])
    else:
        p_true, q_true = _nearest_true_matches(pair, rng)
    n_true = len(p_true)
    n_out = int(round(n_true / ratio)) - n_true
    if kind == "uniform":
        p_out = rng.uniform(p_true.min(axis=0), p_true.max(axis=0), size=(n_out, 3))
        q_out = rng.uniform(q_true.min(axis=0), q_true.max(axis=0), size=(n_out, 3))
    elif kind == "cloud":
        p_out = pair.down_source[rng.integers(0, len(pair.down_source), n_out)]
        q_out = pair.down_target[rng.integers(0, len(pair.down_target), n_out)]
    else:
        k = int(min(64, math.ceil(n_out / max(1, len(pair.desc_source))) + 2))
        neighbours = _descriptor_neighbours(pair.desc_source, pair.desc_target, k)
        candidates = np.stack([np.repeat(np.arange(len(neighbours)), neighbours.shape[1]), neighbours.reshape(-1)], axis=1)
        wrong = candidates[~pair.labels(candidates)]
        if len(wrong) == 0:
            raise RuntimeError("structured outliers: the descriptor has no wrong matches on this pair")
        chosen = wrong[rng.choice(len(wrong), n_out, replace=n_out > len(wrong))]
        p_out, q_out = pair.match_points(chosen)
    p = np.concatenate([p_true, p_out])
    q = np.concatenate([q_true, q_out])
    is_true = np.concatenate([np.ones(n_true, bool), np.zeros(n_out, bool)])
    order = rng.permutation(len(p))
    return p[order], q[order], is_true[order], pair.T_truth


def _outliers(task: dict[str, Any], row: dict[str, Any]) -> None:
    spec = task["input"]
    truth = spec.get("truth", "fpfh")
    p, q, is_true, T_truth = outlier_set(spec["path"], spec["ratio"], spec["kind"], spec.get("seed", 0), truth)
    row.update(num_input=len(p), input_inlier_ratio=float(is_true.mean()), ratio=spec["ratio"], kind=spec["kind"], truth=truth, pair=spec["pair"])
    if spec.get("match_files"):
        from rmbp_rs.io import write_atomically, write_match_file

        # Every method of the suite sees the same set and writes the same files (atomically, so
        # parallel workers cannot leave half a file).
        folder = Path(spec["match_files"])
        folder.mkdir(parents=True, exist_ok=True)
        suffix = "" if truth == "fpfh" else f"-{truth}"
        stem = f"{spec['pair'].replace('/', '_').replace('>', '')}_{spec['kind']}{suffix}_1-{int(round(1 / spec['ratio']))}"
        write_match_file(folder / f"{stem}.txt", p, q, np.full(len(p), 0.5))
        write_atomically(folder / f"{stem}.labels.txt", "".join("1\n" if t else "0\n" for t in is_true))
        write_atomically(folder / f"{stem}.gt.txt", "\n".join(" ".join(f"{v!r}" for v in r) for r in T_truth.tolist()) + "\n")
    distance = float(spec.get("distance", LABEL_DISTANCE if truth == "fpfh" else NEAREST_DISTANCE))
    # Outliers that land within the label distance of their true position are wrong by
    # construction but right by the distance test the methods are given: no geometric method at
    # that tolerance can tell them from the true matches, whose real residuals reach it too.
    # The IP of keeping every true match and exactly those outliers is the ceiling reported beside.
    residual = np.linalg.norm(transform_points(T_truth, p) - q, axis=1)
    within = int(np.count_nonzero(~is_true & (residual < distance)))
    row.update(distance=distance, outliers_within_distance=within, inlier_precision_ceiling=float(is_true.sum() / (is_true.sum() + within)))
    run, _ = CORRESPONDENCE_METHODS[task["method"]]
    outcome = run(p, q, distance, None)
    quality = match_quality(outcome.kept, is_true)
    moved = transform_points(outcome.T_target_source, p[is_true]) - transform_points(T_truth, p[is_true])
    row.update(
        num_kept=quality.num_kept,
        inlier_precision=quality.inlier_precision if quality.num_kept else None,
        inlier_recall=quality.inlier_recall,
        outlier_precision=quality.outlier_precision,
        outlier_recall=quality.outlier_recall,
        median_point_distance_m=float(np.median(np.linalg.norm(moved, axis=1))),
        converged=bool(outcome.converged),
        seconds=outcome.filter_seconds + outcome.solve_seconds,
        filter_seconds=outcome.filter_seconds,
    )
    row.update(_pose_fields(outcome.T_target_source, T_truth))
    row["success"] = row["success_re_te"]


# ----------------------------------------------------------------------------------------------
# 4. speed: each stage against its reference, measured in the same task
# ----------------------------------------------------------------------------------------------


def _paired_median_seconds(ours: Any, reference: Any, repeats: int) -> tuple[float, float]:
    """Median seconds of `repeats` calls of `ours` and of `reference`, taken in turn (ours,
    reference, ours, ...) after one untimed call of each: this machine is shared and its speed
    drifts within seconds, and timing one side after the other put that drift into the ratio (the
    filter command's ratio read 1.34 and 1.10 in two runs a minute apart, its reference 0.31 and
    0.38 s)."""
    ours()
    reference()
    times: tuple[list[float], list[float]] = ([], [])
    for _ in range(repeats):
        for side, function in enumerate((ours, reference)):
            start = time.perf_counter()
            function()
            times[side].append(time.perf_counter() - start)
    return float(np.median(times[0])), float(np.median(times[1]))


def _stress(size: int) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """`size` stress matches, 1% true, on the generated room (as benches/bench_rmbp.py)."""
    from rmbp_rs.demo import rotation_about, synthetic_room
    from rmbp_rs.stress import stress_matches

    room = synthetic_room(0, density=4000.0)
    T = np.eye(4)
    T[:3, :3] = rotation_about(np.array([0.2, 1.0, 0.5]), 30.0)
    T[:3, 3] = [0.4, -0.3, 0.2]
    true = max(2, size // 100)
    m = stress_matches(room, transform_points(T, room), T, inlier_ratio=true / size, num_inliers=true, seed=1)
    return m.points_source[:size], m.points_target[:size], m.is_inlier[:size]


def _speed(task: dict[str, Any], row: dict[str, Any]) -> None:
    import rmbp_rs

    spec = task["input"]
    size = int(spec["size"])
    repeats = int(spec.get("repeats", 3))
    stage = task["method"]
    row["num_input"] = size
    if stage == "putative_matches":
        rng = np.random.default_rng(0)
        a = rng.standard_normal((size, 32), dtype=np.float32)
        b = rng.standard_normal((size, 32), dtype=np.float32)
        seconds, reference = _paired_median_seconds(
            lambda: rmbp_rs.putative_matches(a, b, mutual=True), lambda: np.argmin(-2.0 * (a @ b.T), axis=1), repeats
        )
        row.update(reference="numpy matrix product + argmin, same shapes", dimension=32)
    elif stage == "ransac":
        p, q, _ = _stress(size)
        iterations = int(spec.get("iterations", 10_000))
        config = rmbp_rs.RansacConfig(max_iterations=iterations, confidence=1.0, edge_length_ratio=None)
        seconds, reference = _paired_median_seconds(
            lambda: rmbp_rs.ransac(p, q, max_correspondence_distance=0.05, config=config),
            lambda: _open3d_fixed_ransac(p, q, iterations),
            repeats,
        )
        row.update(reference=f"Open3D correspondence RANSAC, {iterations} iterations, no checkers", iterations=iterations)
    elif stage == "rmbp":
        p, q, is_true = _stress(size)
        result = rmbp_rs.rmbp(p, q)
        seconds, reference = _paired_median_seconds(lambda: rmbp_rs.rmbp(p, q), lambda: _open3d_knn_pass(p, q), repeats)
        quality = match_quality(np.asarray(result.inliers), is_true)
        row.update(reference="Open3D k-NN pass (k = 10) over both clouds' matched points", inlier_precision=quality.inlier_precision, inlier_recall=quality.inlier_recall)
    elif stage == "rmbp-filter-cli":
        p, q, _ = _stress(size)
        seconds, reference, command = _filter_cli(p, q, repeats)
        row.update(reference="the in-process rmbp_rs.rmbp call on the same matches", command=command)
    else:
        raise RuntimeError(f"unknown speed stage {stage!r}")
    row.update(seconds=seconds, reference_seconds=reference, ratio_to_reference=seconds / reference if reference > 0 else None, seconds_per_match=seconds / size)


def _open3d_fixed_ransac(p: NDArray[np.float64], q: NDArray[np.float64], iterations: int) -> None:
    import open3d as o3d

    registration = o3d.pipelines.registration
    rows = np.arange(len(p), dtype=np.int32)
    registration.registration_ransac_based_on_correspondence(
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)),
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(q)),
        o3d.utility.Vector2iVector(np.stack([rows, rows], axis=1)),
        0.05,
        registration.TransformationEstimationPointToPoint(False),
        3,
        [],
        registration.RANSACConvergenceCriteria(iterations, 1.0),
    )


def _open3d_knn_pass(p: NDArray[np.float64], q: NDArray[np.float64]) -> None:
    import open3d.core as o3c

    for cloud in (p, q):
        points = o3c.Tensor(np.ascontiguousarray(cloud))
        search = o3c.nns.NearestNeighborSearch(points)
        search.knn_index()
        search.knn_search(points, 10)


def _filter_cli(p: NDArray[np.float64], q: NDArray[np.float64], repeats: int) -> tuple[float, float, str]:
    """(seconds of `rmbp filter FILE` as a subprocess, seconds of the in-process call, the command).

    The command is the `rmbp` console script beside this interpreter, as a user runs it (`python -m
    rmbp_rs`, which also loads `runpy`, about 6 ms, only where no script is installed)."""
    import rmbp_rs
    from rmbp_rs.io import write_match_file

    script = Path(sys.executable).with_name("rmbp")
    launcher = [str(script)] if script.is_file() else [sys.executable, "-m", "rmbp_rs"]
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "matches.txt"
        write_match_file(path, p, q, np.full(len(p), 0.5))
        command = [*launcher, "filter", str(path), "-o", str(Path(folder) / "out.txt")]
        cli, in_process = _paired_median_seconds(
            lambda: subprocess.run(command, check=True, capture_output=True), lambda: rmbp_rs.rmbp(p, q), repeats
        )
    return cli, in_process, " ".join(["rmbp" if script.is_file() else "python -m rmbp_rs", "filter", "FILE", "-o", "OUT"])


# ----------------------------------------------------------------------------------------------
# 5. descriptors
# ----------------------------------------------------------------------------------------------


def _descriptors(task: dict[str, Any], row: dict[str, Any]) -> None:
    from rmbp_rs.bench.descriptors import run_descriptor_task

    run_descriptor_task(task, row)


def _hpatches(task: dict[str, Any], row: dict[str, Any]) -> None:
    from rmbp_rs.bench.hpatches import run_hpatches_task

    run_hpatches_task(task, row)


_RUNNERS = {
    "registration": _registration,
    "correspondences": _correspondences,
    "outliers": _outliers,
    "speed": _speed,
    "descriptors": _descriptors,
    "hpatches": _hpatches,
}


def run_task(task: dict[str, Any]) -> dict[str, Any]:
    """One (case, method) of a suite as a row; errors are recorded in the row, never raised."""
    row = empty_row(task)
    package = task.get("requires")
    reason = availability(package) if package else None
    if reason is not None:
        row["error"] = "cannot run: " + reason
        return row
    try:
        _RUNNERS[task["suite"]](task, row)
    except Exception as exc:  # noqa: BLE001 - one failed case is a row, not an aborted run
        row["error"] = f"{type(exc).__name__}: {exc}"
        row["traceback"] = traceback.format_exc(limit=4)
    return row
