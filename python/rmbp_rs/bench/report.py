"""`OUT/report.md` and `OUT/plots/*.png`, rebuilt from `OUT/results.jsonl` and `OUT/runs.jsonl`
alone: every figure in the report is a row the harness measured."""

from __future__ import annotations

import itertools
import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from rmbp_rs.bench.cases import APART_DISTANCE, APART_MIN_POINTS, NO_OVERLAP_SPLIT
from rmbp_rs.bench.runner import read_rows
from rmbp_rs.bench.suites import RECALL_RE_DEG, RECALL_RMSE, RECALL_TE_M

__all__ = ["build_report"]


def _median(values: Iterable[Any]) -> float | None:
    clean = [float(v) for v in values if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)]
    return float(np.median(clean)) if clean else None


def _mean(values: Iterable[Any]) -> float | None:
    clean = [float(v) for v in values if isinstance(v, (int, float)) and math.isfinite(float(v))]
    return float(np.mean(clean)) if clean else None


def _whole(value: float | None) -> int | None:
    """A median count, rounded for the table (medians of an even number of counts end in .5)."""
    return None if value is None else int(round(value))


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if not math.isfinite(value):
            return "-"
        return f"{value:.{digits}f}"
    return str(value)


def _table(header: list[str], rows: list[list[Any]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(_fmt(v) if not isinstance(v, str) else v for v in row) + " |" for row in rows]
    return lines + [""]


def _by(rows: list[dict[str, Any]], *keys: str) -> dict[tuple[Any, ...], list[dict[str, Any]]]:
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        groups[tuple(row.get(k) for k in keys)].append(row)
    return groups


def _ordered_methods(rows: list[dict[str, Any]]) -> list[str]:
    seen: dict[str, None] = {}
    for row in rows:
        seen.setdefault(row["method"], None)
    return list(seen)


def _errors(rows: list[dict[str, Any]]) -> list[str]:
    """One line per (method, distinct error): what could not run, and why."""
    seen: dict[tuple[str, str], int] = defaultdict(int)
    for row in rows:
        if row.get("error"):
            seen[(row["method"], str(row["error"]).splitlines()[0])] += 1
    return [f"- `{method}` ({count} case{'s' if count > 1 else ''}): {error}" for (method, error), count in sorted(seen.items())]


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, out_dir: Path, name: str) -> str:
    folder = out_dir / "plots"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    fig.savefig(path, dpi=110, bbox_inches="tight")
    _plt().close(fig)
    return f"plots/{name}"


# ----------------------------------------------------------------------------------------------


def _registration(rows: list[dict[str, Any]], out_dir: Path) -> list[str]:
    lines = [
        "## Registration (3DMatch protocol)",
        "",
        f"Success: RMSE of ground-truth correspondences under the estimate < {RECALL_RMSE} m (3DMatch); "
        f"also RE < {RECALL_RE_DEG:g} deg and TE < {RECALL_TE_M} m (the later papers' convention). "
        "Verdict precision: of the results a method reported as converged, the fraction that are right (RMSE test). "
        "Median RE / TE over the successes. Time per pair excludes the shared features (downsampling, keypoints, FPFH), "
        "which every method but KISS-Matcher takes as given.",
        "",
    ]
    ok = [r for r in rows if not r.get("error")]
    methods = _ordered_methods(rows)
    recall_by_split: dict[str, dict[str, float]] = defaultdict(dict)
    for split in ("3DMatch", "3DLoMatch"):
        split_rows = [r for r in ok if r.get("split") == split]
        if not split_rows:
            continue
        pairs = len({r["case"] for r in split_rows})
        lines += [f"### {split} split ({'overlap > 30%' if split == '3DMatch' else 'overlap 10-30%'}), {pairs} pairs", ""]
        table = []
        for method in methods:
            mine = [r for r in split_rows if r["method"] == method]
            if not mine:
                continue
            successes = [r for r in mine if r["success"]]
            converged = [r for r in mine if r["converged"]]
            verdict = sum(r["success"] for r in converged) / len(converged) if converged else None
            recall = len(successes) / len(mine)
            recall_by_split[split][method] = recall
            table.append(
                [
                    method,
                    f"{len(successes)}/{len(mine)}",
                    recall,
                    sum(r.get("success_re_te", False) for r in mine) / len(mine),
                    _median(r["rotation_error_deg"] for r in successes),
                    _median(r["translation_error_m"] for r in successes),
                    f"{sum(r['success'] for r in converged)}/{len(converged)}",
                    verdict,
                    _median(r["seconds"] for r in mine),
                ]
            )
        lines += _table(
            ["method", "registered", "recall (RMSE)", "recall (RE/TE)", "median RE deg", "median TE m", "right / converged", "verdict precision", "median s/pair"],
            table,
        )
    lines += _no_overlap(ok, methods)
    # Per descriptor: feature-match recall and inlier ratio of the putative set (from our rows).
    descriptor_rows = [r for r in ok if r["method"] == "ours" and r.get("split") != NO_OVERLAP_SPLIT]
    if descriptor_rows:
        lines += ["### The putative (mutual FPFH) matches every method starts from", ""]
        table = []
        for split in ("3DMatch", "3DLoMatch"):
            mine = [r for r in descriptor_rows if r.get("split") == split]
            if mine:
                ratios = [r["input_inlier_ratio"] or 0.0 for r in mine]
                table.append([split, len(mine), sum(x > 0.05 for x in ratios) / len(mine), _mean(ratios), _median(ratios), _whole(_median(r["num_input"] for r in mine))])
        lines += _table(["split", "pairs", "feature-match recall (IR > 5%)", "mean inlier ratio", "median inlier ratio", "median putative"], table)
    if recall_by_split:
        plt = _plt()
        fig, ax = plt.subplots(figsize=(9, 3.6))
        splits = list(recall_by_split)
        width = 0.8 / max(1, len(splits))
        for s, split in enumerate(splits):
            names = [m for m in methods if m in recall_by_split[split]]
            x = np.array([methods.index(m) for m in names], dtype=float)
            ax.bar(x + s * width, [recall_by_split[split][m] for m in names], width, label=split)
        ax.set_xticks(np.arange(len(methods)) + width * (len(splits) - 1) / 2)
        ax.set_xticklabels(methods, rotation=30, ha="right")
        ax.set_ylabel("registration recall (RMSE < 0.2 m)")
        ax.set_ylim(0, 1.05)
        ax.legend()
        lines += [f"![registration recall]({_save(fig, out_dir, 'registration_recall.png')})", ""]
    return lines


def _no_overlap(ok: list[dict[str, Any]], methods: list[str]) -> list[str]:
    """The verdict on pairs that share no surface: every converged result there is wrong."""
    apart = [r for r in ok if r.get("split") == NO_OVERLAP_SPLIT]
    if not apart:
        return []
    lines = [
        f"### Pairs that share no surface, {len({r['case'] for r in apart})} pairs",
        "",
        f"Every pair of fragments (any overlap) with the source cut to its points farther than {APART_DISTANCE:g} m from the "
        f"target under the truth, where at least {APART_MIN_POINTS} points remain (`... apart`). No pose is right, so the "
        "right answer is `converged=False`; a converged result is a wrong pose reported as converged. Our RGB-D fragments "
        "keep all their depth frames, which still see the part cut away (`ours-no-free-space` reads as for bare clouds). "
        "Verdict precision over all three groups: right / converged of the two splits above and this one together.",
        "",
    ]
    table = []
    for method in methods:
        mine = [r for r in apart if r["method"] == method]
        if not mine:
            continue
        converged = sum(bool(r["converged"]) for r in mine)
        every = [r for r in ok if r["method"] == method]
        every_converged = [r for r in every if r["converged"]]
        right = sum(bool(r["success"]) for r in every_converged)
        table.append(
            [
                method,
                f"{converged}/{len(mine)}",
                f"{len(mine) - converged}/{len(mine)}",
                f"{right}/{len(every_converged)}",
                right / len(every_converged) if every_converged else None,
                _median(r["seconds"] for r in mine),
            ]
        )
    return lines + _table(["method", "converged (wrong)", "refused (right)", "right / converged, all groups", "verdict precision, all groups", "median s/pair"], table)


def _correspondence_table(ok: list[dict[str, Any]], methods: list[str]) -> list[str]:
    table = []
    for method in methods:
        mine = [r for r in ok if r["method"] == method]
        if not mine:
            continue
        table.append(
            [
                method,
                len(mine),
                _whole(_median(r["num_kept"] for r in mine)),
                _median(r["inlier_precision"] or 0.0 for r in mine),
                _median(r["inlier_recall"] for r in mine),
                _median(r["f1"] or 0.0 for r in mine),
                f"{sum(r['success'] for r in mine)}/{len(mine)}",
                _median(r["rotation_error_deg"] for r in mine if r["success"]),
                _median(r["seconds"] for r in mine),
                sum(r["seconds"] or 0.0 for r in mine),
            ]
        )
    return _table(["method", "sets", "median kept", "median IP", "median IR", "median F1", "success", "median RE deg (succ.)", "median s", "total s"], table)


def _correspondences(rows: list[dict[str, Any]], out_dir: Path) -> list[str]:
    lines = [
        "## Correspondences (filter quality on real correspondence sets)",
        "",
        "Inputs: the mutual FPFH matches of every registration pair, labelled true within 0.1 m under the "
        "ground truth, and any `--corr/--gt` files. IP / IR / F1 of each method's kept set (a method that keeps "
        "nothing counts IP 0); success (RE < 15 deg and TE < 0.3 m) after that method's own solve: the engine's "
        "RANSAC on the kept matches for the filters, the method's own pose for the solvers (whose kept set is that "
        "pose's inliers).",
        "",
    ]
    ok = [r for r in rows if not r.get("error")]
    methods = _ordered_methods(rows)
    lines += _correspondence_table(ok, methods)
    # Issue 10 states its correspondence targets on the sets with at least 10 true matches (the sets
    # with fewer say little about a filter's precision); both readings are shown.
    enough = [r for r in ok if round(r["input_inlier_ratio"] * r["num_input"]) >= 10]
    if enough and len(enough) < len(ok):
        lines += ["Sets with at least 10 true matches (issue 10's protocol):", ""]
        lines += _correspondence_table(enough, methods)
    files = sorted({r["case"] for r in ok if str(r["case"]).startswith("file:")})
    for case in files:
        lines += [f"### {case}", ""]
        mine = [r for r in ok if r["case"] == case]
        first = mine[0]
        lines += [f"{first['num_input']} correspondences, {first['input_inlier_ratio']:.3f} true at {first.get('distance', 0.1):g}.", ""]
        lines += _table(
            ["method", "kept", "IP", "IR", "F1", "RE deg", "TE m", "success", "s"],
            [[r["method"], r["num_kept"], r["inlier_precision"], r["inlier_recall"], r["f1"], r["rotation_error_deg"], r["translation_error_m"], r["success"], r["seconds"]] for r in mine],
        )
    if ok:
        plt = _plt()
        fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
        for method in methods:
            mine = [r for r in ok if r["method"] == method]
            if not mine:
                continue
            left.scatter([r["inlier_recall"] or 0.0 for r in mine], [r["inlier_precision"] or 0.0 for r in mine], s=12, label=method, alpha=0.7)
            ratios = np.array([r["input_inlier_ratio"] for r in mine])
            success = np.array([bool(r["success"]) for r in mine])
            edges = np.quantile(ratios, np.linspace(0, 1, 6)) if len(ratios) >= 5 else np.array([ratios.min(), ratios.max() + 1e-9])
            centres, rates = [], []
            for lo, hi in zip(edges[:-1], edges[1:]):
                inside = (ratios >= lo) & (ratios <= hi)
                if inside.any():
                    centres.append(float(np.median(ratios[inside])))
                    rates.append(float(success[inside].mean()))
            right.plot(centres, rates, marker="o", label=method)
        left.set_xlabel("inlier recall")
        left.set_ylabel("inlier precision")
        left.set_xlim(-0.02, 1.02)
        left.set_ylim(-0.02, 1.02)
        left.legend(fontsize=7)
        right.set_xscale("log")
        right.set_xlabel("input inlier ratio (quintile bins)")
        right.set_ylabel("success rate")
        right.set_ylim(-0.02, 1.05)
        lines += [f"![IP against IR; success against input inlier ratio]({_save(fig, out_dir, 'correspondences.png')})", ""]
    return lines


def _outliers(rows: list[dict[str, Any]], out_dir: Path) -> list[str]:
    lines = [
        "## Outliers (the paper's section 5.2, with real localisation noise)",
        "",
        "True matches, 150 per set, real noise kept, of two kinds. `fpfh`: a real pair's FPFH matches that lie within "
        "0.1 m under the ground truth (residuals up to 0.1 m; every method is given 0.1 m as its inlier distance). "
        "`nearest`: the paper's kind, as the authors' published stress files have them (their true matches' residuals "
        "reach exactly 1 cm, median 7.6 mm): source keypoints with their nearest point of the full-resolution target "
        "fragment under the truth, residual under 1 cm (every method is given 2 cm, the most two true matches' "
        "distances can differ by). Outliers for each inlier ratio (true / all): `uniform` in the true matches' "
        "bounding boxes, `structured` the descriptor's own wrong matches, `cloud` random points of the two "
        "downsampled clouds paired at random (how the authors' files draw theirs). Means over the pairs; median "
        "point distance: of the true matches' source points under the RANSAC pose on the kept matches against the truth.",
        "",
    ]
    ok = [r for r in rows if not r.get("error")]
    methods = _ordered_methods(rows)
    pairs = sorted({r["pair"] for r in ok})
    if pairs:
        lines += ["Pairs: " + ", ".join(f"`{p}`" for p in pairs), ""]
    metrics = [("inlier_precision", "IP"), ("inlier_recall", "IR"), ("outlier_precision", "OP"), ("outlier_recall", "OR"), ("median_point_distance_m", "median dist m")]
    for truth, kind in itertools.product(("fpfh", "nearest"), ("uniform", "structured", "cloud")):
        mine = [r for r in ok if r["kind"] == kind and r.get("truth", "fpfh") == truth]
        if not mine:
            continue
        ratios = sorted({r["ratio"] for r in mine}, reverse=True)
        distance = mine[0].get("distance", 0.1)
        name = kind if truth == "fpfh" else f"{kind}-{truth}"
        lines += [f"### {kind} outliers, {truth} true matches: IP / IR per inlier ratio", ""]
        table = []
        for method in methods:
            cells: list[Any] = [method]
            for ratio in ratios:
                cell = [r for r in mine if r["method"] == method and r["ratio"] == ratio]
                ip, ir = _mean(r["inlier_precision"] or 0.0 for r in cell), _mean(r["inlier_recall"] for r in cell)
                cells.append(f"{_fmt(ip, 2)} / {_fmt(ir, 2)}" if cell else "-")
            cells.append(_mean(r["seconds"] for r in mine if r["method"] == method))
            table.append(cells)
        ceiling: list[Any] = [f"(ceiling: every true match + the outliers within {distance:g} m of their true position)"]
        for ratio in ratios:
            cell = [r for r in mine if r["ratio"] == ratio and r.get("inlier_precision_ceiling") is not None]
            ceiling.append(f"{_fmt(_mean(r['inlier_precision_ceiling'] for r in cell), 2)} / 1.00" if cell else "-")
        table.append(ceiling + [None])
        lines += _table(["method"] + [f"1/{round(1 / r)}" for r in ratios] + ["mean s"], table)
        plt = _plt()
        fig, axes = plt.subplots(1, len(metrics), figsize=(4 * len(metrics), 3.3))
        for ax, (key, label) in zip(axes, metrics):
            for method in methods:
                xs, ys = [], []
                for ratio in ratios:
                    value = _mean((r[key] or 0.0) if key == "inlier_precision" else r[key] for r in mine if r["method"] == method and r["ratio"] == ratio)
                    if value is not None:
                        xs.append(ratio)
                        ys.append(value)
                if xs:
                    ax.plot(xs, ys, marker="o", label=method)
            ax.set_xscale("log", base=2)
            ax.set_xlabel("inlier ratio")
            ax.set_title(label)
            if key == "median_point_distance_m":
                ax.set_yscale("log")
        axes[0].legend(fontsize=7)
        lines += [f"![{name} outliers]({_save(fig, out_dir, f'outliers_{name}.png')})", ""]
    return lines


def _speed(rows: list[dict[str, Any]], out_dir: Path) -> list[str]:
    lines = [
        "## Speed (each stage against its reference, same task, same process)",
        "",
        "Speed cases run one at a time in the main process after every other case, with the machine's default thread "
        "counts. Ratio = ours / reference (below 1: ours is faster).",
        "",
    ]
    ok = [r for r in rows if not r.get("error")]
    table = [
        [r["method"], r["num_input"], r["seconds"] * 1e3, r.get("reference", "-"), r["reference_seconds"] * 1e3, r["ratio_to_reference"], r["seconds_per_match"] * 1e6]
        for r in ok
    ]
    lines += _table(["stage", "N", "ours ms", "reference", "reference ms", "ratio", "us / item"], table)
    if ok:
        plt = _plt()
        fig, ax = plt.subplots(figsize=(6, 3.4))
        for stage, group in _by(ok, "method").items():
            group = sorted(group, key=lambda r: r["num_input"])
            ax.plot([r["num_input"] for r in group], [r["ratio_to_reference"] for r in group], marker="o", label=stage[0])
        ax.axhline(1.0, color="grey", lw=0.8)
        ax.set_xscale("log")
        ax.set_xlabel("N")
        ax.set_ylabel("ours / reference time")
        ax.legend(fontsize=7)
        lines += [f"![speed ratios]({_save(fig, out_dir, 'speed.png')})", ""]
    return lines


def _descriptors(rows: list[dict[str, Any]], out_dir: Path) -> list[str]:
    lines = [
        "## Descriptors",
        "",
        "Same keypoints for every descriptor (the pipeline's default: every voxel-downsampled point, at most 5,000), "
        "same pairs. Putative (mutual) precision and recall at 0.1 m (recall: of the source keypoints with a target "
        "keypoint within 0.1 m under the truth); feature-match recall: pairs whose precision exceeds 5%; registration "
        "recall (RMSE < 0.2 m) with RMBP (the pipeline's defaults) and without it (the same solver on every nearest "
        "match), and with RMBP followed by the optional ICP refinement (`RefineConfig(icp=True)`, point-to-plane on the keypoints; "
        "off by default, so the recall with RMBP is the target's figure); median RMSE over the group's pairs, failures included; time per 1,000 descriptors (MVDesc and TFeat: frames read, views chosen, patches cut and the network). "
        "MVDesc runs only where the fragments have RGB-D frames (the 7-Scenes sequence pairs). `mvdesc-32` (shipped: "
        "upright patches of 0.2 m half-side) and `mvdesc-32-centroid` (the same, patches turned to their intensity "
        "centroid) each continued `mvdesc-32-r12` (0.12 m, centroid-turned: the first model) for the same 85 minutes. "
        "`mvdesc-32-pool` (view pooling) was trained as `mvdesc-32` was: `mvdesc-32-pool-r12` (like `mvdesc-32-r12`), "
        "then from its weights the same 3,622 steps of upright 0.2 m patches. The other ablations were trained like "
        "`mvdesc-32-r12`: `mvdesc-32-step400` (its snapshot) and "
        "`mvdesc-32-pool-step400` (a 400-step view-pooling run) have the budget of `mvdesc-128` and `mvdesc-32-single`; "
        "`mvdesc-32-tfeat-step400` is the same architecture on TFeat's tower, started from TFeat's Liberty "
        "weights, after 400 steps of the same settings. `mvdesc-32`, `mvdesc-32-centroid`, `mvdesc-32-pool`, "
        "`mvdesc-32-single` and `mvdesc-128` carry a learned whitening fitted on their own training tracks (frames 0-599); `mvdesc-32-raw` "
        "and `mvdesc-32-pool-raw` are the same two networks without it; `mvdesc-32-jitter3` and `mvdesc-32-pool-jitter3` "
        "(candidates, not the default) each continued its `-raw` network for 1,846 steps with a pixel jitter of 3 image "
        "pixels in place of 1 (`--pixel-jitter 3`), then were whitened the same way; "
        "`mvdesc+fpfh` unites both "
        "descriptors' putative matches before the filter.",
        "",
    ]
    ok = [r for r in rows if not r.get("error")]
    table = []
    for (method, dataset, split), mine in sorted(_by(ok, "method", "dataset", "split").items(), key=lambda item: (item[0][1], item[0][2], item[0][0])):
        table.append(
            [
                method,
                dataset,
                split,
                len(mine),
                _mean(r["putative_precision"] for r in mine),
                _mean(r.get("putative_recall") for r in mine),
                sum(r["feature_match"] for r in mine) / len(mine),
                _mean(float(bool(r.get("success"))) for r in mine),
                _mean(float(bool(r.get("success_no_filter"))) for r in mine),
                _median(r.get("rmse_m") for r in mine),
                _mean(float(bool(r.get("success_icp"))) for r in mine) if any("success_icp" in r for r in mine) else None,
                _median(r.get("rmse_m_icp") for r in mine),
                _mean(r["seconds_per_1000"] for r in mine),
                _mean(r.get("seconds_registration") for r in mine),
            ]
        )
    lines += _table(
        ["descriptor", "data", "split", "pairs", "mean precision", "mean recall", "feature-match recall", "recall with RMBP",
         "recall without", "median RMSE with RMBP (m)", "recall with RMBP + ICP", "median RMSE with RMBP + ICP (m)",
         "s / 1000 descriptors", "s registration"],
        table,
    )  # fmt: skip
    return lines


def _hpatches(rows: list[dict[str, Any]], out_dir: Path) -> list[str]:
    lines = [
        "## HPatches (the paper's table 1)",
        "",
        "One sequence (see the case column): Harris keypoints of image 1 carried to images 2-6 by the homographies, "
        "six warped patches per keypoint split (seeded) into two halves of three; single-view descriptors (TFeat, "
        "`mvdesc-32-single`) describe a half by its first patch. Verification, matching and retrieval mAP as defined in "
        "`rmbp_rs.bench.hpatches`. The paper reports MVDesc-32 at 0.921 verification mAP on the full HPatches "
        "benchmark; one sequence is not that benchmark.",
        "",
    ]
    ok = [r for r in rows if not r.get("error")]
    table = [
        [r["method"], r["case"], r["num_input"], r["verification_map"], r["matching_map"], r["retrieval_map"], r["seconds"]]
        for r in sorted(ok, key=lambda r: -r["matching_map"])
    ]
    lines += _table(["descriptor", "case", "keypoints", "verification mAP", "matching mAP", "retrieval mAP", "seconds"], table)
    return lines


# Which data each default was chosen on, so that a reader can tell a tuned-on figure from a
# held-out one (keep in step with config.py / pipeline/config.py when a default changes).
PROVENANCE = """## What the defaults were tuned on

- `RMBPConfig` (cascade, k, caps, threshold 0.52, refine rounds): the stress protocol on the 3DMatch demo pair
  (`3dmatch-demo-pair`, not in this harness's default data); `rigid_tolerance = 0.2` also looked at the stress
  protocol on the `3dmatch-redkitchen` 4->0 pair, so that pair's correspondence and outlier rows are not held out.
- `RMBPConfig.rigid_distance` and `consensus_distance` (the `rmbp` rows of the correspondence and outlier suites:
  0.75 x and 1 x the suite's 0.1 m): chosen on the stress generator with 2 cm of added noise (demo pair). The
  pipeline keeps the relative test and no consensus step (`FilterConfig`), chosen on 90 pairs of six generated
  rooms (`benches/tune_verdict.py`).
- `SolveConfig` (consensus `nearest`, `unkept_weight = 0.02`, `verify = "fitness"`, 32 hypotheses): chosen while
  looking at the 17 pairs above 30% overlap of `7scenes-redkitchen` frames 600-999 (issue 3), which are this
  harness's 3DMatch-split pairs of that sequence. Those rows measure the pipeline on data it was tuned on.
  The verdict's margin test (`SolveConfig.min_margin`, default 0.5, with `rival_support_ratio = 1.0`: the chosen
  pose must fit the keypoints twice as well as the best pose of another basin with at least its support;
  `ours-no-margin` turns it off, `ours-margin-0.3` is the earlier opt-in setting, 0.3 with ratio 0.85) was tuned on
  the generated rooms, where every threshold in 0.27-0.96 and every ratio up to 1.0 gave the same verdict. 0.5
  and 1.0 were chosen after an earlier run of this harness had shown a wrong 10-30% pose at margin 0.41 and a
  right pose above 30% with a rival of 0.91x its support, so those pairs' verdict figures are not held out from
  these two choices.
  The verdict's planarity test (`SolveConfig.min_thickness_factor = 0.5`: the chosen pose's support must extend
  half a voxel out of its best-fitting plane; `ours-no-thickness` turns it off, `ours-no-verdict` turns off every
  test) was added after this harness had shown a wrong 10-30% pose (`900->650`, one true match of 502) whose
  support lay 0.1-0.2 voxels out of one plane (in two runs), while every right pose here extended 1.1 voxels or more; so that
  pair's verdict is not held out from it. On the generated rooms (the tuning data, `benches/tune_verdict.py
  --seeds 1,2,3,4,5,6`, 180 pairs) every right pose's support extends 1.41 voxels or more (165 poses), so no
  threshold up to 1.4 gives up a right pose there; 0.5 is the cautious end of that range, set by the keypoints'
  spacing (one voxel), not fitted to a pair. `ours-thickness-1.0` is a candidate tuned on the same rooms' pairs
  cut apart (163 pairs with no shared surface, the tuning counterpart of this report's "Pairs that share no
  surface"): as bare clouds (`ours-no-free-space`) 34 wrong poses converged there at 0.5 and 22 at 1.0, with
  none of the 180 overlapping pairs' right poses given up (with the free-space test: 9 and 4); 1.0 rather than
  the rooms' 1.4 kept clear of the 1.1 voxels this harness's thinnest right pose had shown in an earlier run.
  Judged here, it refused no more (0.5 refuses all 26 pairs cut apart) and gave up a right 10-30% pose, so it
  is not the default. This report's 7-Scenes pairs cut apart had been registered once before the candidate,
  with 0.5 (a scratch run: 1 of 25 wrong poses converged as bare clouds, 0 of 25 as fragments); that run
  prompted the rooms' pairs cut apart. On those 180 pairs the margin test gives up 2 right poses (margins
  0.094 and 0.124, both in the rooms of seeds 4-6, rendered after the threshold was set): 163 right of 171
  converged, against 165 right of 180 converged without the verdict's tests (165/180 right poses either way).
  The verdict's free-space test (`SolveConfig.max_free_space = 0.15`: at most 15% of each cloud's projections
  into three of the other fragment's depth frames may lie in front of the measured surface; RGB-D fragments
  only, so here the 7-Scenes pairs, which `ours` receives as Fragments with their depth frames, as no peer does;
  `ours-no-free-space` turns it off) was built after this harness had shown the wrong 10-30% pose `850->700`
  (95 deg off, margin 0.68) reported as converged. Its idea was first checked on one harness pair, `650->600`
  (its test in `tests/test_trust.py`: 0.021 under the truth, 0.21-0.79 under poses turned or shifted by hand).
  Its bound was first set on the 180 room pairs (`benches/tune_verdict.py`: right poses at most 0.043, wrong ones
  0.049-0.423, so 0.05), then raised to 0.15 after this harness's rows showed real right poses up to 0.08 and
  wrong ones from 0.26 (0.05 gave up 10 of the 22 right 7-Scenes poses; `ours-free-space-0.05` is that held-out
  choice, kept beside). So the 7-Scenes verdict figures of `ours` are tuned on for this test; on the rooms 0.15
  gives 163 right of 166 converged, against 163 of 171 without it. A runner-up that fails the free-space test no
  longer counts against the margin: added after this harness had shown the right 10-30% pose `950->650` given up
  to a rival with 44% violation, and checked on the rooms before the harness ran it (165 right of 168 converged,
  none given up, against 163 of 166); so that pair's verdict is not held out from it either.
- Two engine rules of 2026-12-17 were prompted by rows of this harness's outlier suite, and checked on the demo
  pair's stress sets (uniform and cloud outliers, 1/16 ... 1/512, 3-5 seeds: IP and IR moved by at most 0.06,
  mostly 0.00-0.01), not fitted to them. The cascade's halving cut may drop a large group of equal beliefs
  (matches without evidence) when that lands nearer the half: a cloud-outlier set at 1/512 took 51 s, 40 rounds.
  The consensus step's unkept matches together weigh at most as much as the kept ones: the `nearest` uniform set
  of `650->600` at 1/512 had lost a pose RMBP had found (22 kept, all true, among 76,778 unkept at 0.02 each).
  So that pair's 1/512 `rmbp` row is not held out from the second rule. A third: the consensus step also runs a
  plain RANSAC over all matches (1M hypotheses at most) and keeps the better supported pose, after the `nearest`
  structured sets had lost the pose from 1/32 (RMBP kept no true match there) while `engine-ransac` found it; on
  the demo pair's sets it changed nothing (5 seeds, within 0.01). So the structured `rmbp` rows are not held out
  from it.
- The engine's far-radius subsample is drawn over a canonical order of each cloud's points (by their nearest
  distances) instead of the row order, so that a permutation of the matches leaves the beliefs unchanged (a
  property the issue asked for, not a tuning). On the demo pair's stress sets (3 seeds, 1/16 ... 1/512) IP and IR
  moved within seed noise. In this harness the new draw turned the 3DMatch-split pair `750->650` into a pose
  0.3 m off reported converged (17/18; 4/9 at 10-30%); with three other seeds of the draw both splits came out
  18/18 and 5/9, as the old draw had. So the pipeline (`FilterConfig.rmbp`) now asks for exact far radii up to
  20,000 points (every default match set), which leaves no draw to depend on: prompted by that pair, checked on
  the generated rooms before the harness ran it (79 of 90 registered against 78 with the estimate, 78 right of
  81 converged either way). The `ours` rows are therefore not held out from this choice; `ours-far-estimate`
  is the estimate beside them.
- Where the rows of this project's own `benches/REPORT.md` come from (2026-12-18, one machine; a report of other
  runs has its commands above instead): `outliers`, `correspondences` and `hpatches` from the run of
  09:56-10:30, their rows of the methods that use the engine's far-radius estimate rerun at 11:35-12:02 on the
  engine of that day; `speed` from 21:01-21:06, alone, on the engine that now lands but for the per-call stop
  flags a review asked for afterwards (bookkeeping only; the evening's changes, Ctrl-C checks, RANSAC's unit
  and weight sums, change no result at these scales: a power of two rescales exactly); `registration` from the runs of 20:48 (the peers, on the pairs cut apart too) and
  20:56 (every `ours` row, rerun once `ours-thickness-1.0` had been judged and left out of the defaults);
  `descriptors` computed at 15:42-15:59 on the code of that afternoon, which (a) gives a keypoint no frame sees an MVDesc stand-in that cannot enter a mutual match (the
  stand-ins had come from one seeded stream on both sides, so the k-th unseen keypoints of the two fragments
  matched each other at distance 0: 152 wrong matches of 1,014 on `650->600`; every MVDesc row moved, FPFH's
  did not; the fix follows from the stand-in's stated purpose, no figure was tuned), and (b) reads the planarity
  test's support from both clouds (below). The `descriptors` rows were computed with the generated-room check of
  (b) running beside them, so their times per 1,000 descriptors are inflated; `benches/bench_mvdesc.py` alone
  gives the speed figure. The `descriptors` rows here are their rerun of 17:29-17:32 on those cached descriptors
  (`/tmp/h26`), which adds the recall with RMBP + ICP and the median RMSE; precision, recall, success and RMSE
  equal the 15:42 run's, the times per 1,000 are within 0.03 s of them (two workers had described the same
  fragment at once, and the cache kept the last one's time), and `converged` differs on 5 rows (same poses),
  since the rerun has the margin test's rivals from the target (below).
- The planarity test reads the support of both directions (each source keypoint's nearest target descriptor,
  and each target keypoint's nearest source descriptor) and keeps the thinner: prompted by `650->900` as bare
  clouds (the reverse of this harness's `900->650`), whose wrong pose had 3.97 cm of support forward and 0.59 cm
  backward. The threshold is unchanged; on the generated rooms (180 pairs) every figure stayed the same (162 right
  of 165 converged; right poses' support now 1.34 voxels or more). No pair of this harness changed its verdict.
- The margin test looks for rivals from the target too (`SolveConfig.rivals_both_ways`; `ours-rivals-one-way` is
  the earlier verdict): prompted by `600->800` as bare clouds (the reverse of this harness's `800->600`), a wrong
  pose with no rival its way and margin 0.11 the other way. Checked on the generated rooms before this harness ran
  it: `ours` 161 right of 163 converged (162 of 165 one way), without the free-space test (as for bare clouds) 158
  of 164 (162 of 172): four right poses given up for four wrong ones caught. No pair of this harness changed its
  verdict; bare clouds both ways (`benches/RESULTS.md`): 8 right of 8 converged at 10-30% (8 of 9 one way). It
  costs a second RANSAC: 0.165 s per pair above 30% against 0.153 one way, 0.71 against 0.43 s at 10-30%.
- Scale-free mode (`rmbp-scale-free`, `RMBPConfig.scale_free()`: ranks only, then the similarity consensus step;
  `rmbp-ranks-only` is the same filter without that step): the step's tolerance is the 99% / 50% quantile ratio
  of 3-D Gaussian residual norms times its median residual (from theory, not tuned); its one tuned constant,
  giving up when that tolerance exceeds 15% of the kept points' spread, was set on the demo pair's stress sets
  (uniform and cloud outliers, 1/4 ... 1/512, seeds 0-2, with and without 2 cm of noise) before the step ran on
  this harness or on the authors' files.
- `RMBPConfig.authors()` keeps matches that repeat a point as nodes: read from the authors' published stress file
  at 1/4 (zlthinker/RMBP `test/3D-3D`), on which their program keeps 149 (this preset now 149, 89 before). Their
  files are not in this harness's data (`benches/authors_files.py` runs them).
- The `nearest` true matches' 1 cm bound is the authors' files' own (their true residuals reach exactly 1 cm);
  the 2 cm inlier distance given to every method on them follows from it (two residuals under 1 cm each).
- Held out from every choice but the verdict's thresholds (above): the 9 pairs of 10-30% overlap of
  `7scenes-redkitchen` 600-999 (the 3DLoMatch split), and the structured-outlier sets.
- `7scenes-redkitchen` frames 0-599 (MVDesc training data) are never evaluated: the harness refuses them unless
  `--allow-training-frames` is given, and then this report says so at its top.
- MVDesc (`descriptors` and `hpatches` rows): every model was trained on `7scenes-redkitchen` frames 0-599
  only. The first model's settings (support radius 0.12 m, centroid-turned patches, the light tower, Adam 1e-3
  for the CPU run, batch 128) were set before any figure on frames 600-999 existed. A dry run of the descriptors
  suite with the 400-step snapshot was looked at on frames 600-999; the only change it led to is in the HPatches
  protocol (patch jitter, added because every descriptor scored above 0.99 without it), not in any model.
  The shipped model's patch settings (upright, 0.2 m) were chosen later, after this suite's figures existed, on
  four pairs of frames 600-999 (650->600, 750->650, 900->800, 950->850) with TFeat's fixed weights, which no
  one here trained; upright against centroid-turned was then decided on those four pairs and on the held-out
  training tracks with the two continuation runs. Those four pairs are among this suite's 26, so the
  descriptors suite is not wholly held out from that choice.
  `mvdesc-32-tfeat-step400` (TFeat's tower started from its Liberty weights, the shipped run's settings) was
  tried because TFeat's own weights had matched the shipped model on these pairs; its run was stopped at
  step 1000, when its held-out-track accuracy (training frames) had fallen behind the shipped run's at equal
  steps (0.597 against 0.625), before any of its figures on frames 600-999 existed; only its step-400 copy
  is reported, as an equal-budget ablation, and the shipped default did not change.
  The learned whitening that `mvdesc-32`, `mvdesc-32-centroid`, `mvdesc-32-pool`, `mvdesc-32-single` and `mvdesc-128` carry is
  fitted on their own training tracks (frames 0-599) only; it was adopted after its effect on the same four
  pairs (mean precision 0.336 -> 0.359 for `mvdesc-32`, against 0.344 -> 0.346 for view pooling; learned
  whitening was the one variant kept of four tried there: unsupervised PCA whitening lowered it to 0.329,
  and shrinking the eigenvalues' power helped less), and it is applied alike to every variant it is compared with.
"""

_SECTIONS: dict[str, Callable[[list[dict[str, Any]], Path], list[str]]] = {
    "registration": _registration,
    "correspondences": _correspondences,
    "outliers": _outliers,
    "speed": _speed,
    "descriptors": _descriptors,
    "hpatches": _hpatches,
}


def _on_training_frames(case: str) -> bool:
    """Whether a case name (`7scenes-redkitchen:A:B/...`) reads frames 0-599 of that sequence."""
    head = case.rsplit("/", 1)[0].split(":")
    if len(head) != 3 or not head[0].endswith("7scenes-redkitchen") or not head[1].isdigit():
        return False
    return int(head[1]) < 600


def _read_runs(path: Path) -> list[dict[str, Any]]:
    """The run records of `runs.jsonl` (one JSON object per line; a damaged line is skipped)."""
    runs = []
    if path.is_file():
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                entry = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(entry, dict):
                runs.append(entry)
    return runs


def build_report(out_dir: str | Path) -> Path:
    """Writes `OUT/report.md` (and its plots) from the rows in `OUT/results.jsonl`."""
    from rmbp_rs._core import InvalidInputError

    out = Path(out_dir)
    rows = read_rows(out / "results.jsonl")
    if not rows:
        raise InvalidInputError(f"DIR: {str(out)!r} holds no results.jsonl rows to report")
    unknown = sorted({str(r["suite"]) for r in rows} - set(_SECTIONS))
    if unknown:
        raise InvalidInputError(f"DIR: {str(out / 'results.jsonl')!r} holds rows of no suite this harness has ({', '.join(unknown)})")
    runs = _read_runs(out / "runs.jsonl")
    lines = ["# rmbp_rs benchmark report", ""]
    on_training = sorted({str(r["case"]) for r in rows if _on_training_frames(str(r["case"]))})
    if on_training:
        lines += [
            f"**Not a result: {len(on_training)} case(s) read `7scenes-redkitchen` frames 0-599, MVDesc's training data "
            f"(run with `--allow-training-frames`), e.g. `{on_training[0]}`.**",
            "",
        ]
    machines = list({json.dumps(run["machine"], sort_keys=True): run["machine"] for run in runs if isinstance(run.get("machine"), dict)}.values())
    if not machines:
        lines += ["Machine: not recorded (no runs.jsonl beside the results).", ""]
    for number, seen in enumerate(machines, start=1):
        # Rows merged from runs on several machines: each machine is named (the runs list says which ran what).
        label = "Machine" if len(machines) == 1 else f"Machine {number} of {len(machines)}"
        lines += [
            f"{label}: {seen.get('cpu')}, {seen.get('cores')} cores, {seen.get('memory_gib')} GiB, {seen.get('system')}, Python {seen.get('python')}.",
            "",
            "Versions: " + "; ".join(f"{k} {v}" for k, v in dict(seen.get("versions") or {}).items()),
            "",
        ]
    if runs:
        lines += ["Commands (every run that wrote rows here):", ""]
        lines += [f"- `{run.get('command')}` ({run.get('started')}, {run.get('workers')} worker(s), backend {run.get('backend')})" for run in runs]
        lines.append("")
    lines += PROVENANCE.splitlines() + [""]
    for suite, section in _SECTIONS.items():
        mine = [r for r in rows if r["suite"] == suite]
        if not mine:
            continue
        try:
            lines += section(mine, out)
        except KeyError as missing:
            raise InvalidInputError(f"DIR: a {suite} row of {str(out / 'results.jsonl')!r} lacks the field {missing}; it was not written by this harness") from None
        errors = _errors(mine)
        if errors:
            lines += ["Cases that did not run or failed (listed, never dropped):", ""] + errors + [""]
    path = out / "report.md"
    temporary = path.with_name(".report.md.tmp")
    temporary.write_text("\n".join(lines) + "\n", encoding="utf-8")
    temporary.replace(path)
    return path
