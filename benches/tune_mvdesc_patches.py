"""The tuning pairs of MVDesc's patch settings (upright or turned, support radius): mean putative
(mutual) precision at 0.1 m on four pairs of `7scenes-redkitchen` frames 600-999 set aside for the
choice (650->600, 750->650, 900->800, 950->850; they are also among the descriptors suite's pairs,
which `benches/REPORT.md` says).

    .venv/bin/python benches/tune_mvdesc_patches.py HARNESS_OUT [--threads 2] [--weights W.pt ...] [--no-tfeat]

HARNESS_OUT is a folder a `rmbp bench descriptors` run wrote (its `cache/pairs/` holds the pairs'
keypoints and truth). Without `--weights` it runs TFeat's fixed Liberty weights (centre view, 32x32)
on centroid-turned, gradient-turned and upright patches of several support radii, which fits no model
to these pairs; `--weights` adds MVDesc weights files (cut as each was trained), and `--no-tfeat`
runs those alone (to choose among training runs). Prints the machine, each pair's precision and the
mean.
"""

from __future__ import annotations

import argparse
import functools
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _machine import describe  # noqa: E402

TUNING_PAIRS = ("650-_600", "750-_650", "900-_800", "950-_850")
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def gradient_angle(patches, bins: int = 36):
    """SIFT's dominant orientation: the peak of a Gaussian-weighted histogram of gradient angles."""
    import torch

    n, size, _ = patches.shape
    gx = patches[:, 1:-1, 2:] - patches[:, 1:-1, :-2]
    gy = patches[:, 2:, 1:-1] - patches[:, :-2, 1:-1]
    steps = (torch.arange(size - 2, dtype=torch.float32) + 1.5) / size * 2 - 1
    yy, xx = torch.meshgrid(steps, steps, indexing="ij")
    magnitude = torch.sqrt(gx**2 + gy**2) * torch.exp(-(xx**2 + yy**2) / 0.5)
    index = ((torch.atan2(gy, gx) + math.pi) / (2 * math.pi) * bins).long().clamp(0, bins - 1)
    hist = torch.zeros(n, bins).scatter_add_(1, index.view(n, -1), magnitude.reshape(n, -1))
    for _ in range(2):  # circular smoothing, as SIFT does
        hist = (torch.roll(hist, 1, 1) + hist + torch.roll(hist, -1, 1)) / 3
    peak = hist.argmax(1)
    left = hist.gather(1, ((peak - 1) % bins)[:, None])[:, 0]
    centre = hist.gather(1, peak[:, None])[:, 0]
    right = hist.gather(1, ((peak + 1) % bins)[:, None])[:, 0]
    offset = 0.5 * (left - right) / (left - 2 * centre + right - 1e-9)
    return (peak.float() + 0.5 + offset) / bins * 2 * math.pi - math.pi


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("harness_out", type=Path)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--weights", nargs="*", default=[])
    parser.add_argument("--no-tfeat", action="store_true", help="only the --weights files")
    args = parser.parse_args()
    import torch

    import mvdesc.patches as patches_module
    from mvdesc import Describer, load_tfeat
    from mvdesc.frames import load_frames
    from mvdesc.patches import PatchSettings
    from rmbp_rs._engine import putative_matches
    from rmbp_rs.bench.cases import _fragment, load_prepared

    torch.set_num_threads(args.threads)
    files = sorted(p for p in (args.harness_out / "cache" / "pairs").glob("7scenes*.npz") if any(t in p.name for t in TUNING_PAIRS))
    if len(files) != len(TUNING_PAIRS):
        print(f"error: harness_out: expected the {len(TUNING_PAIRS)} tuning pairs in {args.harness_out}/cache/pairs, found {len(files)}", file=sys.stderr)
        return 2
    pairs = [load_prepared(str(p)) for p in files]
    print(describe())
    print(f"inputs: {', '.join(p.spec.name for p in pairs)}; threads {args.threads}")

    @functools.lru_cache(None)
    def frames_of(folder: str, index: int):
        fragment = _fragment(Path(folder), index, None)
        return fragment, load_frames(fragment.sequence_dir, list(fragment.frame_ids), depth_scale=float(fragment.depth_scale))

    def run(name: str, describe_points) -> None:
        start, cache, precision = time.perf_counter(), {}, []
        for pair in pairs:
            sides = []
            for index, keypoints in ((pair.spec.source, pair.keypoints_source), (pair.spec.target, pair.keypoints_target)):
                if index not in cache:
                    fragment, frames = frames_of(pair.spec.folder, index)
                    cache[index] = describe_points(keypoints, frames.gray, frames.depth, np.asarray(fragment.intrinsics), np.asarray(fragment.T_first_camera))[0]
                sides.append(cache[index])
            matches = putative_matches(sides[0], sides[1], mutual=True)
            precision.append(float(pair.labels(matches.pairs).mean()) if len(matches) else 0.0)
        print(f"{name:44s} " + " ".join(f"{p:.3f}" for p in precision) + f"  mean {np.mean(precision):.3f}  ({time.perf_counter() - start:.0f} s)", flush=True)

    tfeat_path = DATA / "tfeat" / "tfeat-liberty.params"
    for radius in (0.12, 0.2) if not args.no_tfeat else ():
        run(f"TFeat, centroid-turned, {radius} m", load_tfeat(tfeat_path, PatchSettings(support_radius=radius)).describe)
    centroid = patches_module._centroid_angle
    patches_module._centroid_angle = lambda p: gradient_angle(p + 128.0)
    try:
        if not args.no_tfeat:
            run("TFeat, gradient-turned, 0.12 m", load_tfeat(tfeat_path, PatchSettings()).describe)
    finally:
        patches_module._centroid_angle = centroid
    for radius in (0.08, 0.12, 0.16, 0.2, 0.25, 0.3) if not args.no_tfeat else ():
        run(f"TFeat, upright, {radius} m", load_tfeat(tfeat_path, PatchSettings(support_radius=radius, orient=False)).describe)
    for weights in args.weights:
        run(f"MVDesc {Path(weights).name}", Describer(weights).describe)
    return 0


if __name__ == "__main__":
    sys.exit(main())
