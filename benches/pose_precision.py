"""How precisely a descriptor's true matches pin the pose, on the four MVDesc tuning pairs of
`benches/tune_mvdesc_patches.py` (650->600, 750->650, 900->800, 950->850 of `7scenes-redkitchen`
frames 600-999).

    .venv/bin/python benches/pose_precision.py HARNESS_OUT [--methods fpfh mvdesc-32]

HARNESS_OUT is a folder a `rmbp bench descriptors` run wrote: its `cache/pairs/` holds the pairs'
keypoints and truth, its `cache/descriptors/` the descriptors (computed where missing). Per pair and
descriptor, over the nearest-descriptor matches (the solver's consensus set) and the mutual ones:
how many are true within the solver's inlier distance (`RegistrationConfig.solve_distance`, 1.5
voxels: 0.075 m on these pairs), their median residual under the truth, and the
RMSE (the harness's measure) of a least-squares fit on all of those true matches, the best pose
those matches can give; beside it, the pipeline's own global pose and the same pose after the
optional ICP (`RefineConfig(icp=True)`). Nothing is tuned here: it explains a gap the
descriptors suite shows (MVDesc's poses less precise than FPFH's where its matches are more
precise).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _machine import describe  # noqa: E402

TUNING_PAIRS = ("650-_600", "750-_650", "900-_800", "950-_850")


def least_squares_pose(points_source: np.ndarray, points_target: np.ndarray) -> np.ndarray:
    """Kabsch: the rigid T_target_source minimising the squared residuals."""
    centre_source, centre_target = points_source.mean(0), points_target.mean(0)
    u, _, vt = np.linalg.svd((points_source - centre_source).T @ (points_target - centre_target))
    flip = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    T = np.eye(4)
    T[:3, :3] = vt.T @ flip @ u.T
    T[:3, 3] = centre_target - T[:3, :3] @ centre_source
    return T


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("harness_out", type=Path)
    parser.add_argument("--methods", nargs="+", default=["fpfh", "mvdesc-32"])
    args = parser.parse_args()

    from rmbp_rs import putative_matches
    from rmbp_rs.bench.cases import load_prepared
    from rmbp_rs.bench.descriptors import _describe  # the harness's cached descriptors, computed where missing
    from rmbp_rs.pipeline import RefineConfig, RegistrationConfig, register
    from rmbp_rs.stress import transform_points

    files = sorted(p for p in (args.harness_out / "cache" / "pairs").glob("7scenes*.npz") if any(t in p.name for t in TUNING_PAIRS) and "apart" not in p.name)
    if len(files) != len(TUNING_PAIRS):
        print(
            f"error: harness_out: expected one file for each of the {len(TUNING_PAIRS)} tuning pairs in {args.harness_out}/cache/pairs "
            f"(one voxel size), found {len(files)}: {[p.name for p in files]}",
            file=sys.stderr,
        )
        return 2
    print(describe())
    print("pair descriptor | nearest: true, median residual, fit on the true | mutual: the same | pipeline RMSE, with ICP")
    for path in files:
        pair = load_prepared(str(path))
        keypoints_source_in_target = transform_points(pair.T_truth, pair.keypoints_source)
        downsample = dataclasses.replace(RegistrationConfig().downsample, voxel_size=pair.voxel_size)
        solve_distance = RegistrationConfig(downsample=downsample).solve_distance
        for name in args.methods:
            descriptors = tuple(_describe(pair, side, name, args.harness_out, "")[0] for side in ("source", "target"))
            cells = []
            for mutual in (False, True):
                pairs = np.asarray(putative_matches(descriptors[0], descriptors[1], mutual=mutual).pairs)
                residual = np.linalg.norm(keypoints_source_in_target[pairs[:, 0]] - pair.keypoints_target[pairs[:, 1]], axis=1)
                is_true = residual < solve_distance
                if is_true.sum() < 3:
                    cells.append(f"{int(is_true.sum()):5d} true: too few to fit")
                    continue
                T_fit_target_source = least_squares_pose(pair.keypoints_source[pairs[is_true, 0]], pair.keypoints_target[pairs[is_true, 1]])
                cells.append(f"{int(is_true.sum()):5d} {np.median(residual[is_true]) * 100:4.1f} cm {pair.rmse(T_fit_target_source):.3f} m")
            keypoints = (pair.keypoints_source, pair.keypoints_target)
            poses = []
            for icp in (False, True):
                config = RegistrationConfig(downsample=downsample, refine=RefineConfig(icp=icp))
                result = register(*keypoints, keypoints=keypoints, descriptors=descriptors, config=config)
                poses.append(f"{pair.rmse(result.T_target_source):.3f}" + ("" if result.converged else " (not converged)"))
            print(f"{pair.spec.name} {name} | {cells[0]} | {cells[1]} | {poses[0]} m, {poses[1]} m", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
