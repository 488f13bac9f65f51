"""The tuning data of RMBP's rigidity test and consensus step: the stress generator on the 3DMatch
demo pair (the pair the engine's defaults were tuned on, not harness data), 150 true matches whose
targets carry N(0, 2 cm) of localisation noise per axis, uniform outliers, seeds 0-2.

    .venv/bin/python benches/tune_rigidity.py

Prints the mean inlier precision / recall per ratio for the relative test (the engine default),
scale-free ranks, absolute tolerances of 5 / 7.5 / 10 / 15 cm, and 7.5 cm with the consensus step
at 10 cm.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _machine import describe  # noqa: E402

import rmbp_rs  # noqa: E402
from rmbp_rs.stress import match_quality, stress_matches  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "3dmatch-demo-pair"
CONFIGS = {
    "relative 0.2": rmbp_rs.RMBPConfig(),
    "scale-free": rmbp_rs.RMBPConfig(rigid_tolerance=None),
    **{f"abs {d * 100:g} cm": rmbp_rs.RMBPConfig(rigid_distance=d) for d in (0.05, 0.075, 0.1, 0.15)},
    "abs 7.5 + consensus 10": rmbp_rs.RMBPConfig(rigid_distance=0.075, consensus_distance=0.1),
}


def main() -> None:
    print(describe(("numpy", "rmbp_rs")))
    print("inputs: demo pair, 150 true matches + N(0, 2 cm) per axis on their targets, uniform outliers, seeds 0-2; mean IP / IR")
    src, ref, T = (np.load(DATA / name) for name in ("src.npy", "ref.npy", "gt.npy"))
    print("| ratio | " + " | ".join(CONFIGS) + " |")
    print("|---" * (len(CONFIGS) + 1) + "|")
    for denominator in (4, 16, 64, 128, 256, 512):
        cells = []
        for config in CONFIGS.values():
            ips, irs = [], []
            for seed in range(3):
                m = stress_matches(src, ref, T, inlier_ratio=1 / denominator, seed=seed)
                target = m.points_target.copy()
                target[m.is_inlier] += np.random.default_rng(seed + 100).normal(0, 0.02, size=(int(m.is_inlier.sum()), 3))
                q = match_quality(rmbp_rs.rmbp(m.points_source, target, config=config).inliers, m.is_inlier)
                ips.append(q.inlier_precision)
                irs.append(q.inlier_recall)
            cells.append(f"{np.mean(ips):.2f} / {np.mean(irs):.2f}")
        print(f"| 1/{denominator} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
