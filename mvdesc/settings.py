"""The training run's settings, free of torch so that command lines can show their defaults cheaply."""

from __future__ import annotations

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
    """Steps at which a copy of the weights is kept as `OUT@STEP.pt` (equal-budget comparisons)."""
