"""The MVDesc network (Zhou et al. 2018, section 3.1): towers with shared weights, one per view,
fused by Fuseption-ResNet (or plain view pooling), then Conv7 and L2 normalisation.

Shapes: a batch of keypoints is `(B, V, S, S)` float32 grey patches, already normalised
((intensity - 128) / 160, see `normalise`), V = `views`, S = the tower's patch size (64 for the
MatchNet tower, 32 for the light and TFeat ones). The output is `(B, dim)`, unit length.

Conv7 is a 3x3, stride-2 convolution; on the towers' 8x8 maps it leaves a 4x4 map of `dim`
channels. The paper's supplement (which we do not have) says how that map becomes one vector; we
average it over space (global average pooling) before normalising, so the output is exactly `dim`
values whatever the patch size, and every one of the 16 positions contributes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Literal

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["MVDesc", "ModelSpec", "TOWERS", "normalise"]

# Input normalisation of the paper: (intensity - 128) / 160.
_MEAN = 128.0
_SCALE = 160.0

TOWERS = ("matchnet", "light", "tfeat")
FUSIONS = ("frn", "pool")


def normalise(patches_uint8: torch.Tensor) -> torch.Tensor:
    """Grey patches in [0, 255] (any dtype) as the network's input, float32."""
    return (patches_uint8.to(torch.float32) - _MEAN) / _SCALE


def _matchnet_tower() -> nn.Sequential:
    # MatchNet's feature network without bottleneck and metric network: 64x64 -> 64 maps of 8x8.
    # Pools of 3x3, stride 2, padded by 1 so that each halves the map exactly (64 -> 32 -> 16 -> 8).
    return nn.Sequential(
        nn.Conv2d(1, 24, 7, padding=3), nn.ReLU(inplace=True), nn.MaxPool2d(3, 2, padding=1),
        nn.Conv2d(24, 64, 5, padding=2), nn.ReLU(inplace=True), nn.MaxPool2d(3, 2, padding=1),
        nn.Conv2d(64, 96, 3, padding=1), nn.ReLU(inplace=True),
        nn.Conv2d(96, 96, 3, padding=1), nn.ReLU(inplace=True),
        nn.Conv2d(96, 64, 3, padding=1), nn.ReLU(inplace=True), nn.MaxPool2d(3, 2, padding=1),
    )


def _light_tower() -> nn.Sequential:
    # TFeat-sized (two convolutions) on 32x32 views, for the CPU: 32 -> conv7 26 -> pool 13 ->
    # conv6 8, so it hands the fusion the same 64 maps of 8x8 as the MatchNet tower.
    return nn.Sequential(
        nn.Conv2d(1, 32, 7), nn.ReLU(inplace=True), nn.MaxPool2d(2, 2),
        nn.Conv2d(32, 64, 6), nn.ReLU(inplace=True),
    )


def _tfeat_tower() -> nn.Sequential:
    # TFeat's feature network (Balntas et al. 2016, vbalnt/tfeat) without its fully connected
    # layer: each patch normalised by its own mean and spread (InstanceNorm), so that a view's
    # exposure and contrast do not reach the descriptor, then the light tower's two convolutions
    # with TFeat's tanh. Its layer indices are TFeat's `features.*`, so that its published weights
    # (trained on UBC Liberty patches) initialise it (`TrainSettings.init_tower`).
    return nn.Sequential(
        nn.InstanceNorm2d(1, affine=False), nn.Conv2d(1, 32, 7), nn.Tanh(), nn.MaxPool2d(2, 2),
        nn.Conv2d(32, 64, 6), nn.Tanh(),
    )


_TOWER_BUILDERS = {"matchnet": _matchnet_tower, "light": _light_tower, "tfeat": _tfeat_tower}


@dataclass(frozen=True)
class ModelSpec:
    """Everything that fixes the architecture; saved with the weights."""

    dim: int = 32
    tower: Literal["matchnet", "light", "tfeat"] = "light"
    fusion: Literal["frn", "pool"] = "frn"
    views: int = 3

    def __post_init__(self) -> None:
        if not isinstance(self.dim, int) or self.dim < 1:
            raise ValueError(f"dim: expected a positive int, got {self.dim!r}")
        if self.tower not in TOWERS:
            raise ValueError(f"tower: expected one of {TOWERS}, got {self.tower!r}")
        if self.fusion not in FUSIONS:
            raise ValueError(f"fusion: expected one of {FUSIONS}, got {self.fusion!r}")
        if not isinstance(self.views, int) or self.views < 1:
            raise ValueError(f"views: expected a positive int, got {self.views!r}")

    @property
    def patch_size(self) -> int:
        """Side of the tower's input patch, pixels."""
        return 64 if self.tower == "matchnet" else 32

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class _Fuseption(nn.Module):
    """The residual branch: views' maps concatenated, 3x3 / 1x3 / 3x1 convolutions of 32 channels
    side by side, concatenated, merged back to the tower's channel count by the 1x1 Conv6."""

    def __init__(self, channels: int, views: int) -> None:
        super().__init__()
        width = channels * views
        self.conv3x3 = nn.Conv2d(width, 32, (3, 3), padding=(1, 1))
        self.conv1x3 = nn.Conv2d(width, 32, (1, 3), padding=(0, 1))
        self.conv3x1 = nn.Conv2d(width, 32, (3, 1), padding=(1, 0))
        self.conv6 = nn.Conv2d(96, channels, 1)

    def forward(self, stacked: torch.Tensor) -> torch.Tensor:
        branches = [F.relu(conv(stacked)) for conv in (self.conv3x3, self.conv1x3, self.conv3x1)]
        return F.relu(self.conv6(torch.cat(branches, dim=1)))


class MVDesc(nn.Module):
    """MVDesc: `MVDesc(dim=32 | 128, tower="matchnet" | "light" | "tfeat", fusion="frn" | "pool", views=3)`.

    `fusion="pool"` is the paper's view-pooling ablation (element-wise max over views, no
    Fuseption branch); `views=1` is a single-view descriptor with the same tower and Conv7 (the
    fusion then sees one view: pooling is the identity and Fuseption a residual block on it).
    """

    def __init__(
        self,
        dim: int = 32,
        tower: Literal["matchnet", "light", "tfeat"] = "light",
        fusion: Literal["frn", "pool"] = "frn",
        views: int = 3,
    ) -> None:
        super().__init__()
        self.spec = ModelSpec(dim=dim, tower=tower, fusion=fusion, views=views)
        self.tower = _TOWER_BUILDERS[tower]()
        channels = 64
        self.fuseption = _Fuseption(channels, views) if fusion == "frn" else None
        # Conv7: no activation; its channels are the descriptor.
        self.conv7 = nn.Conv2d(channels, dim, 3, stride=2, padding=1)

    @property
    def patch_size(self) -> int:
        return self.spec.patch_size

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        if patches.ndim != 4 or patches.shape[1] != self.spec.views or patches.shape[2:] != (self.patch_size,) * 2:
            raise ValueError(
                f"patches: expected (B, {self.spec.views}, {self.patch_size}, {self.patch_size}), got {tuple(patches.shape)}"
            )
        batch, views = patches.shape[:2]
        maps = self.tower(patches.reshape(batch * views, 1, *patches.shape[2:]))
        maps = maps.reshape(batch, views, *maps.shape[1:])
        fused = maps.max(dim=1).values  # view pooling, the shortcut
        if self.fuseption is not None:
            fused = fused + self.fuseption(maps.flatten(1, 2))
        out = self.conv7(fused).mean(dim=(2, 3))
        return F.normalize(out, dim=1)
