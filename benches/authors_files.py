"""The authors' own published stress files through this library's filters.

zlthinker/RMBP (MIT) publishes its stress sets as match files: `test/3D-3D/match_file_inlier_ratio_N.txt`
and `test/match_file_inlier_ratio_N.txt`, 150 true matches (the first 150 rows, both clouds in one
frame, residuals up to 1 cm) and 150 x N outliers (random points of each cloud, paired at random).
Their N is true : outliers, so their "1/4" is 150 of 750 (the harness's 1/5). They are not in
`../shared/data` and this machine cannot fetch them; clone that repository elsewhere and run

    PYTHONPATH=python python benches/authors_files.py RMBP/test/3D-3D/match_file_inlier_ratio_4.txt ...

Prints, per file, the kept count, inlier precision and recall of `RMBPConfig.authors()` (the
preset whose figures the authors' program gives: 97% recall at 1/4, 93% at 1/16, 91% at 1/64),
scale-free mode (`RMBPConfig.scale_free()`: ranks and the similarity consensus), ranks only
(`rigid_tolerance=None`, the paper's evidence and nothing else), the relative default and the default with units
(`rigid_distance` 1.5 cm, `consensus_distance` 2 cm: the most two matches with residuals under
1 cm can disagree by). True = the first 150 rows; the script checks that those, and only those,
lie within 1 cm of their partner.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from rmbp_rs import RMBPConfig, rmbp
from rmbp_rs.io import read_match_file

TRUE_ROWS = 150

CONFIGS = {
    "authors": RMBPConfig.authors(),
    "scale-free": RMBPConfig.scale_free(),
    "ranks only": RMBPConfig(rigid_tolerance=None),
    "relative": RMBPConfig(),
    "units (1.5 cm, consensus 2 cm)": RMBPConfig(rigid_distance=0.015, consensus_distance=0.02),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("files", nargs="+", help="the authors' match files")
    args = parser.parse_args()
    print(f"machine: {platform.node()} {platform.machine()} {os.cpu_count()} cores, Python {platform.python_version()}")
    for path in args.files:
        match = read_match_file(path)
        p, q = match.points_source, match.points_target
        n = len(p)
        is_true = np.arange(n) < TRUE_ROWS
        residual = np.linalg.norm(p - q, axis=1)
        print(f"\n{path}: {n} matches, {TRUE_ROWS} true (max residual {residual[is_true].max():.4f} m; "
              f"{int(np.count_nonzero(residual[~is_true] < 0.01))} outliers within 1 cm)")
        for name, config in CONFIGS.items():
            start = time.perf_counter()
            kept = np.asarray(rmbp(p, q, match.values, config=config).inliers, dtype=bool)
            seconds = time.perf_counter() - start
            true_kept = int(np.count_nonzero(kept & is_true))
            precision = true_kept / max(1, int(kept.sum()))
            print(f"  {name:32s} kept {int(kept.sum()):5d}  true {true_kept:4d}  IP {precision:.3f}  IR {true_kept / TRUE_ROWS:.3f}  {seconds:.3f} s")


if __name__ == "__main__":
    main()
