"""Descriptors from trained weights: the shipped MVDesc models and the TFeat baseline.

`Describer.describe(points, gray, depth, intrinsics, T_ref_camera)` cuts each point's views
(`mvdesc.patches.multiview_patches`) and runs the network in batches, returning (K, dim) float32
descriptors and the `ViewSelection` (which frames, how many distinct). Weights files are what
`mvdesc.training.train` writes: the architecture (`spec`), the patch settings and the training
record travel with the tensors, so a model is always run with the patches it was trained on, and
with the learned whitening fitted on its training tracks where the file has one.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from mvdesc.model import MVDesc, ModelSpec, normalise
from mvdesc.patches import PatchSettings, ViewSelection, multiview_patches

__all__ = ["Describer", "TFeat", "available_weights", "default_weights", "load_tfeat", "weights_path"]

# The shipped default: the light tower, 32-d, Fuseption-ResNet (see the README's model card).
DEFAULT_WEIGHTS = "mvdesc-32"


def available_weights() -> list[str]:
    """Names of the weights shipped inside the package (`mvdesc/weights/NAME.pt`)."""
    folder = resources.files("mvdesc") / "weights"
    if not folder.is_dir():
        return []
    return sorted(p.name[: -len(".pt")] for p in folder.iterdir() if p.name.endswith(".pt"))


def default_weights() -> str:
    return DEFAULT_WEIGHTS


def weights_path(name_or_path: str | os.PathLike[str]) -> Path:
    """A shipped name (`"mvdesc-32"`) or a path to a weights file, as an existing path."""
    candidate = Path(name_or_path)
    if candidate.suffix == ".pt" or os.sep in str(name_or_path):
        if not candidate.is_file():
            raise FileNotFoundError(f"weights: no such file {str(candidate)!r}")
        return candidate
    shipped = resources.files("mvdesc") / "weights" / f"{name_or_path}.pt"
    if not shipped.is_file():
        raise FileNotFoundError(
            f"weights: {str(name_or_path)!r} is neither a file nor a shipped model (shipped: {', '.join(available_weights()) or 'none'})"
        )
    return Path(str(shipped))


def _read_weights(path: Path) -> dict[str, Any]:
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises several kinds on corrupt or foreign files
        raise ValueError(f"weights: {str(path)!r} is not a readable MVDesc weights file ({type(error).__name__}: {error})") from error
    if not isinstance(blob, dict) or blob.get("format") != "mvdesc.weights" or "state_dict" not in blob:
        raise ValueError(f"weights: {str(path)!r} is not an MVDesc weights file (no 'mvdesc.weights' format tag)")
    return blob


class Describer:
    """A loaded MVDesc model with the patch settings it was trained with."""

    def __init__(self, weights: str | os.PathLike[str] = DEFAULT_WEIGHTS, *, device: str = "cpu", batch: int = 512) -> None:
        self.path = weights_path(weights)
        blob = _read_weights(self.path)
        self.spec = ModelSpec(**blob["spec"])
        self.patch_settings = PatchSettings(**blob["patch_settings"])
        self.training: dict[str, Any] = blob.get("training", {})
        self.model = MVDesc(**self.spec.to_dict())
        try:
            self.model.load_state_dict(blob["state_dict"])
        except RuntimeError as error:
            raise ValueError(f"weights: {str(self.path)!r} does not fit model {self.spec}: {error}") from error
        self.model.to(device).eval()
        self.device = device
        self.batch = batch
        # The learned whitening (mvdesc.training.fit_whitening): (mean, projection), or None.
        self.whitening: tuple[torch.Tensor, torch.Tensor] | None = None
        if "whitening" in blob:
            try:
                mean = torch.as_tensor(blob["whitening"]["mean"], dtype=torch.float32).reshape(self.spec.dim)
                projection = torch.as_tensor(blob["whitening"]["projection"], dtype=torch.float32).reshape(self.spec.dim, self.spec.dim)
            except (KeyError, TypeError, RuntimeError) as error:
                raise ValueError(f"weights: {str(self.path)!r} has a whitening that does not fit a {self.spec.dim}-d model: {error}") from error
            if not (torch.isfinite(mean).all() and torch.isfinite(projection).all()):
                raise ValueError(f"weights: {str(self.path)!r} has a whitening with non-finite values")
            self.whitening = (mean, projection)

    @property
    def dim(self) -> int:
        return self.spec.dim

    @torch.no_grad()
    def describe_patches(self, patches: torch.Tensor) -> NDArray[np.float32]:
        """(K, V, S, S) patches in [0, 255] -> (K, dim) unit descriptors (whitened where the weights
        file has a whitening)."""
        out = [self.model(normalise(chunk).to(self.device)).cpu() for chunk in torch.split(patches, self.batch)]
        if not out:
            return np.zeros((0, self.dim), dtype=np.float32)
        raw = torch.cat(out)
        if self.whitening is not None:
            mean, projection = self.whitening
            raw = torch.nn.functional.normalize((raw - mean) @ projection.T, dim=1)
        return raw.numpy().astype(np.float32)

    def describe(
        self,
        points: NDArray[np.float64],
        gray: NDArray[np.uint8],
        depth: NDArray[np.float32],
        intrinsics: NDArray[np.float64],
        T_ref_camera: NDArray[np.float64],
        *,
        seed: int = 0,
    ) -> tuple[NDArray[np.float32], ViewSelection]:
        patches, selection = multiview_patches(
            points, gray, depth, intrinsics, T_ref_camera,
            views=self.spec.views, size=self.spec.patch_size, settings=self.patch_settings, seed=seed,
        )  # fmt: skip
        return self.describe_patches(patches), selection


class TFeat(nn.Module):
    """TFeat (Balntas et al. 2016): one 32x32 grey patch -> 128-d, as in vbalnt/tfeat."""

    def __init__(self) -> None:
        super().__init__()
        self.features = nn.Sequential(
            nn.InstanceNorm2d(1, affine=False), nn.Conv2d(1, 32, 7), nn.Tanh(), nn.MaxPool2d(2), nn.Conv2d(32, 64, 6), nn.Tanh()
        )
        self.descr = nn.Sequential(nn.Linear(64 * 8 * 8, 128), nn.Tanh())

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        return self.descr(self.features(patches).flatten(1))


@dataclass
class TFeatDescriber:
    """TFeat on the centre view (the chosen view nearest the mean viewing direction) at 32x32."""

    model: TFeat
    patch_settings: PatchSettings
    batch: int = 1024
    dim: int = 128

    @torch.no_grad()
    def describe_patches(self, patches: torch.Tensor, centre: NDArray[np.int64] | None = None) -> NDArray[np.float32]:
        """(K, V, 32, 32) in [0, 255]: TFeat of view `centre[k]` (default 0) of each keypoint."""
        slot = torch.as_tensor(centre if centre is not None else np.zeros(len(patches), dtype=np.int64))
        single = patches[torch.arange(len(patches)), slot][:, None] / 255.0
        out = [self.model(chunk) for chunk in torch.split(single, self.batch)]
        return torch.cat(out).numpy().astype(np.float32) if out else np.zeros((0, 128), dtype=np.float32)

    def describe(
        self,
        points: NDArray[np.float64],
        gray: NDArray[np.uint8],
        depth: NDArray[np.float32],
        intrinsics: NDArray[np.float64],
        T_ref_camera: NDArray[np.float64],
        *,
        seed: int = 0,
    ) -> tuple[NDArray[np.float32], ViewSelection]:
        patches, selection = multiview_patches(
            points, gray, depth, intrinsics, T_ref_camera, views=3, size=32, settings=self.patch_settings, seed=seed
        )
        return self.describe_patches(patches, selection.centre()), selection


def load_tfeat(path: str | os.PathLike[str], patch_settings: PatchSettings = PatchSettings()) -> TFeatDescriber:
    """TFeat from a `torch.save` state dict (`features.*`, `descr.*` keys), e.g. tfeat-liberty.params."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"tfeat: no such file {str(path)!r}")
    model = TFeat()
    try:
        model.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
    except Exception as error:
        raise ValueError(f"tfeat: {str(path)!r} is not a TFeat state dict ({type(error).__name__}: {error})") from error
    return TFeatDescriber(model.eval(), patch_settings)
