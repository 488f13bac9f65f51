"""Multi-view patches of 3-D points from posed RGB-D frames (no rmbp_rs import: arrays in, arrays out).

Three steps, each batched over points (no per-pixel Python loops):

1. `visibility`: where each point projects in each frame and whether that frame sees it: the
   projection lies inside the image (with a margin) and the frame's own depth there agrees with the
   point's depth (the occlusion test).
2. `choose_views`: per point, `count` of the frames that see it, spread in viewing direction
   (greedy farthest-point on the unit rays camera -> point, from a seeded random start). A point
   seen by fewer frames repeats the ones there are; `ViewSelection.num_distinct` says so.
3. `extract_patches`: square patches covering a fixed metric support radius around each
   projection (pixel radius = focal x radius / depth), turned so that the patch's intensity
   centroid points along +x (ORB's orientation) or, with `orient=False`, left upright in the
   image (the shipped model: cameras rarely roll far between scans, and the turn is noisy),
   sampled bilinearly from an image pyramid level whose pixel matches the sample spacing (so a
   large support does not alias).

Frames are given as arrays: `gray` (F, H, W) uint8, `depth` (F, H, W) float32 metres (0 =
missing), `intrinsics` (3, 3) and `T_ref_camera` (F, 4, 4) camera-to-reference poses; points are
(K, 3) in the reference frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch.nn import functional as F

__all__ = [
    "PatchSettings",
    "ViewSelection",
    "Visibility",
    "choose_views",
    "extract_patches",
    "multiview_patches",
    "visibility",
]


@dataclass(frozen=True)
class PatchSettings:
    """How patches are cut; saved with a model's weights so training and use agree.

    Attributes:
        support_radius: half the patch side in metres, at the point.
        depth_tolerance: the occlusion test keeps a view when |frame depth - point depth| is below
            `depth_tolerance + depth_tolerance_per_metre * point depth` (Kinect noise grows with depth).
        depth_tolerance_per_metre: see above.
        border: projections closer than this many pixels to the image edge are not views.
        orient: turn each patch to its intensity-centroid direction (False: upright in its image).
    """

    support_radius: float = 0.12
    depth_tolerance: float = 0.03
    depth_tolerance_per_metre: float = 0.02
    border: int = 8
    orient: bool = True

    def __post_init__(self) -> None:
        for name in ("support_radius", "depth_tolerance"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive finite number, got {value!r}")


@dataclass(frozen=True)
class Visibility:
    """Per point and frame: (K, F) `visible`, `pixels` (K, F, 2) x/y, `depth` (K, F) along the camera z."""

    visible: NDArray[np.bool_]
    pixels: NDArray[np.float32]
    depth: NDArray[np.float32]
    rays: NDArray[np.float32]
    """(K, F, 3) unit viewing directions (camera centre -> point) in the reference frame."""


def visibility(
    points: NDArray[np.float64],
    depth: NDArray[np.float32],
    intrinsics: NDArray[np.float64],
    T_ref_camera: NDArray[np.float64],
    settings: PatchSettings = PatchSettings(),
    *,
    chunk: int = 4096,
) -> Visibility:
    """Projects every point into every frame and runs the occlusion test against the frame's depth."""
    points = np.asarray(points, dtype=np.float64)
    num_frames, height, width = depth.shape
    T_camera_ref = np.linalg.inv(np.asarray(T_ref_camera, dtype=np.float64))
    centres = np.asarray(T_ref_camera, dtype=np.float64)[:, :3, 3]
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    K = len(points)
    visible = np.zeros((K, num_frames), dtype=bool)
    pixels = np.zeros((K, num_frames, 2), dtype=np.float32)
    z_all = np.zeros((K, num_frames), dtype=np.float32)
    rays = np.zeros((K, num_frames, 3), dtype=np.float32)
    frame_index = np.arange(num_frames)[None, :]
    for start in range(0, K, chunk):
        p = points[start : start + chunk]
        # (n, F, 3) camera coordinates of every point in every frame.
        cam = np.einsum("fij,nj->nfi", T_camera_ref[:, :3, :3], p) + T_camera_ref[None, :, :3, 3]
        z = cam[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = fx * cam[..., 0] / z + cx
            v = fy * cam[..., 1] / z + cy
        b = settings.border
        inside = (z > 0.1) & (u >= b) & (u <= width - 1 - b) & (v >= b) & (v <= height - 1 - b)
        ui = np.clip(np.rint(np.nan_to_num(u)), 0, width - 1).astype(np.int64)
        vi = np.clip(np.rint(np.nan_to_num(v)), 0, height - 1).astype(np.int64)
        measured = depth[np.broadcast_to(frame_index, ui.shape), vi, ui]
        tolerance = settings.depth_tolerance + settings.depth_tolerance_per_metre * z
        seen = inside & (measured > 0) & (np.abs(measured - z) < tolerance)
        ray = p[:, None, :] - centres[None, :, :]
        ray /= np.maximum(np.linalg.norm(ray, axis=2, keepdims=True), 1e-12)
        rows = slice(start, start + len(p))
        visible[rows] = seen
        pixels[rows, :, 0] = np.where(seen, u, 0)
        pixels[rows, :, 1] = np.where(seen, v, 0)
        z_all[rows] = np.where(seen, z, 0)
        rays[rows] = ray
    return Visibility(visible=visible, pixels=pixels, depth=z_all, rays=rays)


@dataclass(frozen=True)
class ViewSelection:
    """(K, count) chosen frame indices and how many of them are distinct frames (K,)."""

    frames: NDArray[np.int64]
    num_distinct: NDArray[np.int64]
    rays: NDArray[np.float32] | None = None
    """(K, count, 3) the chosen views' unit rays, when the caller kept them (`multiview_patches`)."""

    def centre(self) -> NDArray[np.int64]:
        """(K,) slot of the view nearest the mean viewing direction of the chosen ones."""
        if self.rays is None:
            return np.zeros(len(self.frames), dtype=np.int64)
        mean = self.rays.mean(axis=1, keepdims=True)
        return np.argmax((self.rays * mean).sum(axis=2), axis=1).astype(np.int64)


def choose_views(
    visible: NDArray[np.bool_], rays: NDArray[np.float32], count: int, rng: np.random.Generator
) -> ViewSelection:
    """`count` seeing frames per point, spread in viewing direction; rows with no view get -1."""
    K, num_frames = visible.shape
    frames = np.full((K, count), -1, dtype=np.int64)
    num_visible = visible.sum(axis=1)
    has = num_visible > 0
    # Seeded random start among the visible frames of each point.
    scores = np.where(visible, rng.random((K, num_frames)), -1.0)
    frames[:, 0] = np.where(has, scores.argmax(axis=1), -1)
    rows = np.arange(K)
    # Smallest angle-cosine distance to the chosen set: 1 - max cos.
    chosen_ray = rays[rows, np.maximum(frames[:, 0], 0)]
    min_gap = 1.0 - np.einsum("kfi,ki->kf", rays, chosen_ray)
    taken = np.zeros((K, num_frames), dtype=bool)
    taken[rows, np.maximum(frames[:, 0], 0)] = True
    for slot in range(1, count):
        candidates = visible & ~taken
        gap = np.where(candidates, min_gap, -np.inf)
        best = gap.argmax(axis=1)
        ok = candidates[rows, best]
        # Fewer distinct views than `count`: repeat the chosen ones in order.
        repeat_from = frames[rows, slot % np.maximum(num_visible, 1)]
        frames[:, slot] = np.where(ok, best, np.where(has, repeat_from, -1))
        taken[rows[ok], best[ok]] = True
        new_ray = rays[rows, np.maximum(frames[:, slot], 0)]
        min_gap = np.minimum(min_gap, 1.0 - np.einsum("kfi,ki->kf", rays, new_ray))
    return ViewSelection(frames=frames, num_distinct=np.minimum(num_visible, count).astype(np.int64))


def _pyramid(gray: torch.Tensor, levels: int) -> list[torch.Tensor]:
    """(F, H, W) float32 images halved `levels - 1` times by 2x2 averaging."""
    out = [gray]
    for _ in range(levels - 1):
        out.append(F.avg_pool2d(out[-1][:, None], 2, ceil_mode=True)[:, 0])
    return out


def _bilinear(images: torch.Tensor, frame: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Samples `images[frame]` at (x, y) (pixel coordinates, any shape per frame row), edge-clamped."""
    _, height, width = images.shape
    x = x.clamp(0, width - 1)
    y = y.clamp(0, height - 1)
    x0 = x.floor().clamp(max=width - 2).long()
    y0 = y.floor().clamp(max=height - 2).long()
    ax = (x - x0).clamp(0, 1)
    ay = (y - y0).clamp(0, 1)
    flat = images.reshape(-1)
    base = frame.view(-1, *([1] * (x.ndim - 1))) * (height * width) + y0 * width + x0
    v00 = flat[base]
    v01 = flat[base + 1]
    v10 = flat[base + width]
    v11 = flat[base + width + 1]
    return (v00 * (1 - ax) + v01 * ax) * (1 - ay) + (v10 * (1 - ax) + v11 * ax) * ay


def _sample(
    pyramid: list[torch.Tensor],
    frame: torch.Tensor,
    centre: torch.Tensor,
    radius_px: torch.Tensor,
    angle: torch.Tensor,
    size: int,
    gather: bool = False,
) -> torch.Tensor:
    """(N, size, size) patches: a grid of `size` samples over [-r, r]^2, turned by `angle`, from
    the pyramid level whose pixel is not larger than the sample spacing.

    Level lv's pixel i covers level 0's pixels [i s, (i + 1) s), s = 2^lv, so a level-0 coordinate
    x reads level lv at (x + 0.5) / s - 0.5. By default one grid_sample per (frame, level) present
    samples all of that image's views at once; `gather` reads each level once for all images
    (`_bilinear`), the same bilinear, edge-clamped values up to float rounding.
    """
    n = len(frame)
    steps = (torch.arange(size, dtype=torch.float32, device=centre.device) + 0.5) / size * 2 - 1  # cell centres in [-1, 1]
    gy, gx = torch.meshgrid(steps, steps, indexing="ij")
    cos, sin = torch.cos(angle).view(n, 1, 1), torch.sin(angle).view(n, 1, 1)
    r = radius_px.view(n, 1, 1)
    x = centre[:, 0].view(n, 1, 1) + r * (cos * gx - sin * gy)
    y = centre[:, 1].view(n, 1, 1) + r * (sin * gx + cos * gy)
    spacing = 2 * radius_px / size
    level = torch.clamp(torch.floor(torch.log2(spacing.clamp(min=1.0))), 0, len(pyramid) - 1).long()
    out = torch.empty((n, size, size), dtype=torch.float32, device=centre.device)
    if gather:
        for lv in torch.unique(level).tolist():
            rows = torch.nonzero(level == lv).squeeze(1)
            scale = 2.0**lv
            out[rows] = _bilinear(pyramid[lv], frame[rows], (x[rows] + 0.5) / scale - 0.5, (y[rows] + 0.5) / scale - 0.5)
        return out
    # The loop runs over images, never over pixels.
    group = frame * len(pyramid) + level
    for key in torch.unique(group).tolist():
        rows = torch.nonzero(group == key).squeeze(1)
        image_index, lv = divmod(int(key), len(pyramid))
        image = pyramid[lv][image_index]
        height, width = image.shape
        scale = 2.0**lv
        # grid_sample's align_corners=False maps pixel i's centre to (2 i + 1) / W - 1.
        gx_norm = (x[rows] + 0.5) / scale / width * 2 - 1
        gy_norm = (y[rows] + 0.5) / scale / height * 2 - 1
        grid = torch.stack([gx_norm, gy_norm], dim=-1).reshape(1, -1, size, 2)
        sampled = F.grid_sample(image[None, None], grid, mode="bilinear", padding_mode="border", align_corners=False)
        out[rows] = sampled.reshape(len(rows), size, size)
    return out


def _centroid_angle(patches: torch.Tensor) -> torch.Tensor:
    """ORB's orientation: the angle of the intensity centroid within the inscribed disc."""
    size = patches.shape[-1]
    steps = (torch.arange(size, dtype=torch.float32, device=patches.device) + 0.5) / size * 2 - 1
    gy, gx = torch.meshgrid(steps, steps, indexing="ij")
    disc = (gx**2 + gy**2 <= 1).to(torch.float32)
    weights = patches * disc
    return torch.atan2((weights * gy).sum(dim=(1, 2)), (weights * gx).sum(dim=(1, 2)))


def extract_patches(
    gray: NDArray[np.uint8] | torch.Tensor | None,
    frames: NDArray[np.int64],
    pixels: NDArray[np.float32],
    depth: NDArray[np.float32],
    focal: float,
    *,
    size: int,
    settings: PatchSettings = PatchSettings(),
    radius_scale: NDArray[np.float32] | None = None,
    extra_angle: NDArray[np.float32] | None = None,
    pyramid: list[torch.Tensor] | None = None,
    gather: bool = False,
) -> torch.Tensor:
    """(N, size, size) float32 patches in [0, 255] for N (frame, pixel, depth) views.

    `radius_scale` and `extra_angle` (per view) are training augmentations: a jittered support and
    a turn added after orientation normalisation. `pyramid` (from a previous call's images) replaces
    `gray`; the patches are cut where it lies (a GPU's pyramid gives patches on the GPU).
    `gather=True` samples each pyramid level in one indexed read instead of one `grid_sample`
    per image and level (the same bilinear, edge-clamped values up to float rounding): training's
    choice, whose batches touch hundreds of images, where the per-image calls cost more than the
    sampling; descriptors keep the per-image path, so cached figures stay reproducible.
    """
    if pyramid is None:
        if gray is None:
            raise ValueError("gray: the images are needed when no pyramid is given")
        images = torch.as_tensor(np.asarray(gray), dtype=torch.float32) if not isinstance(gray, torch.Tensor) else gray.float()
        pyramid = _pyramid(images, 5)
    device = pyramid[0].device
    frame = torch.as_tensor(np.asarray(frames, dtype=np.int64), device=device)
    centre = torch.as_tensor(np.asarray(pixels, dtype=np.float32), device=device)
    z = torch.as_tensor(np.asarray(depth, dtype=np.float32), device=device).clamp(min=1e-3)
    radius_px = float(focal) * float(settings.support_radius) / z
    if radius_scale is not None:
        radius_px = radius_px * torch.as_tensor(np.asarray(radius_scale, dtype=np.float32), device=device)
    angle = torch.zeros(len(frame), dtype=torch.float32, device=device)
    if settings.orient:
        # A first, upright pass measures the orientation; the second cuts the turned patch.
        # (at half resolution: a centroid needs no fine detail)
        angle = _centroid_angle(_sample(pyramid, frame, centre, radius_px, angle, max(8, size // 2), gather) - 128.0)
    if extra_angle is not None:
        angle = angle + torch.as_tensor(np.asarray(extra_angle, dtype=np.float32), device=device)
    return _sample(pyramid, frame, centre, radius_px, angle, size, gather)


def _check_inputs(points: object, gray: object, depth: object, intrinsics: object, T_ref_camera: object) -> None:
    """Clear errors, naming the argument, for the shapes `multiview_patches` needs."""
    p, g, d = np.asarray(points), np.asarray(gray), np.asarray(depth)
    K, T = np.asarray(intrinsics), np.asarray(T_ref_camera)
    if p.ndim != 2 or p.shape[1] != 3 or not np.isfinite(p).all():
        raise ValueError(f"points: expected a finite (K, 3) array, got shape {p.shape}")
    if g.ndim != 3 or g.dtype != np.uint8:
        raise ValueError(f"gray: expected (F, H, W) uint8 images, got shape {g.shape} dtype {g.dtype}")
    if d.shape != g.shape:
        raise ValueError(f"depth: expected the images' shape {g.shape}, got {d.shape}")
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0:
        raise ValueError(f"intrinsics: expected a finite 3x3 K with a positive focal length, got shape {K.shape}")
    if T.shape != (len(g), 4, 4) or not np.isfinite(T).all():
        raise ValueError(f"T_ref_camera: expected ({len(g)}, 4, 4) finite poses, one per image, got shape {T.shape}")


def multiview_patches(
    points: NDArray[np.float64],
    gray: NDArray[np.uint8],
    depth: NDArray[np.float32],
    intrinsics: NDArray[np.float64],
    T_ref_camera: NDArray[np.float64],
    *,
    views: int,
    size: int,
    settings: PatchSettings = PatchSettings(),
    seed: int = 0,
) -> tuple[torch.Tensor, ViewSelection]:
    """(K, views, size, size) patches of `points`, and which frames gave them.

    Rows whose point no frame sees are zeros with `num_distinct == 0`; the caller decides what to
    do with them (the pipeline reports how many).
    """
    _check_inputs(points, gray, depth, intrinsics, T_ref_camera)
    seen = visibility(points, depth, intrinsics, T_ref_camera, settings)
    selection = choose_views(seen.visible, seen.rays, views, np.random.default_rng(seed))
    K = len(points)
    frames = selection.frames
    ok = frames >= 0
    safe = np.where(ok, frames, 0)
    rows = np.arange(K)[:, None]
    pix = seen.pixels[rows, safe]
    z = seen.depth[rows, safe]
    out = torch.zeros((K, views, size, size), dtype=torch.float32)
    if ok.any():
        flat_ok = ok.reshape(-1)
        patches = extract_patches(
            gray,
            safe.reshape(-1)[flat_ok],
            pix.reshape(-1, 2)[flat_ok],
            z.reshape(-1)[flat_ok],
            float(intrinsics[0, 0]),
            size=size,
            settings=settings,
        )
        out.view(-1, size, size)[torch.as_tensor(flat_ok)] = patches
    chosen_rays = seen.rays[rows, safe]
    return out, ViewSelection(selection.frames, selection.num_distinct, chosen_rays)
