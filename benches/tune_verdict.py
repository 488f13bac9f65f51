"""The tuning data of the solve stage's verdict and the pipeline's rigidity test: six generated
rooms (`rmbp_rs.synthetic`, seeds 1-3 unless `--seeds` says otherwise, orbit and line camera paths, 300 frames each, cut into
50-frame fragments), none of them the harness's evaluation data, registered by the harness.

    .venv/bin/python benches/tune_verdict.py [--work DIR] [--seeds 1,2,3] [--methods ours,ours-no-margin,...]

Renders the sequences into DIR (default /tmp/rmbp-tune; about 2.5 min once), runs
`rmbp bench registration` on them with the given methods into DIR/results and prints, per method,
registration recall and verdict precision (right / converged; the pairs cut apart, which share no
surface, count every converged result as wrong), then each pair's margin and rival
support for `ours` (the figures `SolveConfig.min_margin` and `rival_support_ratio` were chosen
from), the support thickness of every converged pose of `ours-no-verdict` (the figure
`SolveConfig.min_thickness_factor` is checked against) and the free-space violation of every pose
(`SolveConfig.max_free_space`'s figure: converged poses of `ours-no-free-space`, all of `ours-no-verdict`).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _machine import describe  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--work", default="/tmp/rmbp-tune")
    parser.add_argument("--seeds", default="1,2,3", help="room seeds (each rendered on both camera paths)")
    parser.add_argument("--methods", default="ours,ours-no-margin,ours-margin-0.3,ours-no-thickness,ours-no-free-space,ours-no-verdict,ours-relative,ours-absolute,open3d-ransac-100k")
    args = parser.parse_args()
    print(describe(("numpy", "rmbp_rs", "open3d-cpu")))
    from rmbp_rs.synthetic import render_sequence

    work = Path(args.work)
    data = []
    seeds = [int(v) for v in args.seeds.split(",")]
    for seed in seeds:
        for path in ("orbit", "line"):
            folder = work / f"{path}-{seed}"
            if not (folder / "frame-000299.pose.txt").is_file():
                render_sequence(folder, num_frames=300, seed=seed, path=path)
            data += ["--data", f"{folder}:0:300"]
    out = work / "results"
    subprocess.run([sys.executable, "-m", "rmbp_rs", "bench", "registration", *data, "--methods", args.methods, "--out", str(out), "--quiet"], check=True)
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    print(f"inputs: {2 * len(seeds)} generated rooms (seeds {args.seeds}) x their fragment pairs with overlap above 10%, and the pairs cut apart (no shared surface)")
    for method in args.methods.split(","):
        mine = [r for r in rows if r["method"] == method and not r["error"]]
        overlapping = [r for r in mine if r["split"] != "NoOverlap"]
        apart = [r for r in mine if r["split"] == "NoOverlap"]
        converged = [r for r in mine if r["converged"]]
        print(
            f"{method:22s} recall {sum(r['success'] for r in overlapping)}/{len(overlapping)}  right/converged {sum(r['success'] for r in converged)}/{len(converged)}"
            f"  (converged on pairs cut apart: {sum(r['converged'] for r in apart)}/{len(apart)})"
        )
    print("ours, pairs with a rival of another basin (margin < 1): success, margin, support, rival support")
    for r in sorted((r for r in rows if r["method"] == "ours" and r.get("margin") is not None and r["margin"] < 1), key=lambda r: r["margin"]):
        print(f"  {int(r['success'])} {r['margin']:.3f} {r['num_inliers']} {r['runner_up_support']}")
    # The planarity test's figure: how far each pose's support leaves its plane, in voxels, for
    # the right and the wrong poses the verdict of min_inliers alone would call converged.
    plain = [r for r in rows if r["method"] == "ours-no-verdict" and r.get("support_thickness") is not None and r["converged"]]
    if plain:
        print("ours-no-verdict, converged poses: support thickness / voxel (0.05 m), sorted")
        for right in (True, False):
            values = sorted(r["support_thickness"] / 0.05 for r in plain if r["success"] == right)
            print(f"  {'right' if right else 'wrong'} ({len(values)}): " + " ".join(f"{v:.2f}" for v in values))
    # The free-space test's figure: the fraction of projections in front of the other fragment's
    # measured surfaces, for every pose the other tests would call converged.
    seen = [r for r in rows if r["method"] == "ours-no-free-space" and r.get("free_space_violation") is not None and r["converged"]]
    if seen:
        print("ours-no-free-space, converged poses: free-space violation (fraction of projections), sorted")
        for right in (True, False):
            values = sorted(r["free_space_violation"] for r in seen if r["success"] == right)
            print(f"  {'right' if right else 'wrong'} ({len(values)}): " + " ".join(f"{v:.3f}" for v in values))
    every = [r for r in rows if r["method"] == "ours-no-verdict" and r.get("free_space_violation") is not None]
    if every:
        print("ours-no-verdict, every pose: free-space violation, sorted")
        for right in (True, False):
            values = sorted(r["free_space_violation"] for r in every if r["success"] == right)
            print(f"  {'right' if right else 'wrong'} ({len(values)}): " + " ".join(f"{v:.3f}" for v in values))


if __name__ == "__main__":
    main()
