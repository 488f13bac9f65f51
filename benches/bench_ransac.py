"""rmbp_rs.ransac against Open3D's correspondence RANSAC, side by side, same inputs and iterations.

    .venv/bin/python benches/bench_ransac.py [--iterations 10000 100000] [--ratios 4 16]
        [--repeats 5] [--open3d-repeats 1] [--open3d-budget 120]

Inputs: 5000 correspondences. Inliers: points of a wavy 4 m x 3 m surface, mapped by a known rigid
transform (30 deg about (0.3, 0.5, 0.8), t = (1, -0.5, 0.3) m) plus 1 cm Gaussian noise per axis.
Outliers: a surface source point paired with a target uniform in the inliers' bounding box.
Threshold (max_correspondence_distance) 5 cm.

Matching the iteration count: both run with confidence = 1.0, which disables the early stop on
both sides (Open3D: log(1 - 1) = -inf makes its estimate infinite, so it "consumes all the
iterations", as its source says; rmbp_rs: `iterations` is checked to equal `max_iterations`).
ransac_n = 3 and point-to-point estimation without scaling on both sides.

Pairs compared:
  * "no checker": Open3D with checkers=[] against rmbp_rs with edge_length_ratio=None (run only when
    the installed rmbp_rs.RansacConfig has that field);
  * "edge 0.9": Open3D with CorrespondenceCheckerBasedOnEdgeLength(0.9) against rmbp_rs with its
    edge-length pre-check at 0.9 (rmbp_rs's default).
What each scores differs: Open3D evaluates every hypothesis by a KD-tree nearest-neighbour search of
the whole transformed source cloud in the target cloud; rmbp_rs counts correspondences with
|T p - q| < threshold, the usual RANSAC score for given correspondences. Both report the best.

Open3D runs that would exceed --open3d-budget seconds (predicted linearly from its run at the
smallest iteration count) are skipped and printed as such, never extrapolated into a ratio.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _machine import describe, timed  # noqa: E402

from rmbp_rs.demo import rotation_about  # noqa: E402
from rmbp_rs.stress import pose_errors  # noqa: E402

N = 5000
THRESHOLD = 0.05
TARGET_SPEEDUP = 10.0



def make_matches(inlier_every: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(points_source, points_target, is_inlier, T_target_source) for one inlier ratio."""
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = rotation_about(np.array([0.3, 0.5, 0.8]), 30.0)
    T[:3, 3] = [1.0, -0.5, 0.3]
    xy = rng.uniform([0.0, 0.0], [4.0, 3.0], size=(N, 2))
    source = np.c_[xy, 0.5 * np.sin(1.3 * xy[:, 0]) * np.cos(0.9 * xy[:, 1])]
    target = source @ T[:3, :3].T + T[:3, 3] + rng.normal(0.0, 0.01, size=(N, 3))
    is_inlier = np.arange(N) % inlier_every == 0
    lo, hi = target[is_inlier].min(0), target[is_inlier].max(0)
    target[~is_inlier] = rng.uniform(lo, hi, size=((~is_inlier).sum(), 3))
    return source, target, is_inlier, T




def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, nargs="+", default=[10_000, 100_000])
    parser.add_argument("--ratios", type=int, nargs="+", default=[4, 16], help="inlier ratio 1/r")
    parser.add_argument("--repeats", type=int, default=5, help="rmbp_rs runs per case (median)")
    parser.add_argument("--open3d-repeats", type=int, default=1, help="Open3D runs per case (median)")
    parser.add_argument("--open3d-budget", type=float, default=120.0, help="skip Open3D runs predicted longer (s)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    import open3d as o3d

    import rmbp_rs

    print(describe(("numpy", "open3d-cpu", "rmbp_rs")))
    core = getattr(rmbp_rs, "_core", None)
    if core is not None and hasattr(core, "num_threads"):
        print(f"rmbp_rs threads: {core.num_threads()}; Open3D: TBB default (all cores)")
    print(
        f"inputs: {N} correspondences, inlier ratios {', '.join(f'1/{r}' for r in args.ratios)}, 1 cm noise, "
        f"threshold {THRESHOLD} m, iterations {args.iterations}, confidence 1.0 on both sides (no early stop)"
    )

    reg = o3d.pipelines.registration
    try:
        rmbp_rs.RansacConfig(edge_length_ratio=None)
        variants = [("no checker", None), ("edge 0.9", 0.9)]
    except TypeError:
        print("note: rmbp_rs.RansacConfig has no edge_length_ratio; rmbp_rs runs with its default pre-check")
        variants = [("edge 0.9", 0.9)]

    def rmbp_config(iterations: int, edge: float | None):
        fields = dict(max_iterations=iterations, confidence=1.0, seed=args.seed)
        if variants[0][0] == "no checker":
            fields["edge_length_ratio"] = edge
        return rmbp_rs.RansacConfig(**fields)

    rows = []
    for ratio in args.ratios:
        source, target, is_inlier, truth = make_matches(ratio, args.seed)
        pcd_source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source))
        pcd_target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target))
        corres = o3d.utility.Vector2iVector(np.repeat(np.arange(N, dtype=np.int32)[:, None], 2, axis=1))
        for name, edge in variants:
            seconds_per_iteration = None
            for iterations in sorted(args.iterations):
                config = rmbp_config(iterations, edge)
                ours_s, ours = timed(
                    lambda: rmbp_rs.ransac(source, target, max_correspondence_distance=THRESHOLD, config=config),
                    args.repeats,
                )
                assert ours.iterations == iterations, (ours.iterations, iterations)
                checkers = [] if edge is None else [reg.CorrespondenceCheckerBasedOnEdgeLength(edge)]
                criteria = reg.RANSACConvergenceCriteria(iterations, 1.0)

                def open3d_run():
                    return reg.registration_ransac_based_on_correspondence(
                        pcd_source, pcd_target, corres, THRESHOLD,
                        reg.TransformationEstimationPointToPoint(False), 3, checkers, criteria,
                    )

                predicted = None if seconds_per_iteration is None else seconds_per_iteration * iterations
                if predicted is not None and predicted * args.open3d_repeats > args.open3d_budget:
                    o3d_s, o3d_result = None, None
                else:
                    o3d_s, o3d_result = timed(open3d_run, args.open3d_repeats)
                    seconds_per_iteration = o3d_s / iterations
                ours_err = pose_errors(ours.T_target_source, truth)
                true_kept = int(np.count_nonzero(ours.inliers & is_inlier))
                row = {
                    "ratio": ratio, "variant": name, "iterations": iterations, "ours_s": ours_s,
                    "ours_err": ours_err, "ours_inliers": int(ours.inliers.sum()), "true_kept": true_kept,
                    "true": int(is_inlier.sum()), "o3d_s": o3d_s, "predicted": predicted,
                    "o3d_err": None if o3d_result is None else pose_errors(np.asarray(o3d_result.transformation), truth),
                }
                rows.append(row)
                print_row(row)

    print("\nsummary (median seconds; ratio = Open3D / rmbp_rs at the same iteration count):")
    ratios = []
    for row in rows:
        if row["o3d_s"] is None:
            print(f"  1/{row['ratio']:<3} {row['variant']:<10} {row['iterations']:>7} it: rmbp_rs {row['ours_s']:.4f} s, "
                  f"Open3D skipped (predicted {row['predicted']:.0f} s)")
            continue
        speedup = row["o3d_s"] / row["ours_s"]
        ratios.append(speedup)
        print(f"  1/{row['ratio']:<3} {row['variant']:<10} {row['iterations']:>7} it: rmbp_rs {row['ours_s']:.4f} s, "
              f"Open3D {row['o3d_s']:.3f} s, ratio {speedup:.0f}x")
    if ratios:
        met = min(ratios) >= TARGET_SPEEDUP
        print(f"target >= {TARGET_SPEEDUP:.0f}x faster than Open3D: {'MET' if met else 'NOT MET'} "
              f"(smallest ratio {min(ratios):.0f}x over {len(ratios)} measured cases)")
    return 0


def print_row(row: dict) -> None:
    dr, dt = row["ours_err"]
    head = f"1/{row['ratio']} {row['variant']}, {row['iterations']} iterations:"
    print(f"{head}\n  rmbp_rs {row['ours_s']:.4f} s, rotation error {dr:.3f} deg, translation error {dt * 100:.2f} cm, "
          f"{row['ours_inliers']} inliers ({row['true_kept']}/{row['true']} true)")
    if row["o3d_s"] is None:
        print(f"  Open3D  skipped: predicted {row['predicted']:.0f} s is over the budget")
    else:
        dr, dt = row["o3d_err"]
        print(f"  Open3D  {row['o3d_s']:.3f} s, rotation error {dr:.3f} deg, translation error {dt * 100:.2f} cm")


if __name__ == "__main__":
    raise SystemExit(main())
