"""Training MVDesc on a posed RGB-D sequence: tracks, pairs made on the fly, the Siamese loop.

Data (`Tracks`): 3-D points back-projected from every `ref_stride`-th frame's depth, then projected
into every frame of the range; a frame sees a point when the occlusion test of `mvdesc.patches`
passes. A point is kept when at least `min_views` frames see it and both halves of its (time-sorted)
seeing frames hold a full view set, so that a positive pair is two disjoint view sets, one from
earlier frames and one from later ones, as between two fragments of a sequence.

Pairs (`PairSampler`): a batch of B points, half of them drawn as near neighbours in space of the
other half (0.08-0.3 m apart, and beyond the negative radius), each with two disjoint view sets spread in viewing direction, cut
with augmentation (the point's projection moved by U(-J, J) image pixels per view, J =
`TrainSettings.pixel_jitter`, 1 by default; support radius x U(0.87, 1.15), a turn of N(0, 0.1 rad) after orientation
normalisation, contrast x U(0.8, 1.2) and brightness +- 20 per view, and with `TrainSettings.blur`
a Gaussian blur of sigma U(0, blur) patch pixels per view). Positives: the B matching
pairs. Negatives: for every row and every column of the B x B descriptor distances, the nearest
non-matching entry (points closer than `TrainSettings.negative_radius`, 6 cm by default, excluded): hard negatives in descriptor space, and,
through the neighbour half of the batch, near in space.

Loss: the paper's double-margin contrastive loss, margins 0.3 / 0.6, positives and negatives
weighted equally. Accuracy: a pair is right when its distance is on its side of 0.45.

Whitening (`fit_whitening`, `whiten_weights`): when a run ends, the covariance C of the descriptor
differences of `whiten_pairs` positive pairs of its training tracks (no augmentation) gives the
output a learned whitening, x -> normalise(C^-1/2 (x - mean)) (Radenovic et al., TPAMI 2018):
directions in which a point's views disagree are shrunk, the others stretched. It is stored in the
weights file and applied by `mvdesc.Describer`; training and the held-out figures use the raw output.
"""

from __future__ import annotations

import copy
import json
import math
import os
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch.nn import functional as F

from mvdesc.frames import Frames, load_frames
from mvdesc.model import MVDesc, ModelSpec, normalise
from mvdesc.settings import TrainSettings
from mvdesc.patches import PatchSettings, _pyramid, choose_views, extract_patches, visibility

__all__ = ["TrainSettings", "Tracks", "PairSampler", "build_tracks", "contrastive_loss", "fit_whitening", "train", "whiten_weights"]

POSITIVE_MARGIN = 0.3
NEGATIVE_MARGIN = 0.6
DECISION = 0.45


@dataclass
class Tracks:
    """Points seen in several frames, with where each frame sees them (K tracks, F frames)."""

    points: NDArray[np.float64]
    visible: NDArray[np.bool_]
    pixels: NDArray[np.float32]
    depth: NDArray[np.float32]
    rays: NDArray[np.float32]
    neighbours: list[NDArray[np.int64]] = field(default_factory=list)

    def subset(self, rows: NDArray[np.int64]) -> Tracks:
        remap = -np.ones(len(self.points), dtype=np.int64)
        remap[rows] = np.arange(len(rows))
        neighbours = [remap[n][remap[n] >= 0] for n in (self.neighbours[r] for r in rows)]
        return Tracks(self.points[rows], self.visible[rows], self.pixels[rows], self.depth[rows], self.rays[rows], neighbours)


def _split_ok(visible: NDArray[np.bool_], views: int) -> NDArray[np.bool_]:
    counts = visible.sum(axis=1)
    first = np.cumsum(visible, axis=1) <= (counts // 2)[:, None]
    return ((visible & first).sum(axis=1) >= views) & ((visible & ~first).sum(axis=1) >= views)


def build_tracks(
    frames: Frames,
    settings: TrainSettings,
    patch_settings: PatchSettings,
    views: int,
    log: Any = None,
) -> Tracks:
    """Tracks of `frames` (world coordinates), their spatial neighbour lists included."""
    rng = np.random.default_rng(settings.seed)
    K = frames.intrinsics
    points = []
    for index in range(0, len(frames.frame_ids), settings.ref_stride):
        d = frames.depth[index]
        v, u = np.nonzero(d > 0)
        if len(u) == 0:
            continue
        pick = rng.choice(len(u), size=min(settings.points_per_ref, len(u)), replace=False)
        u, v = u[pick].astype(np.float64), v[pick].astype(np.float64)
        z = d[v.astype(int), u.astype(int)].astype(np.float64)
        camera = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z, np.ones_like(z)], axis=1)
        points.append((camera @ frames.T_world_camera[index].T)[:, :3])
    candidates = np.concatenate(points)
    seen = visibility(candidates, frames.depth, K, frames.T_world_camera, patch_settings)
    keep = (seen.visible.sum(axis=1) >= settings.min_views) & _split_ok(seen.visible, views)
    rows = np.nonzero(keep)[0]
    if log:
        log(f"tracks: {len(rows)} of {len(candidates)} sampled points seen in >= {settings.min_views} frames with two disjoint view sets")
    if len(rows) < 16:
        raise ValueError(f"frames: only {len(rows)} points are seen often enough to train on; use more frames")
    tracks = Tracks(candidates[rows], seen.visible[rows], seen.pixels[rows], seen.depth[rows], seen.rays[rows])
    tracks.neighbours = _neighbours(tracks.points, max(0.08, settings.negative_radius), 0.3)
    return tracks


def _neighbours(points: NDArray[np.float64], near: float, far: float, chunk: int = 2048) -> list[NDArray[np.int64]]:
    p = torch.as_tensor(points, dtype=torch.float32)
    out: list[NDArray[np.int64]] = []
    for start in range(0, len(p), chunk):
        d = torch.cdist(p[start : start + chunk], p)
        mask = (d > near) & (d < far)
        out.extend(np.nonzero(row)[0].astype(np.int64) for row in mask.numpy())
    return out


class PairSampler:
    """Batches of positive pairs (two disjoint view sets of one point) with augmentation."""

    def __init__(
        self, frames: Frames, tracks: Tracks, spec: ModelSpec, patch_settings: PatchSettings, seed: int, device: str = "cpu",
        blur: float = 0.0, pixel_jitter: float = 1.0,
    ) -> None:
        self.tracks = tracks
        self.blur = blur
        self.pixel_jitter = pixel_jitter
        self.spec = spec
        self.patch_settings = patch_settings
        self.focal = float(frames.intrinsics[0, 0])
        # On a GPU the images live there and patches are cut there, by one indexed read per
        # pyramid level (`gather`): per-image grid_sample calls, hundreds per batch, would leave
        # the GPU waiting. The CPU keeps the per-image path, so CPU runs stay as they were.
        self.device = torch.device(device)
        self.pyramid = _pyramid(torch.as_tensor(frames.gray, dtype=torch.float32, device=self.device), 5)
        self.gather = self.device.type != "cpu"
        self.rng = np.random.default_rng(seed)

    def _points(self, batch: int) -> NDArray[np.int64]:
        t = self.tracks
        half = batch // 2
        anchors = self.rng.choice(len(t.points), size=batch - half, replace=len(t.points) < batch)
        partners = []
        for a in anchors[:half]:
            n = t.neighbours[a]
            partners.append(int(self.rng.choice(n)) if len(n) else int(self.rng.integers(len(t.points))))
        return np.concatenate([anchors, np.asarray(partners, dtype=np.int64)])[:batch]

    def _view_sets(self, rows: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        t = self.tracks
        visible = t.visible[rows]
        counts = visible.sum(axis=1)
        first = (np.cumsum(visible, axis=1) <= (counts // 2)[:, None]) & visible
        second = visible & ~first
        swap = self.rng.random(len(rows)) < 0.5
        a_mask = np.where(swap[:, None], second, first)
        b_mask = np.where(swap[:, None], first, second)
        rays = t.rays[rows]
        a = choose_views(a_mask, rays, self.spec.views, self.rng).frames
        b = choose_views(b_mask, rays, self.spec.views, self.rng).frames
        return a, b

    def _cut(self, rows: NDArray[np.int64], frames: NDArray[np.int64], augment: bool) -> torch.Tensor:
        t = self.tracks
        n = frames.size
        point = np.repeat(rows, frames.shape[1])
        frame = frames.reshape(-1)
        pixels = t.pixels[point, frame].astype(np.float32)
        depth = t.depth[point, frame]
        radius_scale = angle = None
        if augment:
            pixels = pixels + (self.rng.uniform(-1, 1, size=pixels.shape) * self.pixel_jitter).astype(np.float32)
            radius_scale = self.rng.uniform(0.87, 1.15, size=n).astype(np.float32)
            angle = self.rng.normal(0, 0.1, size=n).astype(np.float32)
        size = self.spec.patch_size
        patches = extract_patches(
            None, frame, pixels, depth, self.focal, size=size, settings=self.patch_settings,
            radius_scale=radius_scale, extra_angle=angle, pyramid=self.pyramid, gather=self.gather,
        )  # fmt: skip
        if augment:
            contrast = torch.as_tensor(self.rng.uniform(0.8, 1.2, size=(n, 1, 1)), dtype=torch.float32, device=self.device)
            brightness = torch.as_tensor(self.rng.uniform(-20, 20, size=(n, 1, 1)), dtype=torch.float32, device=self.device)
            patches = ((patches - 128) * contrast + 128 + brightness).clamp(0, 255)
            if self.blur > 0:
                patches = _blur(patches, self.rng.uniform(0, self.blur, size=n))
        return normalise(patches).reshape(len(rows), frames.shape[1], size, size)

    def batch(self, size: int, augment: bool = True) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(A, B, points): two (size, V, S, S) view-set batches of the same points, and the points."""
        rows = self._points(size)
        a, b = self._view_sets(rows)
        points = torch.as_tensor(self.tracks.points[rows], dtype=torch.float32, device=self.device)
        return self._cut(rows, a, augment), self._cut(rows, b, augment), points


def _blur(patches: torch.Tensor, sigma: NDArray[np.float64]) -> torch.Tensor:
    """(N, S, S) patches, each blurred by its own Gaussian `sigma[i]` (patch pixels), edges
    replicated. Sigmas are rounded to steps of 0.25 so that one separable convolution serves
    each step's patches; under 0.125 a patch is left as it is."""
    levels = np.round(np.asarray(sigma) * 4) / 4
    out = patches.clone()
    for level in np.unique(levels[levels > 0]):
        rows = torch.as_tensor(np.flatnonzero(levels == level), device=patches.device)
        radius = int(math.ceil(3 * level))
        taps = torch.arange(-radius, radius + 1, dtype=torch.float32, device=patches.device)
        kernel = torch.exp(-0.5 * (taps / float(level)) ** 2)
        kernel = kernel / kernel.sum()
        x = patches[rows][:, None]
        x = F.conv2d(F.pad(x, (radius, radius, 0, 0), mode="replicate"), kernel.view(1, 1, 1, -1))
        x = F.conv2d(F.pad(x, (0, 0, radius, radius), mode="replicate"), kernel.view(1, 1, -1, 1))
        out[rows] = x[:, 0]
    return out


def fit_whitening(model: MVDesc, sampler: PairSampler, pairs: int, device: str = "cpu", batch: int = 256) -> dict[str, Any]:
    """The learned whitening of `model`'s output from `pairs` positive pairs of `sampler` (no
    augmentation): `mean` (dim) and `projection` (dim x dim, C^-1/2 of the pairs' difference
    covariance C, its eigenvalues floored at 1e-6 of the largest so that no direction explodes)."""
    was_training = model.training
    model.eval()
    a_out, b_out = [], []
    with torch.no_grad():
        for start in range(0, pairs, batch):
            a, b, _ = sampler.batch(min(batch, pairs - start), augment=False)
            a_out.append(model(a.to(device)).double().cpu())
            b_out.append(model(b.to(device)).double().cpu())
    model.train(was_training)
    a_all, b_all = torch.cat(a_out), torch.cat(b_out)
    if len(a_all) <= a_all.shape[1]:
        raise ValueError(f"whiten_pairs: {len(a_all)} pairs cannot fit a {a_all.shape[1]}-d whitening; give more than {a_all.shape[1]}")
    difference = a_all - b_all
    covariance = torch.cov(difference.T)
    values, vectors = torch.linalg.eigh(covariance)
    values = values.clamp(min=1e-6 * float(values.max()))
    projection = vectors @ torch.diag(values.rsqrt()) @ vectors.T
    mean = torch.cat([a_all, b_all]).mean(0)
    return {"mean": mean.float(), "projection": projection.float(), "pairs": len(a_all)}


def whiten_weights(
    weights: str | os.PathLike[str],
    data: str | os.PathLike[str],
    frame_ids: range,
    out: str | os.PathLike[str],
    settings: TrainSettings = TrainSettings(),
    *,
    device: str = "cpu",
    depth_scale: float = 1000.0,
    log: Any = None,
) -> dict[str, Any]:
    """Fits the learned whitening of an existing weights file on the training tracks of
    `frame_ids` (the same tracks and split as `train` builds with `settings`) and writes `out`: the
    same file plus its whitening. Returns the metadata written (also as `OUT.json`)."""
    from mvdesc.inference import _read_weights, weights_path

    log = log or (lambda message: print(message, file=sys.stderr))
    if settings.whiten_pairs == 0:
        raise ValueError("whiten_pairs: 0 pairs fit no whitening")
    blob = dict(_read_weights(weights_path(weights)))
    spec = ModelSpec(**blob["spec"])
    _check_whiten_pairs(settings.whiten_pairs, spec.dim)
    patch_settings = PatchSettings(**blob["patch_settings"])
    model = MVDesc(**spec.to_dict())
    model.load_state_dict(blob["state_dict"], strict=True)
    model.to(device)
    if settings.threads:
        torch.set_num_threads(settings.threads)
    frames = load_frames(data, frame_ids, depth_scale=depth_scale)
    log(f"frames: {len(frames.frame_ids)} from {data} ({_range_text(frame_ids)})")
    train_tracks, _ = _split(build_tracks(frames, settings, patch_settings, spec.views, log), settings)
    whitening = fit_whitening(model, PairSampler(frames, train_tracks, spec, patch_settings, settings.seed + 2, device), settings.whiten_pairs, device)
    whitening["frames"] = _range_text(frame_ids)
    blob["whitening"] = whitening
    metadata = {k: v for k, v in blob.items() if k not in ("state_dict", "whitening")}
    metadata["whitening"] = _whitening_record(whitening)
    _atomic_save(blob, Path(out))
    _atomic_write_json(metadata, Path(out).with_name(Path(out).stem + ".json"))
    log(f"wrote {out}: {weights} with a learned whitening from {whitening['pairs']} positive pairs of frames {whitening['frames']}")
    return metadata


def _check_whiten_pairs(pairs: int, dim: int) -> None:
    """Before any frame is read: a whitening of `dim` outputs needs more than `dim` pairs."""
    if 0 < pairs <= dim:
        raise ValueError(f"whiten_pairs: {pairs} pairs cannot fit a {dim}-d whitening; give more than {dim} (or 0 for none)")


def _whitening_record(whitening: dict[str, Any]) -> dict[str, Any]:
    """What the JSON beside a weights file says of its whitening (not the matrix)."""
    return {"pairs": whitening["pairs"], "frames": whitening["frames"]}


def _split(tracks: Tracks, settings: TrainSettings) -> tuple[Tracks, Tracks]:
    """The training and held-out tracks (a seeded split by point)."""
    order = np.random.default_rng(settings.seed).permutation(len(tracks.points))
    num_val = max(1, int(settings.validation_fraction * len(order)))
    return tracks.subset(np.sort(order[num_val:])), tracks.subset(np.sort(order[:num_val]))


def contrastive_loss(
    desc_a: torch.Tensor, desc_b: torch.Tensor, points: torch.Tensor, negative_radius: float = 0.06
) -> tuple[torch.Tensor, dict[str, float]]:
    """Double-margin contrastive loss on the matching pairs and in-batch hardest negatives (of
    points at least `negative_radius` metres apart)."""
    distances = torch.cdist(desc_a, desc_b)
    positive = distances.diagonal()
    same_place = torch.cdist(points, points) < negative_radius
    masked = distances.masked_fill(same_place, float("inf"))
    negative_row = masked.min(dim=1).values
    negative_col = masked.min(dim=0).values
    negatives = torch.cat([negative_row, negative_col])
    negatives = negatives[torch.isfinite(negatives)]
    loss_positive = F.relu(positive - POSITIVE_MARGIN).mean()
    loss_negative = F.relu(NEGATIVE_MARGIN - negatives).mean() if len(negatives) else positive.new_zeros(())
    loss = loss_positive + loss_negative
    positive, negatives = positive.detach(), negatives.detach()
    accuracy = 0.5 * ((positive < DECISION).float().mean() + (negatives > DECISION).float().mean())
    return loss, {
        "loss": float(loss.detach()),
        "accuracy": float(accuracy),
        "positive_distance": float(positive.mean()),
        "negative_distance": float(negatives.mean()) if len(negatives) else float("nan"),
    }


@torch.no_grad()
def _validate(model: MVDesc, batches: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]], device: str) -> dict[str, float]:
    """Hard-negative accuracy and FPR at 95% recall (random negatives) on fixed held-out batches,
    always with the default 6 cm negative radius, so that runs with another compare."""
    model.eval()
    stats: dict[str, list[float]] = {"accuracy": [], "fpr95": []}
    for a, b, points in batches:
        da, db, points = model(a.to(device)).cpu(), model(b.to(device)).cpu(), points.cpu()
        stats["accuracy"].append(contrastive_loss(da, db, points)[1]["accuracy"])
        positive = (da - db).norm(dim=1)
        negative = (da - db.roll(1, dims=0)).norm(dim=1)
        far = (points - points.roll(1, dims=0)).norm(dim=1) > 0.06
        threshold = torch.quantile(positive, 0.95)
        stats["fpr95"].append(float((negative[far] <= threshold).float().mean()))
    model.train()
    return {f"val_{k}": float(np.mean(v)) for k, v in stats.items()}


def _atomic_save(obj: Any, path: Path) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as error:
        raise ValueError(f"out: cannot write {str(path)!r}: {error}") from error
    os.close(fd)
    try:
        torch.save(obj, tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _atomic_write_json(obj: Any, path: Path) -> None:
    """`path` replaced whole or not at all (a reader never sees half a record)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as handle:
            json.dump(obj, handle, indent=2)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _plot(history: list[dict[str, float]], path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    # A session that ran no step (a budget spent before the first) records its validation only.
    trained = [h for h in history if "loss" in h and "accuracy" in h]
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.6))
    left.plot([h["step"] for h in trained], [h["loss"] for h in trained], label="training loss (smoothed)")
    left.set_xlabel("step")
    left.set_ylabel("loss")
    left.legend()
    right.plot([h["step"] for h in trained], [h["accuracy"] for h in trained], label="training accuracy (hard negatives)")
    val = [(h["step"], h["val_accuracy"], h["val_fpr95"]) for h in history if "val_accuracy" in h]
    if val:
        right.plot([v[0] for v in val], [v[1] for v in val], "o-", label="held-out accuracy (hard negatives)")
        right.plot([v[0] for v in val], [v[2] for v in val], "s-", label="held-out FPR95 (random negatives)")
    right.set_xlabel("step")
    right.set_ylim(0, 1)
    right.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, path)


def _progress(step: int, total: int, stats: dict[str, float], started: float) -> None:
    width = 30
    done = int(width * step / max(total, 1))
    rate = step / max(time.monotonic() - started, 1e-9)
    sys.stderr.write(
        f"\r[{'#' * done}{'.' * (width - done)}] {step}/{total} loss {stats.get('loss', float('nan')):.4f} "
        f"acc {stats.get('accuracy', float('nan')):.3f} {rate:.2f} steps/s"
    )
    sys.stderr.flush()


def train(
    data: str | os.PathLike[str],
    frame_ids: range,
    out: str | os.PathLike[str],
    spec: ModelSpec = ModelSpec(),
    settings: TrainSettings = TrainSettings(),
    patch_settings: PatchSettings = PatchSettings(),
    *,
    device: str = "cpu",
    resume: bool = False,
    depth_scale: float = 1000.0,
    progress: bool = True,
    log: Any = None,
) -> dict[str, Any]:
    """Trains, checkpointing to `OUT.ckpt` (`w.pt.ckpt`), and writes the weights to `out` and the
    curve beside it, `.pt` replaced by `.curve.png` (`w.curve.png`). Returns the weights file's metadata. `resume` continues from the checkpoint."""
    log = log or (lambda message: print(message, file=sys.stderr))
    out = Path(out)
    checkpoint = out.with_name(out.name + ".ckpt")
    curve = out.with_name(out.stem + ".curve.png")
    if settings.threads:
        torch.set_num_threads(settings.threads)
    torch.manual_seed(settings.seed)
    _check_whiten_pairs(settings.whiten_pairs, spec.dim)
    model = MVDesc(**spec.to_dict()).to(device)
    if settings.init_tower is not None and not resume:
        # Before the frames and tracks (minutes): a wrong --init-tower fails at once.
        _init_tower(model, settings.init_tower, log)
    if settings.init_weights is not None and not resume:
        _init_weights(model, settings.init_weights, log)
    # What the run trains on, kept in its checkpoint: a resume must continue the same run, or the
    # weights' record would name frames that are not all the frames they saw.
    provenance = {"data": Path(data).resolve().name, "frames": [frame_ids.start, frame_ids.stop, frame_ids.step], "patch_settings": asdict(patch_settings)}
    # Before the frames and tracks (minutes): a missing, corrupt or foreign checkpoint fails at once.
    state = _read_checkpoint(checkpoint, spec, provenance, device) if resume else None
    frames = load_frames(data, frame_ids, depth_scale=depth_scale)
    log(f"frames: {len(frames.frame_ids)} from {data} ({_range_text(frame_ids)})")
    train_tracks, val_tracks = _split(build_tracks(frames, settings, patch_settings, spec.views, log), settings)
    if torch.device(device).type == "cuda":
        torch.backends.cudnn.benchmark = True  # fixed input shapes: let cuDNN pick its kernels once
    sampler = PairSampler(frames, train_tracks, spec, patch_settings, settings.seed, device, blur=settings.blur, pixel_jitter=settings.pixel_jitter)
    val_sampler = PairSampler(frames, val_tracks, spec, patch_settings, settings.seed + 1, device)
    val_batches = [val_sampler.batch(min(256, len(val_tracks.points)), augment=False) for _ in range(4)]
    if settings.optimizer == "sgd":
        optimizer: torch.optim.Optimizer = torch.optim.SGD(
            model.parameters(), lr=settings.lr, momentum=settings.momentum, weight_decay=settings.weight_decay
        )
    elif settings.optimizer == "adam":
        optimizer = torch.optim.Adam(model.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    else:
        raise ValueError(f"optimizer: expected 'sgd' or 'adam', got {settings.optimizer!r}")
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=settings.epoch_steps, gamma=1 - settings.lr_drop)
    step = 0
    history: list[dict[str, float]] = []
    trained_seconds = 0.0
    if state is not None:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        step, history, trained_seconds = state["step"], state["history"], state["trained_seconds"]
        sampler.rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"].cpu())  # map_location may have moved it to the GPU
        log(f"resume: from step {step}")
    model.train()
    smoothed: dict[str, float] = {}
    started = time.monotonic()
    session_start_step = step
    budget = settings.max_minutes * 60 if settings.max_minutes else math.inf

    def save_checkpoint() -> None:
        _atomic_save(
            {
                "spec": spec.to_dict(), "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(), "step": step, "history": history,
                "trained_seconds": trained_seconds + time.monotonic() - started,
                "rng": sampler.rng.bit_generator.state, "torch_rng": torch.get_rng_state(), **provenance,
            },
            checkpoint,
        )  # fmt: skip
        _plot(history, curve)

    while step < settings.steps and time.monotonic() - started < budget:
        a, b, points = sampler.batch(settings.batch)
        loss, stats = contrastive_loss(model(a.to(device)), model(b.to(device)), points.to(device), settings.negative_radius)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        scheduler.step()
        step += 1
        for key, value in stats.items():
            smoothed[key] = value if key not in smoothed else 0.95 * smoothed[key] + 0.05 * value
        if step % 20 == 0 or step == settings.steps:
            history.append({"step": step, "lr": float(scheduler.get_last_lr()[0]), **smoothed})
        if progress:
            _progress(step - session_start_step, settings.steps - session_start_step, smoothed, started)
        if step in settings.keep_at:
            _write_weights(
                out.with_name(f"{out.stem}@{step}{out.suffix}"), model, spec, patch_settings, settings, data, frame_ids, step,
                trained_seconds + time.monotonic() - started, {**smoothed, **_validate(model, val_batches, device)},
                len(train_tracks.points), len(val_tracks.points), device, log,
            )  # fmt: skip
        if step % settings.checkpoint_every == 0:
            history.append({"step": step, **smoothed, **_validate(model, val_batches, device)})
            save_checkpoint()
            if not progress:
                # Without the bar, a line per checkpoint: a remote run's log shows its pace.
                rate = (step - session_start_step) * settings.batch / (time.monotonic() - started)
                log(f"step {step}: loss {smoothed['loss']:.4f}, held-out accuracy {history[-1]['val_accuracy']:.3f}, {rate:.0f} pairs/s")
    if progress:
        sys.stderr.write("\n")
    final = _validate(model, val_batches, device)
    history.append({"step": step, **smoothed, **final})
    save_checkpoint()
    whitening = None
    if settings.whiten_pairs:
        # The training sampler's images, with a stream of its own (seed + 2, as `whiten_weights`
        # uses): the checkpoint's stream stays untouched and the pyramid is not built twice.
        whitening_sampler = copy.copy(sampler)
        whitening_sampler.rng = np.random.default_rng(settings.seed + 2)
        whitening = {**fit_whitening(model, whitening_sampler, settings.whiten_pairs, device), "frames": _range_text(frame_ids)}
    metadata = _write_weights(out, model, spec, patch_settings, settings, data, frame_ids, step, trained_seconds + time.monotonic() - started,
                              {**smoothed, **final}, len(train_tracks.points), len(val_tracks.points), device, log, whitening)
    return metadata


_CHECKPOINT_KEYS = ("spec", "model", "optimizer", "scheduler", "step", "history", "trained_seconds", "rng", "torch_rng")


def _read_checkpoint(checkpoint: Path, spec: ModelSpec, provenance: dict[str, Any], device: str) -> dict[str, Any]:
    """The checkpoint a resume continues from, checked against this run's model and provenance."""
    if not checkpoint.is_file():
        raise FileNotFoundError(f"resume: no checkpoint {str(checkpoint)!r}")
    try:
        state = torch.load(checkpoint, map_location=device, weights_only=False)
    except Exception as error:
        raise ValueError(f"resume: {str(checkpoint)!r} is not a readable checkpoint ({type(error).__name__}: {error})") from None
    missing = [key for key in _CHECKPOINT_KEYS if not isinstance(state, dict) or key not in state]
    if missing:
        raise ValueError(f"resume: {str(checkpoint)!r} is not a training checkpoint (it lacks {', '.join(missing)})")
    if state["spec"] != spec.to_dict():
        raise ValueError(f"resume: the checkpoint is of model {state['spec']}, not {spec.to_dict()}")
    # Checkpoints written before the provenance was kept carry none of it: nothing to compare.
    for key, value in provenance.items():
        if key in state and state[key] != value:
            raise ValueError(
                f"resume: the checkpoint's run has {key} {state[key]}, this command {value}; resume with the run's own "
                "--data, --frames and patch settings, or start a new --out"
            )
    return state


def _range_text(frame_ids: range) -> str:
    """START:STOP, or START:STOP:STEP (the command line's spelling)."""
    return f"{frame_ids.start}:{frame_ids.stop}" + (f":{frame_ids.step}" if frame_ids.step != 1 else "")


def _init_tower(model: MVDesc, path: str, log: Any) -> None:
    """Loads a TFeat state dict's feature network into `model.tower` (strict: every weight)."""
    if model.spec.tower != "tfeat":
        raise ValueError(f"init_tower: TFeat weights fit only tower='tfeat', not tower={model.spec.tower!r}")
    if not Path(path).is_file():
        raise FileNotFoundError(f"init_tower: no such file {path!r}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        features = {k[len("features."):]: v for k, v in state.items() if k.startswith("features.")}
        model.tower.load_state_dict(features, strict=True)
    except Exception as error:
        raise ValueError(f"init_tower: {path!r} is not a TFeat state dict with `features.*` weights ({type(error).__name__}: {error})") from error
    log(f"tower initialised from {path} ({len(features)} tensors)")


def _init_weights(model: MVDesc, path: str, log: Any) -> None:
    """Loads an MVDesc weights file's every weight into `model` (same spec, strict)."""
    from mvdesc.inference import _read_weights

    if not Path(path).is_file():
        raise FileNotFoundError(f"init_weights: no such file {path!r}")
    blob = _read_weights(Path(path))
    if blob["spec"] != model.spec.to_dict():
        raise ValueError(f"init_weights: {path!r} is of model {blob['spec']}, not {model.spec.to_dict()}")
    model.load_state_dict(blob["state_dict"], strict=True)
    steps = blob.get("training", {}).get("steps")
    log(f"model initialised from {path} ({steps} steps of training)")


def _write_weights(
    out: Path, model: MVDesc, spec: ModelSpec, patch_settings: PatchSettings, settings: TrainSettings,
    data: str | os.PathLike[str], frame_ids: range, step: int, seconds: float, final: dict[str, float],
    num_tracks: int, num_val: int, device: str, log: Any, whitening: dict[str, Any] | None = None,
) -> dict[str, Any]:
    metadata: dict[str, Any] = {
        "format": "mvdesc.weights",
        "version": 1,
        "spec": spec.to_dict(),
        "patch_settings": asdict(patch_settings),
        "training": {
            "data": str(Path(data).resolve().name),
            "frames": [frame_ids.start, frame_ids.stop],
            "frame_step": frame_ids.step,
            "tracks": num_tracks,
            "validation_tracks": num_val,
            "steps": step,
            "pairs": step * settings.batch,
            "seconds": round(seconds, 1),
            "device": device if device != "cuda" else torch.cuda.get_device_name(0),
            "threads": torch.get_num_threads(),
            "settings": asdict(settings),
            "final": {k: round(v, 4) for k, v in final.items()},
            "finished": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
        },
    }
    blob = {**metadata, "state_dict": {k: v.cpu() for k, v in model.state_dict().items()}}
    if whitening is not None:
        blob["whitening"] = whitening
        metadata["whitening"] = _whitening_record(whitening)
    _atomic_save(blob, out)
    _atomic_write_json(metadata, out.with_name(out.stem + ".json"))
    log(f"wrote {out} after {step} steps ({seconds / 60:.1f} min): {metadata['training']['final']}")
    return metadata
