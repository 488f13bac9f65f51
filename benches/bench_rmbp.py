"""RMBP time and peak memory at N = 1k, 5k, 50k, 500k stress matches.

    .venv/bin/python benches/bench_rmbp.py [--sizes 1000 5000 50000 500000]

Matches: 1% true matches between a generated room scan and its moved copy, the rest uniform
outliers in the bounding boxes (the stress protocol). Each size runs in a fresh subprocess so that
its peak resident memory (ru_maxrss) is its own; the memory of the inputs and of the Python
process before the call is subtracted. Reference in the same run: Open3D's k-NN search
(open3d.core.nns, k = 10) over the same points of both clouds, the cheapest ingredient any such filter
needs; and one round of the paper's RMBP (`RMBPConfig(cascade=False)`: one graph, one BP, the
paper's k and caps) on the same matches, the floor of the method itself without this library's
cascade. Targets (issue 2): 5k in <= 10 ms; growth linear in N; 500k within 2 s and 1 GiB.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _machine import describe  # noqa: E402

CHILD = r"""
import dataclasses, json, resource, sys
import numpy as np
import rmbp_rs
from rmbp_rs.demo import synthetic_room, rotation_about
from rmbp_rs.stress import stress_matches, transform_points, match_quality
size, repeats = int(sys.argv[1]), int(sys.argv[2])
sys.path.insert(0, sys.argv[3])
from _machine import timed
room = synthetic_room(0, density=4000.0)
T = np.eye(4); T[:3, :3] = rotation_about(np.array([0.2, 1.0, 0.5]), 30.0); T[:3, 3] = [0.4, -0.3, 0.2]
true = max(2, size // 100)
m = stress_matches(room, transform_points(T, room), T, inlier_ratio=true / size, num_inliers=true, seed=1)
ps, pt = m.points_source[:size], m.points_target[:size]
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
seconds, r = timed(lambda: rmbp_rs.rmbp(ps, pt), repeats)
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
q = match_quality(r.inliers, m.is_inlier[:size])
one_round = dataclasses.replace(rmbp_rs.RMBPConfig(), cascade=False)
one_round_seconds, _ = timed(lambda: rmbp_rs.rmbp(ps, pt, config=one_round), repeats)
import open3d.core as o3c
def knn_pass():
    for cloud in (ps, pt):
        points = o3c.Tensor(np.ascontiguousarray(cloud))
        search = o3c.nns.NearestNeighborSearch(points)
        search.knn_index()
        search.knn_search(points, 10)
reference_seconds, _ = timed(knn_pass, max(1, repeats // 3))
print(json.dumps({"n": size, "seconds": seconds, "peak_extra_mib": (peak - before) / 1024,
    "reference_seconds": reference_seconds, "one_round_seconds": one_round_seconds, "ip": q.inlier_precision, "ir": q.inlier_recall,
    "iterations": r.iterations, "compatible": r.num_compatible, "incompatible": r.num_incompatible}))
"""


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 5000, 50000, 500000])
    args = parser.parse_args()
    print(describe(("numpy", "rmbp_rs", "open3d-cpu")))
    print("inputs: stress matches on a generated room (1% true), default RMBPConfig")
    rows = []
    for size in args.sizes:
        repeats = 21 if size <= 5000 else (5 if size <= 50000 else 3)
        out = subprocess.run([sys.executable, "-c", CHILD, str(size), str(repeats), str(Path(__file__).parent)], capture_output=True, text=True, check=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print(f"{'N':>8} {'rmbp ms':>10} {'us/match':>9} {'peak MiB':>9} {'kNN ref ms':>11} {'rmbp/ref':>9} {'1 round ms':>11} {'IP':>6} {'IR':>6}")
    for row in rows:
        print(
            f"{row['n']:>8} {row['seconds'] * 1e3:>10.2f} {row['seconds'] / row['n'] * 1e6:>9.3f} {row['peak_extra_mib']:>9.1f} "
            f"{row['reference_seconds'] * 1e3:>11.2f} {row['seconds'] / row['reference_seconds']:>9.2f} {row['one_round_seconds'] * 1e3:>11.2f} {row['ip']:>6.3f} {row['ir']:>6.3f}"
        )
    by_n = {row["n"]: row for row in rows}
    if 5000 in by_n:
        ms = by_n[5000]["seconds"] * 1e3
        print(f"target 5k <= 10 ms: {ms:.2f} ms -> {'met' if ms <= 10 else 'NOT met'} "
              f"(one round without the cascade: {by_n[5000]['one_round_seconds'] * 1e3:.2f} ms)")
    if 500000 in by_n:
        row = by_n[500000]
        print(f"target 500k <= 2 s and <= 1 GiB: {row['seconds']:.2f} s, {row['peak_extra_mib']:.0f} MiB -> "
              f"{'met' if row['seconds'] <= 2 and row['peak_extra_mib'] <= 1024 else 'NOT met'}")
    if 5000 in by_n and 500000 in by_n:
        growth = (by_n[500000]["seconds"] / 500000) / (by_n[5000]["seconds"] / 5000)
        print(f"growth: time per match at 500k / at 5k = {growth:.2f} (1.0 = linear)")


if __name__ == "__main__":
    main()
