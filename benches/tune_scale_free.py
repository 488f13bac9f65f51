"""The tuning data of scale-free mode's consensus step (`RMBPConfig.scale_free()`): the stress generator
on the 3DMatch demo pair (not harness data), 150 true matches, seeds 0-2, three kinds of outliers:
`uniform` (the paper's), `noisy` (uniform, with N(0, 2 cm) per axis on the true matches' targets) and
`cloud` (random points of the two clouds paired at random, the authors' kind).

    .venv/bin/python benches/tune_scale_free.py

Prints, per kind and ratio, the mean (and worst) inlier precision / recall of ranks only
(`RMBPConfig(rigid_tolerance=None)`) and of scale-free mode, and the mean time of each call.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _machine import describe  # noqa: E402

import rmbp_rs  # noqa: E402
from rmbp_rs.stress import match_quality, stress_matches  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "3dmatch-demo-pair"
CONFIGS = {"ranks only": rmbp_rs.RMBPConfig(rigid_tolerance=None), "scale-free": rmbp_rs.RMBPConfig.scale_free()}


def outlier_set(src, ref, T, kind: str, denominator: int, seed: int):
    m = stress_matches(src, ref, T, inlier_ratio=1 / denominator, seed=seed)
    p, q, is_true = m.points_source.copy(), m.points_target.copy(), m.is_inlier
    if kind == "noisy":
        q[is_true] += np.random.default_rng(seed + 100).normal(0, 0.02, size=(int(is_true.sum()), 3))
    elif kind == "cloud":
        rng = np.random.default_rng(seed + 7)
        out = ~is_true
        p[out] = src[rng.integers(0, len(src), out.sum())]
        q[out] = ref[rng.integers(0, len(ref), out.sum())]
    return p, q, is_true


def main() -> None:
    print(describe(("numpy", "rmbp_rs")))
    print("inputs: demo pair, 150 true matches, seeds 0-2; mean IP/IR (worst IP/IR), mean seconds")
    src, ref, T = (np.load(DATA / name) for name in ("src.npy", "ref.npy", "gt.npy"))
    for kind in ("uniform", "noisy", "cloud"):
        for denominator in (4, 16, 64, 128, 256, 512):
            cells = []
            for name, config in CONFIGS.items():
                scores, seconds = [], []
                for seed in range(3):
                    p, q, is_true = outlier_set(src, ref, T, kind, denominator, seed)
                    start = time.perf_counter()
                    result = rmbp_rs.rmbp(p, q, config=config)
                    seconds.append(time.perf_counter() - start)
                    quality = match_quality(result.inliers, is_true)
                    scores.append((quality.inlier_precision, quality.inlier_recall))
                s = np.array(scores)
                cells.append(f"{name} {s[:, 0].mean():.3f}/{s[:, 1].mean():.3f} ({s[:, 0].min():.2f}/{s[:, 1].min():.2f}) {np.mean(seconds):.2f} s")
            print(f"{kind:8s} 1/{denominator:<4d} " + "   ".join(cells), flush=True)


if __name__ == "__main__":
    main()
