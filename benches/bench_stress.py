"""The outlier-rejection stress protocol (paper section 5.2): OP, OR, IP, IR of RMBP and the pose
error of RANSAC on the kept matches, against RANSAC alone on all matches (the paper's baseline),
measured in the same run, on the 3DMatch demo pair (the pair the defaults were tuned on) and the
3DMatch redkitchen pair (held out).

    .venv/bin/python benches/bench_stress.py [--seeds 0 1 2 3 4 5] [--ratios 4 8 16 32 64 128 256]

Per ratio and pair: the worst IP and IR over the seeds, the mean OP/OR, and the median over seeds
of the point distance after registration (mean distance of the true matches' source points
under the estimate vs the truth), for RMBP + RANSAC and for RANSAC alone (100k iterations).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _machine import describe  # noqa: E402

import rmbp_rs  # noqa: E402
from rmbp_rs.stress import match_quality, stress_matches, transform_points  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def pairs() -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    import open3d as o3d

    from rmbp_rs.pipeline import read_3dmatch_log

    demo = DATA / "3dmatch-demo-pair"
    kitchen = DATA / "3dmatch-redkitchen"
    bin0 = np.asarray(o3d.io.read_point_cloud(str(kitchen / "cloud_bin_0.ply")).voxel_down_sample(0.01).points)
    bin4 = np.asarray(o3d.io.read_point_cloud(str(kitchen / "cloud_bin_4.ply")).voxel_down_sample(0.01).points)
    return {
        "demo-pair": (np.load(demo / "src.npy"), np.load(demo / "ref.npy"), np.load(demo / "gt.npy")),
        "redkitchen 4->0 (held out)": (bin4, bin0, read_3dmatch_log(kitchen / "gt.log")[(0, 4)]),
    }


def point_distance(T: np.ndarray, T_truth: np.ndarray, points: np.ndarray) -> float:
    return float(np.mean(np.linalg.norm(transform_points(T, points) - transform_points(T_truth, points), axis=1)))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5])
    parser.add_argument("--ratios", type=int, nargs="+", default=[4, 8, 16, 32, 64, 128, 256])
    args = parser.parse_args()
    print(describe(("numpy", "rmbp_rs", "open3d-cpu")))
    print(f"inputs: 150 true matches + uniform outliers, seeds {args.seeds}, default RMBPConfig; RANSAC 0.05 m, 100k iterations")
    print(f"{'pair':<28}{'ratio':>7}{'OP':>7}{'OR':>7}{'IP min':>8}{'IR min':>8}{'dist RMBP':>11}{'dist RANSAC':>13}{'RMBP ms':>9}{'RANSAC ms':>11}")
    for name, (src, ref, T) in pairs().items():
        for denominator in args.ratios:
            rows = []
            for seed in args.seeds:
                m = stress_matches(src, ref, T, inlier_ratio=1 / denominator, seed=seed)
                start = time.perf_counter()
                filtered = rmbp_rs.rmbp(m.points_source, m.points_target)
                rmbp_seconds = time.perf_counter() - start
                q = match_quality(filtered.inliers, m.is_inlier)
                inlier_points = m.points_source[m.is_inlier]
                if q.num_kept >= 3:
                    kept = rmbp_rs.ransac(m.points_source[filtered.inliers], m.points_target[filtered.inliers], max_correspondence_distance=0.05)
                    d_rmbp = point_distance(kept.T_target_source, T, inlier_points)
                else:
                    d_rmbp = float("inf")
                start = time.perf_counter()
                alone = rmbp_rs.ransac(m.points_source, m.points_target, max_correspondence_distance=0.05)
                ransac_seconds = time.perf_counter() - start
                d_ransac = point_distance(alone.T_target_source, T, inlier_points)
                rows.append((q, d_rmbp, d_ransac, rmbp_seconds, ransac_seconds))
            print(
                f"{name:<28}{'1/' + str(denominator):>7}"
                f"{np.mean([r[0].outlier_precision for r in rows]):>7.3f}{np.mean([r[0].outlier_recall for r in rows]):>7.3f}"
                f"{min(r[0].inlier_precision for r in rows):>8.3f}{min(r[0].inlier_recall for r in rows):>8.3f}"
                f"{np.median([r[1] for r in rows]):>11.3f}{np.median([r[2] for r in rows]):>13.3f}"
                f"{np.median([r[3] for r in rows]) * 1e3:>9.1f}{np.median([r[4] for r in rows]) * 1e3:>11.1f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
