"""The paper's table 1 on one HPatches sequence (`rmbp bench hpatches DIR`).

Layout (`hpatches-v_churchill`): images `1.png` ... `6.png` (or .ppm) and homographies `H_1_k`
(3x3 text, mapping image 1's pixels to image k's). Protocol:

- Keypoints: Harris corners of image 1 (response on a Gaussian-smoothed structure tensor, 9x9
  non-maximum suppression, strongest first), kept where the whole patch lands inside all six images.
- Patches: a square of `PATCH_RADIUS` pixels about each keypoint in image 1, carried to image k by
  sampling the square's grid through `H_1_k` (so the patch is warped, as HPatches' are), then cut
  with the orientation normalisation the descriptor was trained with (MVDesc's settings). Each
  patch is jittered like HPatches' "hard" patches (seeded): a shift of up to 3 px, a turn of up to
  15 degrees and a scale in [0.8, 1.25], in image 1's frame; exact warps make the task trivial (every
  descriptor scored above 0.99 matching mAP on this sequence without jitter).
- Each keypoint's six patches are split, seeded, into two halves of three; a descriptor describes
  a half (single-view models and TFeat: the half's first patch).
- Verification mAP: halves of the same keypoint against halves of random other keypoints (10
  negatives per positive), ranked by distance. Matching mAP: every A-half's nearest B-half, the
  list ranked by distance, a hit when it is the same keypoint (AP over all queries). Retrieval
  mAP: each A-half queries a pool of all B-halves and the other keypoints' A-halves; mean of the
  reciprocal rank of its B-half (one relevant item per query).

3-D descriptors (FPFH, MVDesc + FPFH) have no meaning on images and are listed as not applicable.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rmbp_rs._core import InvalidInputError

__all__ = ["HPATCHES_METHODS", "average_precision", "hpatches_maps", "load_sequence", "run_hpatches_task"]

PATCH_RADIUS = 24.0
NUM_KEYPOINTS = 1000
NEGATIVES_PER_POSITIVE = 10
# method -> shipped weights name, or "tfeat"; 3-D descriptors are listed with a reason.
HPATCHES_METHODS: dict[str, str] = {
    "mvdesc-32": "mvdesc-32",
    "mvdesc-32-raw": "mvdesc-32-raw",
    "mvdesc-32-centroid": "mvdesc-32-centroid",
    "mvdesc-32-r12": "mvdesc-32-r12",
    "mvdesc-32-step400": "mvdesc-32-step400",
    "mvdesc-128": "mvdesc-128",
    "mvdesc-32-pool": "mvdesc-32-pool",
    "mvdesc-32-pool-raw": "mvdesc-32-pool-raw",
    "mvdesc-32-jitter3": "mvdesc-32-jitter3",
    "mvdesc-32-pool-jitter3": "mvdesc-32-pool-jitter3",
    "mvdesc-32-pool-r12": "mvdesc-32-pool-r12",
    "mvdesc-32-pool-step400": "mvdesc-32-pool-step400",
    "mvdesc-32-single": "mvdesc-32-single",
    "mvdesc-32-tfeat-step400": "mvdesc-32-tfeat-step400",
    "tfeat": "tfeat",
    "fpfh": "",
    "mvdesc+fpfh": "",
}


def load_sequence(folder: str | os.PathLike[str]) -> tuple[NDArray[np.float32], list[NDArray[np.float64]]]:
    """(6, H, W) float32 grey images (all the size of image 1, padded) and [I, H_1_2, ..., H_1_6]."""
    from PIL import Image

    folder = Path(folder)
    if not folder.is_dir():
        raise InvalidInputError(f"DIR: no such HPatches sequence folder {str(folder)!r}")
    images: list[NDArray[np.float32]] = []
    for k in range(1, 7):
        path = next((folder / f"{k}{ext}" for ext in (".png", ".ppm", ".jpg") if (folder / f"{k}{ext}").is_file()), None)
        if path is None:
            raise InvalidInputError(f"DIR: {str(folder)!r} has no image {k} ({k}.png or {k}.ppm)")
        try:
            with Image.open(path) as opened:
                images.append(np.asarray(opened.convert("L"), dtype=np.float32))
        except OSError as error:
            raise InvalidInputError(f"DIR: {str(path)!r} is not a readable image: {error}") from error
    homographies = [np.eye(3)]
    for k in range(2, 7):
        path = folder / f"H_1_{k}"
        if not path.is_file():
            raise InvalidInputError(f"DIR: {str(folder)!r} has no homography H_1_{k}")
        try:
            H = np.loadtxt(path, dtype=np.float64)
        except ValueError as error:
            raise InvalidInputError(f"DIR: {str(path)!r} is not a 3x3 matrix of numbers: {error}") from error
        if H.shape != (3, 3) or not np.isfinite(H).all():
            raise InvalidInputError(f"DIR: {str(path)!r} is not a finite 3x3 matrix (shape {H.shape})")
        homographies.append(H)
    height = max(i.shape[0] for i in images)
    width = max(i.shape[1] for i in images)
    padded = np.zeros((6, height, width), dtype=np.float32)
    for k, image in enumerate(images):
        padded[k, : image.shape[0], : image.shape[1]] = image
    return padded, homographies


def harris_keypoints(image: NDArray[np.float32], count: int, *, border: float) -> NDArray[np.float64]:
    """(count, 2) x/y of the strongest Harris corners, 9x9 non-maximum suppression."""
    import torch
    from torch.nn import functional as F

    img = torch.as_tensor(image)[None, None]
    gx = F.conv2d(img, torch.tensor([[[[-1.0, 0.0, 1.0]]]]) / 2, padding=(0, 1))
    gy = F.conv2d(img, torch.tensor([[[[-1.0], [0.0], [1.0]]]]) / 2, padding=(1, 0))
    x = torch.arange(-4, 5, dtype=torch.float32)
    g = torch.exp(-(x**2) / (2 * 1.5**2))
    g = g / g.sum()

    def smooth(t: Any) -> Any:
        return F.conv2d(F.conv2d(t, g.view(1, 1, 1, -1), padding=(0, 4)), g.view(1, 1, -1, 1), padding=(4, 0))

    a, b, c = smooth(gx * gx), smooth(gy * gy), smooth(gx * gy)
    response = (a * b - c * c - 0.04 * (a + b) ** 2)[0, 0]
    peaks = response == F.max_pool2d(response[None, None], 9, 1, 4)[0, 0]
    h, w = response.shape
    ys, xs = torch.nonzero(peaks & (response > 0), as_tuple=True)
    inside = (xs >= border) & (xs < w - border) & (ys >= border) & (ys < h - border)
    xs, ys = xs[inside], ys[inside]
    order = torch.argsort(response[ys, xs], descending=True)[:count]
    return torch.stack([xs[order], ys[order]], dim=1).numpy().astype(np.float64)


def _warp(H: NDArray[np.float64], xy: NDArray[np.float64]) -> NDArray[np.float64]:
    homogeneous = np.concatenate([xy, np.ones((*xy.shape[:-1], 1))], axis=-1) @ H.T
    return homogeneous[..., :2] / homogeneous[..., 2:3]


def six_view_patches(
    images: NDArray[np.float32], homographies: list[NDArray[np.float64]], keypoints: NDArray[np.float64], size: int, orient: bool,
    *, seed: int = 0,
) -> tuple[Any, NDArray[np.int64]]:
    """(K', 6, size, size) warped patches in [0, 255] of the keypoints whose patch lies in every image, and their rows."""
    import torch

    from mvdesc.patches import _bilinear, _centroid_angle

    height, width = images.shape[1:]
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64) * (PATCH_RADIUS * 1.25 * 1.45 + 3)  # room to turn and jitter
    keep = np.ones(len(keypoints), dtype=bool)
    for H in homographies:
        warped = _warp(H, keypoints[:, None, :] + corners[None])
        keep &= ((warped[..., 0] >= 0) & (warped[..., 0] <= width - 1) & (warped[..., 1] >= 0) & (warped[..., 1] <= height - 1)).all(axis=1)
    rows = np.nonzero(keep)[0]
    kp = keypoints[rows]
    steps = (np.arange(size) + 0.5) / size * 2 - 1
    gy, gx = np.meshgrid(steps, steps, indexing="ij")
    stack = torch.as_tensor(images)
    out = torch.zeros((len(kp), 6, size, size), dtype=torch.float32)

    rng = np.random.default_rng(seed)
    shift = rng.uniform(-3, 3, size=(6, len(kp), 2))
    turn = np.radians(rng.uniform(-15, 15, size=(6, len(kp))))
    scale = np.exp(rng.uniform(np.log(0.8), np.log(1.25), size=(6, len(kp))))

    def cut(k: int, angle: NDArray[np.float64]) -> Any:
        cos, sin = np.cos(angle)[:, None, None], np.sin(angle)[:, None, None]
        radius = PATCH_RADIUS * scale[k][:, None, None]
        x = kp[:, 0, None, None] + shift[k, :, 0, None, None] + radius * (cos * gx - sin * gy)
        y = kp[:, 1, None, None] + shift[k, :, 1, None, None] + radius * (sin * gx + cos * gy)
        warped = _warp(homographies[k], np.stack([x, y], axis=-1))
        frame = torch.full((len(kp),), k, dtype=torch.long)
        return _bilinear(stack, frame, torch.as_tensor(warped[..., 0], dtype=torch.float32), torch.as_tensor(warped[..., 1], dtype=torch.float32))

    for k in range(6):
        angle = turn[k]
        if orient:
            # The centroid's direction is measured in the turned patch's frame.
            angle = angle + _centroid_angle(cut(k, angle) - 128.0).numpy().astype(np.float64)
        out[:, k] = cut(k, angle)
    return out, rows


def average_precision(scores: NDArray[np.float64], relevant: NDArray[np.bool_], total_relevant: int | None = None) -> float:
    """AP of a list ranked by descending score; `total_relevant` defaults to the relevant count."""
    order = np.argsort(-scores, kind="stable")
    hits = relevant[order].astype(np.float64)
    total = int(hits.sum()) if total_relevant is None else total_relevant
    if total == 0:
        return 0.0
    precision = np.cumsum(hits) / np.arange(1, len(hits) + 1)
    return float((precision * hits).sum() / total)


def hpatches_maps(desc_a: NDArray[np.float32], desc_b: NDArray[np.float32], seed: int = 0) -> dict[str, float]:
    """Verification, matching and retrieval mAP of two halves' descriptors (row i = keypoint i)."""
    rng = np.random.default_rng(seed)
    n = len(desc_a)
    a = desc_a.astype(np.float64)
    b = desc_b.astype(np.float64)
    ab = np.sqrt(np.maximum(((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2), 0))
    # Verification: every positive, NEGATIVES_PER_POSITIVE random non-matching pairs each.
    i = rng.integers(0, n, size=n * NEGATIVES_PER_POSITIVE)
    j = (i + rng.integers(1, n, size=len(i))) % n
    distances = np.concatenate([np.diag(ab), ab[i, j]])
    labels = np.concatenate([np.ones(n, dtype=bool), np.zeros(len(i), dtype=bool)])
    verification = average_precision(-distances, labels)
    # Matching: nearest B of every A, ranked by distance.
    nearest = ab.argmin(axis=1)
    matching = average_precision(-ab[np.arange(n), nearest], nearest == np.arange(n), total_relevant=n)
    # Retrieval: pool = all B-halves plus the other keypoints' A-halves.
    aa = np.sqrt(np.maximum(((a[:, None, :] - a[None, :, :]) ** 2).sum(axis=2), 0))
    np.fill_diagonal(aa, np.inf)
    true = np.diag(ab)
    rank = 1 + (ab < true[:, None]).sum(axis=1) + (aa < true[:, None]).sum(axis=1)
    retrieval = float(np.mean(1.0 / rank))
    return {"verification_map": verification, "matching_map": matching, "retrieval_map": retrieval}


def run_hpatches_task(task: dict[str, Any], row: dict[str, Any]) -> None:
    """One descriptor on the sequence `task["input"]["folder"]`: the three mAPs into `row`."""
    import time

    import torch

    method = task["method"]
    weights = HPATCHES_METHODS[method]
    if not weights:
        raise RuntimeError(f"not applicable: {method} describes 3-D geometry, and an HPatches sequence has images only")
    folder = task["input"]["folder"]
    images, homographies = load_sequence(folder)
    count = int(task["input"].get("keypoints", NUM_KEYPOINTS))
    keypoints = harris_keypoints(images[0], count * 3, border=PATCH_RADIUS * 1.5)
    if weights == "tfeat":
        from mvdesc import load_tfeat

        describer: Any = load_tfeat(task["input"]["tfeat"])
        size, views, orient = 32, 1, describer.patch_settings.orient
    else:
        from mvdesc import Describer

        describer = Describer(weights)
        size, views, orient = describer.spec.patch_size, describer.spec.views, describer.patch_settings.orient
    patches, rows = six_view_patches(images, homographies, keypoints, size, orient)
    patches = patches[:count]
    rng = np.random.default_rng(0)
    order = np.argsort(rng.random((len(patches), 6)), axis=1)  # a seeded split of each six into two threes
    index = torch.as_tensor(order)
    half_a = torch.take_along_dim(patches, index[:, :3, None, None], dim=1)[:, :views]
    half_b = torch.take_along_dim(patches, index[:, 3:, None, None], dim=1)[:, :views]
    start = time.perf_counter()
    desc_a = describer.describe_patches(half_a)
    desc_b = describer.describe_patches(half_b)
    row.update(hpatches_maps(desc_a, desc_b))
    row.update(
        case=f"hpatches/{Path(folder).name}",
        num_input=int(len(patches)),
        seconds=time.perf_counter() - start,
        dimension=int(desc_a.shape[1]),
    )
