"""What each stage returns, and `RegistrationResult`, the outcome of `register`."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rmbp_rs.pipeline.config import RegistrationConfig

__all__ = ["FilterResult", "RefineResult", "RegistrationResult", "SolveResult", "inlier_mask"]


@dataclass(frozen=True)
class FilterResult:
    """What the filter decided about each putative match.

    Attributes:
        kept: (M,) bool, matches passed to the solver.
        prior: (M,) float64, the unary term given to RMBP (0.5 when uniform or not run).
        belief: (M,) float64 RMBP inlier beliefs, or `None` when RMBP did not run.
        iterations: RMBP sweeps of its last round (0 when it did not run).
    """

    kept: NDArray[np.bool_] = field(repr=False)
    prior: NDArray[np.float64] = field(repr=False)
    belief: NDArray[np.float64] | None = field(repr=False)
    iterations: int = 0

    @property
    def num_kept(self) -> int:
        """Number of kept matches."""
        return int(np.count_nonzero(self.kept))


@dataclass(frozen=True)
class SolveResult:
    """A transform from correspondences.

    Attributes:
        T_target_source: (4, 4), maps source points into the target frame.
        inliers: (K,) bool, correspondences with residual below `max_correspondence_distance`.
        iterations: RANSAC hypotheses or FGR iterations.
        max_correspondence_distance: the inlier distance used.
        support: when the consensus was counted over more matches than `inliers` covers (see
            `SolveConfig.consensus`), how many agreed; `None` otherwise.
        hypotheses: (H, 4, 4), RANSAC's best distinct hypotheses, best supported first (empty
            for FGR).
        hypothesis_support: (H,) int64, the support of each hypothesis.
        hypothesis_fitness: (H,) keypoint fitness of each hypothesis when they were verified
            (`SolveConfig.verify="fitness"`), else `None`.
    """

    T_target_source: NDArray[np.float64] = field(repr=False)
    inliers: NDArray[np.bool_] = field(repr=False)
    iterations: int
    max_correspondence_distance: float
    support: int | None = None
    hypotheses: NDArray[np.float64] = field(repr=False, default_factory=lambda: np.zeros((0, 4, 4)))
    hypothesis_support: NDArray[np.int64] = field(repr=False, default_factory=lambda: np.zeros(0, dtype=np.int64))
    hypothesis_fitness: NDArray[np.float64] | None = field(repr=False, default=None)

    @property
    def num_inliers(self) -> int:
        """Number of matches that agree with the transform (the consensus)."""
        return int(np.count_nonzero(self.inliers)) if self.support is None else self.support


@dataclass(frozen=True)
class RefineResult:
    """ICP's outcome (Open3D's words)."""

    T_target_source: NDArray[np.float64] = field(repr=False)
    fitness: float
    inlier_rmse: float


@dataclass(frozen=True)
class RegistrationResult:
    """The outcome of `register`.

    Attributes:
        T_target_source: (4, 4) float64, maps source points into the target frame. Meaningful
            only when `converged`; otherwise the solver's best guess (or the identity), kept for
            debugging.
        converged: `True` when at least `SolveConfig.min_inliers` matches survived the solver.
        reason: `None` on success, else why the registration failed.
        fitness: fraction of downsampled source points with a target point within the last
            stage's `max_correspondence_distance` under `T_target_source` (Open3D's
            `evaluate_registration`, or ICP's own when refined): the overlap.
        inlier_rmse: RMS distance of those point pairs.
        num_inliers: matches that agree with the transform, among the set RANSAC counted support
            over (`SolveConfig.consensus`: every source keypoint's nearest target descriptor by
            default, the putative or the kept matches otherwise).
        keypoints_source: (Ks, 3) source keypoints (source frame).
        keypoints_target: (Kt, 3) target keypoints (target frame).
        putative_matches: (M, 2) int64 `[source keypoint, target keypoint]`, all putative matches.
        descriptor_distances: (M,) float32, squared descriptor distance of each putative match.
        prior: (M,) float64, RMBP's unary term per putative match.
        belief: (M,) float64 RMBP beliefs, or `None` when the filter was not RMBP.
        kept: (M,) bool, putative matches the filter kept.
        correspondence_set: (K, 2) int64, the kept matches (`putative_matches[kept]`), indices into
            the keypoints. Unlike Open3D (which lists only the inliers), `inliers` marks those.
        inliers: (K,) bool, solver inliers among `correspondence_set`.
        iterations: RANSAC hypotheses (or FGR iterations) drawn.
        timings: seconds per stage, in pipeline order, plus `"total"`.
        parameters: the derived values the run used (voxel size, distances, radii, counts), and
            the verdict's figures: `"support_thickness"` (how far the supporting matches extend
            out of their best-fitting plane, the thinner of the two directions'
            `"support_thickness_source_to_target"` and `"support_thickness_target_to_source"`;
            `SolveConfig.min_thickness_factor`),
            `"chosen_keypoint_fitness"`, `"runner_up_keypoint_fitness"`, and for inputs with RGB-D
            views `"free_space_violation"` (the share of each cloud's projections into the
            other's depth frames that lies in space the camera saw empty, the larger direction;
            `None` for bare clouds; `SolveConfig.max_free_space`) with `"free_space_projections"`,
            and `"runner_up_free_space_violation"` where a runner-up was checked (`min_margin`).
        config: the configuration used.
        margin: how clearly the evidence singles out the pose: `(f_best - f_runner_up) / f_best`
            with f the keypoint fitness of the chosen pose and of the best pose of a different
            basin (`SolveConfig.basin_factor`); 1.0 when no other basin was proposed; `None` when
            not measured (FGR, `verify="support"`, or no solve).
        T_runner_up: (4, 4) that runner-up pose, or `None`.
    """

    T_target_source: NDArray[np.float64] = field(repr=False)
    converged: bool
    reason: str | None
    fitness: float
    inlier_rmse: float
    num_inliers: int
    keypoints_source: NDArray[np.float64] = field(repr=False)
    keypoints_target: NDArray[np.float64] = field(repr=False)
    putative_matches: NDArray[np.int64] = field(repr=False)
    descriptor_distances: NDArray[np.float32] = field(repr=False)
    prior: NDArray[np.float64] = field(repr=False)
    belief: NDArray[np.float64] | None = field(repr=False)
    kept: NDArray[np.bool_] = field(repr=False)
    correspondence_set: NDArray[np.int64] = field(repr=False)
    inliers: NDArray[np.bool_] = field(repr=False)
    iterations: int
    timings: dict[str, float] = field(repr=False)
    parameters: dict[str, Any] = field(repr=False)
    config: RegistrationConfig = field(repr=False)
    margin: float | None = None
    T_runner_up: NDArray[np.float64] | None = field(repr=False, default=None)

    @property
    def num_putative(self) -> int:
        """Number of putative matches."""
        return int(self.putative_matches.shape[0])

    @property
    def num_kept(self) -> int:
        """Number of matches the filter kept."""
        return int(self.correspondence_set.shape[0])

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready summary: transform, counts, timings, derived parameters and the config
        (per-match arrays are left out; `--matches` writes those)."""
        return {
            "converged": self.converged,
            "reason": self.reason,
            "T_target_source": self.T_target_source.tolist(),
            "fitness": self.fitness,
            "inlier_rmse": self.inlier_rmse,
            "num_keypoints_source": int(self.keypoints_source.shape[0]),
            "num_keypoints_target": int(self.keypoints_target.shape[0]),
            "num_putative": self.num_putative,
            "num_kept": self.num_kept,
            "num_kept_agreeing": int(np.count_nonzero(self.inliers)),
            "num_inliers": self.num_inliers,
            "iterations": self.iterations,
            "margin": self.margin,
            "T_runner_up": None if self.T_runner_up is None else self.T_runner_up.tolist(),
            "timings": dict(self.timings),
            "parameters": dict(self.parameters),
            "config": asdict(self.config),
        }


def inlier_mask(result: RegistrationResult) -> NDArray[np.bool_]:
    """(M,) bool over the putative matches: kept by the filter and an inlier of the solver."""
    mask = np.zeros(result.num_putative, dtype=bool)
    kept_rows = np.flatnonzero(result.kept)
    if len(kept_rows) == len(result.inliers):
        mask[kept_rows[result.inliers]] = True
    return mask
