"""The descriptors suite: every descriptor on the same keypoints of the same fragment pairs.

Per (pair, descriptor): putative (mutual) precision and recall at 0.1 m, feature-match recall
(precision above 5%), time per 1,000 descriptors (MVDesc: frames read, views chosen, patches cut
and the network, all included), and registration with RMBP (the pipeline's defaults) and without
it (the same solver on every putative match), scored like the registration suite (RMSE < 0.2 m);
and, beside, with RMBP and the optional ICP refinement (`RefineConfig(icp=True)`, on the keypoints).

Descriptors of a fragment are cached (`OUT/cache/descriptors/`), since a fragment takes part in
several pairs; the time recorded is the computation's, whichever pair did it first. MVDesc needs
a fragment's RGB-D frames: on 3DMatch fragments (clouds only) its rows say it cannot run.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rmbp_rs.bench.cases import LABEL_DISTANCE, PreparedPair, load_prepared
from rmbp_rs.stress import transform_points

__all__ = ["DESCRIPTOR_METHODS", "run_descriptor_task"]

# Method -> the descriptor sets it unites ("fpfh", a shipped MVDesc weights name, or "tfeat").
# `mvdesc-32` (upright patches of 0.2 m half-side) and `mvdesc-32-centroid` (the same with each patch
# turned to its intensity centroid) both continued `mvdesc-32-r12` (0.12 m, centroid: the first
# shipped default) for the same 85 minutes (3,622 and 3,361 steps: an upright patch is cut once, a
# turned one twice), so the pair isolates the orientation and each
# against `mvdesc-32-r12` the support and the extra steps together. `mvdesc-32-pool` (view
# pooling, no Fuseption branch) was trained as `mvdesc-32` was, at every step: `mvdesc-32-pool-r12`
# (3,983 steps like `mvdesc-32-r12`), then from its weights 3,622 steps of upright 0.2 m patches.
# The other ablations were trained like `mvdesc-32-r12`, and are its comparisons:
# `mvdesc-32-step400` (that run's snapshot) and `mvdesc-32-pool-step400` (a 400-step run of
# view pooling, same settings) have the budget of `mvdesc-128` and `mvdesc-32-single`, so that every
# ablation has a same-budget reference. `mvdesc-32-tfeat-step400` is that architecture on TFeat's
# tower (per-patch normalisation, tanh), started from TFeat's Liberty weights, at step 400 of a run
# with the same settings: against `mvdesc-32-step400`, what the start is worth. `mvdesc-32`,
# `mvdesc-32-centroid`, `mvdesc-32-pool`, `mvdesc-32-single` and `mvdesc-128` carry a learned
# whitening fitted on their training tracks (`mvdesc.training.fit_whitening`); `mvdesc-32-raw` and `mvdesc-32-pool-raw` are
# the same two networks without it. `mvdesc-32-jitter3` and `mvdesc-32-pool-jitter3` are candidates,
# not the default: each continued its `-raw` network for the same 1,846 steps with a pixel jitter of
# 3 (`--pixel-jitter 3`) in place of 1, then was whitened the same way.
DESCRIPTOR_METHODS: dict[str, tuple[str, ...]] = {
    "fpfh": ("fpfh",),
    "mvdesc-32": ("mvdesc-32",),
    "mvdesc-32-raw": ("mvdesc-32-raw",),
    "mvdesc-32-centroid": ("mvdesc-32-centroid",),
    "mvdesc-32-r12": ("mvdesc-32-r12",),
    "mvdesc-32-step400": ("mvdesc-32-step400",),
    "mvdesc-128": ("mvdesc-128",),
    "mvdesc-32-pool": ("mvdesc-32-pool",),
    "mvdesc-32-pool-raw": ("mvdesc-32-pool-raw",),
    "mvdesc-32-jitter3": ("mvdesc-32-jitter3",),
    "mvdesc-32-pool-jitter3": ("mvdesc-32-pool-jitter3",),
    "mvdesc-32-pool-r12": ("mvdesc-32-pool-r12",),
    "mvdesc-32-pool-step400": ("mvdesc-32-pool-step400",),
    "mvdesc-32-single": ("mvdesc-32-single",),
    "mvdesc-32-tfeat-step400": ("mvdesc-32-tfeat-step400",),
    "tfeat": ("tfeat",),
    "mvdesc+fpfh": ("mvdesc-32", "fpfh"),
}


def _cache_path(out_dir: Path, kind: str, folder: str, index: int, keypoints: NDArray[np.float64], name: str) -> Path:
    digest = hashlib.sha1(keypoints.tobytes() + f"{folder}:{index}".encode()).hexdigest()[:12]
    return out_dir / "cache" / "descriptors" / f"{name}-{Path(folder).name}-{index}-{digest}.npz"


def _describe(
    pair: PreparedPair, side: str, name: str, out_dir: Path, tfeat_path: str
) -> tuple[NDArray[np.float32], float, NDArray[np.int64] | None]:
    """(descriptors, seconds, views per keypoint or None) of one side's keypoints for one set."""
    keypoints = pair.keypoints_source if side == "source" else pair.keypoints_target
    if name == "fpfh":
        desc = pair.desc_source if side == "source" else pair.desc_target
        count = len(pair.keypoints_source) + len(pair.keypoints_target)
        return desc, pair.feature_seconds * len(keypoints) / count, None
    spec = pair.spec
    if spec.kind != "sequence":
        raise RuntimeError(f"cannot run: {name} needs the RGB-D frames of each fragment, and {spec.dataset} holds clouds only")
    index = spec.source if side == "source" else spec.target
    path = _cache_path(out_dir, spec.kind, spec.folder, index, keypoints, name)
    if path.is_file():
        with np.load(path) as cached:
            return cached["descriptors"], float(cached["seconds"]), cached["views"]
    from rmbp_rs.bench.cases import _fragment
    from rmbp_rs.pipeline.multiview import describe_fragment, stand_in_for_unseen

    fragment = _fragment(Path(spec.folder), index, None)
    start = time.perf_counter()
    if name == "tfeat":
        from mvdesc import load_tfeat
        from mvdesc.frames import load_frames

        describer = load_tfeat(tfeat_path)
        frames = load_frames(fragment.sequence_dir, list(fragment.frame_ids), depth_scale=float(fragment.depth_scale))
        desc, selection = describer.describe(keypoints, frames.gray, frames.depth, np.asarray(fragment.intrinsics), np.asarray(fragment.T_first_camera))
        views = selection.num_distinct
        # The keypoints no frame sees get MVDesc's stand-in, so that every image descriptor
        # leaves them out of its matches alike.
        desc = stand_in_for_unseen(desc, views, side=side, name=side)
    else:
        desc, views = describe_fragment(fragment, keypoints, weights=name, side=side)
    seconds = time.perf_counter() - start
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.name + f".{os.getpid()}.tmp.npz")
    np.savez(temporary, descriptors=desc, seconds=seconds, views=views)
    os.replace(temporary, path)
    return desc, seconds, views


def _register(pair: PreparedPair, descriptors: tuple[Any, Any], filter_method: str, *, icp: bool = False) -> tuple[Any, float]:
    from rmbp_rs.pipeline import FilterConfig, RefineConfig, RegistrationConfig, register

    config = RegistrationConfig(
        downsample=dataclasses.replace(RegistrationConfig().downsample, voxel_size=pair.voxel_size),
        filter=FilterConfig(method=filter_method),  # type: ignore[arg-type]
        refine=RefineConfig(icp=icp),
    )
    keypoints = (pair.keypoints_source, pair.keypoints_target)
    start = time.perf_counter()
    result = register(*keypoints, keypoints=keypoints, descriptors=descriptors, config=config)
    return result, time.perf_counter() - start


def run_descriptor_task(task: dict[str, Any], row: dict[str, Any]) -> None:
    from rmbp_rs._engine import putative_matches
    from rmbp_rs.pipeline import unite_matches

    pair = load_prepared(task["input"]["path"])
    out_dir = Path(task["input"]["out"])
    tfeat_path = task["input"].get("tfeat", "")
    sets = DESCRIPTOR_METHODS[task["method"]]
    described = {side: [_describe(pair, side, name, out_dir, tfeat_path) for name in sets] for side in ("source", "target")}
    matches = unite_matches([putative_matches(s[0], t[0], mutual=True) for s, t in zip(described["source"], described["target"])])
    labels = pair.labels(matches.pairs) if len(matches) else np.zeros(0, dtype=bool)
    # The recall's denominator: source keypoints with a target keypoint within 0.1 m under the truth.
    moved = transform_points(pair.T_truth, pair.keypoints_source)
    closest = putative_matches(moved, pair.keypoints_target, mutual=False)
    matchable = int(np.count_nonzero(closest.distances < LABEL_DISTANCE**2))
    precision = float(labels.mean()) if len(labels) else 0.0
    seconds = sum(d[1] for side in described.values() for d in side)
    count = len(pair.keypoints_source) + len(pair.keypoints_target)
    views = [d[2] for side in described.values() for d in side if d[2] is not None]
    row.update(
        split=pair.spec.split,
        overlap=pair.spec.overlap,
        dataset=pair.spec.dataset,
        num_input=int(len(matches)),
        input_inlier_ratio=precision,
        putative_precision=precision,
        putative_recall=int(labels.sum()) / matchable if matchable else None,
        feature_match=bool(precision > 0.05),
        descriptor_seconds=seconds,
        seconds_per_1000=seconds / count * 1000,
        dimension=int(sum(d[0].shape[1] for d in described["source"])),
        keypoints_fewer_than_3_views=int(sum(int(np.count_nonzero(v < 3)) for v in views)) if views else None,
    )
    descriptors: tuple[Any, Any] = tuple(  # type: ignore[assignment]
        [d[0] for d in described[side]] if len(sets) > 1 else described[side][0][0] for side in ("source", "target")
    )
    # With ICP (`RefineConfig(icp=True)`, off by default) beside: how far the global pose is from
    # the one the geometry settles on, whatever descriptor found its basin.
    for filter_method, suffix, icp in (("rmbp", "", False), ("none", "_no_filter", False), ("rmbp", "_icp", True)):
        result, elapsed = _register(pair, descriptors, filter_method, icp=icp)
        rmse = pair.rmse(result.T_target_source)
        row[f"success{suffix}"] = bool(rmse < 0.2)
        row[f"converged{suffix}"] = bool(result.converged)
        row[f"rmse_m{suffix}"] = float(rmse) if np.isfinite(rmse) else None
        row[f"seconds_registration{suffix}"] = elapsed
    row["seconds"] = seconds + row["seconds_registration"]
