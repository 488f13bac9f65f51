"""Registration recall of the pipeline's solve-stage variants on the 17 7-Scenes pairs of
`tests/test_registration_recall.py` (redkitchen frames 600-999, 8 fragments of 50 frames, pairs
with ground-truth overlap above 30%, FPFH on 5 cm keypoints, correct when the RMSE of
ground-truth correspondences is below 0.2 m). Only our pipeline runs; Open3D's recall is in the test.

    .venv/bin/python benches/bench_solve_ablation.py [--cache DIR]

Variants (`SolveConfig` fields): the default; picking the most supported hypothesis instead of
the best keypoint fitness; sampling from the kept matches only; support counted over the mutual
matches (the solve stage before issue 3 was met).
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _machine import describe  # noqa: E402

from rmbp_rs.evaluation import correspondence_rmse, fpfh_features  # noqa: E402
from rmbp_rs.fragments import build_fragment, fragment_ground_truth, fragment_overlap  # noqa: E402
from rmbp_rs.pipeline import RegistrationConfig, SolveConfig, register  # noqa: E402

SEQUENCE = Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes-redkitchen"
VARIANTS = {
    "default (fitness, nearest, unkept_weight 0.02)": SolveConfig(),
    "verify='support'": SolveConfig(verify="support"),
    "unkept_weight=0 (kept matches only)": SolveConfig(unkept_weight=0.0),
    "consensus='putative' (mutual matches)": SolveConfig(consensus="putative"),
}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--cache", default="/tmp/rmbp-cache", help="fragment cache folder")
    args = parser.parse_args()
    print(describe(("numpy", "rmbp_rs", "open3d-cpu")))
    fragments = [build_fragment(SEQUENCE, (start, start + 50), cache_dir=args.cache) for start in range(600, 1000, 50)]
    features = [fpfh_features(np.asarray(f.points), 0.05) for f in fragments]
    pairs = [(b, a) for a, b in itertools.combinations(range(len(fragments)), 2) if fragment_overlap(fragments[a], fragments[b], direction="min") > 0.3]
    print(f"inputs: {len(pairs)} pairs of {SEQUENCE.name} fragments (frames 600-999)")
    for name, solve in VARIANTS.items():
        config = RegistrationConfig(solve=solve)
        failed, seconds = [], 0.0
        for b, a in pairs:
            (kp_b, desc_b), (kp_a, desc_a) = features[b], features[a]
            start = time.perf_counter()
            result = register(kp_b, kp_a, keypoints=(kp_b, kp_a), descriptors=(desc_b, desc_a), config=config)
            seconds += time.perf_counter() - start
            truth = fragment_ground_truth(fragments[a], fragments[b])
            points_b, points_a = np.asarray(fragments[b].points), np.asarray(fragments[a].points)
            rmse = correspondence_rmse(points_b, points_a, result.T_target_source, truth) if result.converged else float("inf")
            if not rmse < 0.2:
                failed.append(f"{b}->{a}")
        print(f"{name:<48} recall {len(pairs) - len(failed)}/{len(pairs)}  {seconds:.2f} s  failed: {', '.join(failed) or '-'}")


if __name__ == "__main__":
    main()
