"""MVDesc speed: seconds per 1,000 descriptors on a real fragment, patches included.

    .venv/bin/python benches/bench_mvdesc.py [--data ../shared/data/7scenes-redkitchen] [--frames 600:650] [--repeats 3]

Times, on the same keypoints of one 7-Scenes fragment (frames 600-649, never trained on):
frames read, views chosen and patches cut (`multiview_patches`), and the network, for the
shipped light-tower model and, as the reference measured in the same run, the paper's MatchNet
tower (same fusion, untrained: speed only) and FPFH. Prints the machine, the inputs, the medians
and the ratios. The issue's target: the shipped default at most 2 s per 1,000 descriptors.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

# The installed package (the wheel carries rmbp_rs, its compiled engine and mvdesc), not the source
# tree, which holds no compiled `_core` unless built in place.


def _median(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes-redkitchen"))
    parser.add_argument("--frames", default="600:650")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    first, last = (int(v) for v in args.frames.split(":"))
    if first < 600 and "7scenes-redkitchen" in args.data:
        parser.error("--frames: 7-Scenes redkitchen frames 0-599 are MVDesc's training data; time on 600-999")

    import torch

    import mvdesc
    from mvdesc.frames import load_frames
    from mvdesc.model import MVDesc
    from mvdesc.patches import multiview_patches
    from rmbp_rs.fragments import build_fragment
    from rmbp_rs.pipeline import DescriptorConfig, DownsampleConfig, KeypointConfig, compute_descriptors, detect_keypoints, downsample, load_cloud

    fragment = build_fragment(args.data, (first, last))
    cloud = downsample(load_cloud(fragment), DownsampleConfig())
    rows = detect_keypoints(cloud, KeypointConfig(), voxel_size=0.05)
    keypoints = np.asarray(cloud.points)[rows]
    count = len(keypoints)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"inputs: fragment {args.data} frames {first}:{last}, {count} keypoints (0.05 m voxels), {args.repeats} repeats, medians")

    describer = mvdesc.Describer(mvdesc.default_weights())
    spec = describer.spec
    frames = load_frames(fragment.sequence_dir, list(fragment.frame_ids))
    K, T = np.asarray(fragment.intrinsics), np.asarray(fragment.T_first_camera)

    def read() -> None:
        load_frames(fragment.sequence_dir, list(fragment.frame_ids))

    patches_holder: dict[str, torch.Tensor] = {}

    def cut() -> None:
        patches_holder["p"], _ = multiview_patches(keypoints, frames.gray, frames.depth, K, T, views=spec.views, size=spec.patch_size, settings=describer.patch_settings)

    seconds_read = _median(read, args.repeats)
    seconds_cut = _median(cut, args.repeats)
    seconds_net = _median(lambda: describer.describe_patches(patches_holder["p"]), args.repeats)
    total = seconds_read + seconds_cut + seconds_net

    matchnet = MVDesc(dim=spec.dim, tower="matchnet", fusion=spec.fusion, views=spec.views).eval()
    big, _ = multiview_patches(keypoints, frames.gray, frames.depth, K, T, views=spec.views, size=64, settings=describer.patch_settings)

    @torch.no_grad()
    def matchnet_net() -> None:
        for chunk in torch.split(mvdesc.normalise(big), 512):
            matchnet(chunk)

    seconds_matchnet = _median(matchnet_net, max(1, args.repeats - 1))
    seconds_fpfh = _median(lambda: compute_descriptors(cloud, rows, DescriptorConfig(), voxel_size=0.05), args.repeats)

    per = lambda s: s / count * 1000  # noqa: E731
    print(f"shipped {mvdesc.default_weights()} ({spec.tower} tower, {spec.patch_size}x{spec.patch_size}, {spec.fusion}, dim {spec.dim}):")
    print(f"  frames read      {per(seconds_read):.3f} s / 1000")
    print(f"  views + patches  {per(seconds_cut):.3f} s / 1000")
    print(f"  network          {per(seconds_net):.3f} s / 1000")
    print(f"  all              {per(total):.3f} s / 1000   (target <= 2.0)")
    print(f"reference, same run: MatchNet towers on 64x64 (network only) {per(seconds_matchnet):.3f} s / 1000; FPFH {per(seconds_fpfh):.3f} s / 1000")
    print(f"ratios: shipped network / MatchNet network = {seconds_net / seconds_matchnet:.3f}; shipped all / FPFH = {total / seconds_fpfh:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
