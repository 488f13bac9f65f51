"""The training run's settings, free of torch so that command lines can show their defaults cheaply."""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["TrainSettings"]


@dataclass(frozen=True)
class TrainSettings:
    """The run's knobs. Defaults are the paper's optimiser (SGD, momentum 0.9, weight decay 5e-4,
    batch 256, lr 1e-4 dropping 30% per epoch); `epoch_steps` says how many steps an epoch is."""

    steps: int = 20000
    batch: int = 256
    optimizer: str = "sgd"
    lr: float = 1e-4
    momentum: float = 0.9
    weight_decay: float = 5e-4
    lr_drop: float = 0.3
    epoch_steps: int = 2000
    seed: int = 0
    ref_stride: int = 5
    points_per_ref: int = 200
    min_views: int = 6
    validation_fraction: float = 0.1
    checkpoint_every: int = 200
    max_minutes: float | None = None
    threads: int | None = None
    keep_at: tuple[int, ...] = ()
    """Steps at which a copy of the weights is kept as `OUT@STEP.pt` (equal-budget comparisons; the
    network as it is then, without a whitening: `--whiten-only` gives it one)."""
    init_tower: str | None = None
    """A TFeat state dict (`features.*` keys, e.g. `tfeat-liberty.params`) whose feature network
    initialises the tower before step 0; only for `tower="tfeat"`. Fusion and Conv7 start random."""
    blur: float = 0.0
    """Largest Gaussian blur (sigma, in patch pixels) of a view's augmentation: each view is
    blurred by sigma ~ U(0, blur), as consecutive RGB-D frames are by camera motion (0: none)."""
    pixel_jitter: float = 1.0
    """Largest shift (image pixels) of a view's projected point in the augmentation: each view's
    patch centre moves by U(-J, J) in x and y. With 0.2 m patches at 2 m depth one patch pixel is
    about 3.7 image pixels (7-Scenes); the harness's keypoints of two fragments lie centimetres apart."""
    negative_radius: float = 0.06
    """Points closer than this (metres) are never each other's negatives, and the spatial
    neighbours drawn into a batch lie beyond it (and beyond 0.08 m). The harness counts a match
    right within 0.1 m, and 0.2 m patches of points 6-10 cm apart overlap by most of their area."""
    whiten_pairs: int = 15360
    """Positive pairs of the training tracks (no augmentation) whose descriptor differences fit the
    output's learned whitening when the run ends (Radenovic et al. 2018); 0: none."""
    init_weights: str | None = None
    """An MVDesc weights file of the same model spec whose every weight starts the run (a run
    continued under new patch settings; the optimiser and the learning-rate schedule start afresh)."""

    def __post_init__(self) -> None:
        for name, low in (("steps", 1), ("batch", 2), ("epoch_steps", 1), ("checkpoint_every", 1), ("ref_stride", 1), ("points_per_ref", 1), ("min_views", 2), ("seed", 0)):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise ValueError(f"{name}: expected an int >= {low}, got {value!r}")
        for name in ("lr", "weight_decay", "momentum", "lr_drop"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0 or (name == "lr" and value == 0):
                raise ValueError(f"{name}: expected a finite number {'> 0' if name == 'lr' else '>= 0'}, got {value!r}")
        if self.max_minutes is not None and not (math.isfinite(self.max_minutes) and self.max_minutes > 0):
            raise ValueError(f"max_minutes: expected a positive number or None, got {self.max_minutes!r}")
        if self.threads is not None and (not isinstance(self.threads, int) or self.threads < 1):
            raise ValueError(f"threads: expected an int >= 1 or None, got {self.threads!r}")
        if self.init_tower is not None and not isinstance(self.init_tower, str):
            raise ValueError(f"init_tower: expected a path (str) or None, got {self.init_tower!r}")
        if self.init_weights is not None and not isinstance(self.init_weights, str):
            raise ValueError(f"init_weights: expected a path (str) or None, got {self.init_weights!r}")
        if self.init_weights is not None and self.init_tower is not None:
            raise ValueError("init_weights: give either init_weights or init_tower, not both")
        if not isinstance(self.whiten_pairs, int) or isinstance(self.whiten_pairs, bool) or self.whiten_pairs < 0:
            raise ValueError(f"whiten_pairs: expected an int >= 0, got {self.whiten_pairs!r}")
        if not isinstance(self.blur, (int, float)) or not math.isfinite(self.blur) or not 0 <= self.blur <= 4:
            raise ValueError(f"blur: expected a sigma in [0, 4] patch pixels, got {self.blur!r}")
        if not isinstance(self.pixel_jitter, (int, float)) or not math.isfinite(self.pixel_jitter) or not 0 <= self.pixel_jitter <= 20:
            raise ValueError(f"pixel_jitter: expected image pixels in [0, 20], got {self.pixel_jitter!r}")
        if not isinstance(self.negative_radius, (int, float)) or not math.isfinite(self.negative_radius) or not 0 < self.negative_radius < 0.3:
            raise ValueError(f"negative_radius: expected metres in (0, 0.3) (the spatial neighbours reach 0.3 m), got {self.negative_radius!r}")
        if not 0 < self.validation_fraction < 1:
            raise ValueError(f"validation_fraction: expected a number in (0, 1), got {self.validation_fraction!r}")
