"""Point-cloud registration end to end: `register(source, target)` runs the paper's pipeline.

    downsample -> keypoints -> descriptors -> putative matches -> filter -> solve -> refine

Every step is a public function configured by its own frozen dataclass; `RegistrationConfig`
nests one per stage, and every default and unit is in this file. Lengths are in the clouds' unit
(metres for 3DMatch / 7-Scenes); radii given as `*_factor` are multiples of the voxel size, so one
number (`DownsampleConfig.voxel_size`) sets the scale of the whole pipeline.

Open3D is imported where it is used (inside the functions), so `import rmbp_rs` stays light.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterator, Literal, Protocol, Union, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rmbp_rs._core import InvalidInputError
from rmbp_rs._engine import PutativeMatches, putative_matches, ransac, rmbp
from rmbp_rs._validate import as_float_matrix, positive_number
from rmbp_rs.config import RansacConfig, RMBPConfig
from rmbp_rs.io import write_atomically

__all__ = [
    "CloudLike",
    "DescriptorConfig",
    "DescriptorContext",
    "DescriptorExtractor",
    "DownsampleConfig",
    "FilterConfig",
    "FilterResult",
    "FPFHExtractor",
    "KeypointConfig",
    "MatchConfig",
    "RefineConfig",
    "RefineResult",
    "RegistrationConfig",
    "RegistrationResult",
    "SolveConfig",
    "STRICT_MIN_MARGIN",
    "SolveResult",
    "add_register_command",
    "compute_descriptors",
    "descriptor_extractor",
    "descriptor_prior",
    "detect_keypoints",
    "downsample",
    "filter_matches",
    "format_belief_match_file",
    "keypoint_fitness",
    "load_cloud",
    "match",
    "read_3dmatch_log",
    "refine",
    "register",
    "register_descriptor",
    "run_register",
    "solve",
]

# A point cloud as the pipeline accepts it: a file path (.ply/.pcd/.xyz/.pts), an (N, 3) array,
# an `open3d.geometry.PointCloud`, or any object with a `.points` (N, 3) attribute (a Fragment).
CloudLike = Union[str, "os.PathLike[str]", ArrayLike, Any]

POINT_CLOUD_SUFFIXES = (".ply", ".pcd", ".xyz", ".pts", ".xyzn", ".xyzrgb")

# Descriptor kind -> factory(config) -> extractor. A registry (not a callable in the config) keeps
# the config a plain, comparable, JSON-able value. Defined before the configs, which check it.
_DESCRIPTORS: dict[str, Callable[[DescriptorConfig], DescriptorExtractor]] = {
    "fpfh": lambda config: FPFHExtractor(),
}


# ----------------------------------------------------------------------------------------------
# Configuration: one frozen dataclass per stage, validated on construction.
# ----------------------------------------------------------------------------------------------


def _fail(owner: str, name: str, expected: str, value: object) -> InvalidInputError:
    return InvalidInputError(f"{owner}.{name}: expected {expected}, got {value!r}")


def _positive(owner: str, name: str, value: object, *, optional: bool = False) -> None:
    if value is None and optional:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise _fail(owner, name, "a finite number > 0" + (" or None" if optional else ""), value)


def _integer(owner: str, name: str, value: object, minimum: int, *, optional: bool = False) -> None:
    if value is None and optional:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise _fail(owner, name, f"an int >= {minimum}" + (" or None" if optional else ""), value)


def _choice(owner: str, name: str, value: object, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise _fail(owner, name, "one of " + ", ".join(repr(c) for c in choices), value)


def _boolean(owner: str, name: str, value: object, *, optional: bool = False) -> None:
    if value is None and optional:
        return
    if not isinstance(value, bool):
        raise _fail(owner, name, "a bool" + (" or None" if optional else ""), value)


def _instance(owner: str, name: str, value: object, kind: type) -> None:
    if not isinstance(value, kind):
        raise _fail(owner, name, f"a {kind.__name__}", value)


@dataclass(frozen=True)
class DownsampleConfig:
    """Voxel-grid downsampling, the scale every later radius is derived from.

    Attributes:
        voxel_size: edge of the voxel grid (clouds' unit; 0.05 m suits 3DMatch fragments: about
            5,000 points each, FPFH in well under a second).
    """

    voxel_size: float = 0.05

    def __post_init__(self) -> None:
        _positive("DownsampleConfig", "voxel_size", self.voxel_size)


@dataclass(frozen=True)
class KeypointConfig:
    """Where descriptors are computed.

    Attributes:
        method: `"voxel"`: every downsampled point (voxel-grid sampling); `"iss"`: Intrinsic
            Shape Signature keypoints (Zhong 2009, Open3D `compute_iss_keypoints`) of the
            downsampled cloud.
        max_count: at most this many keypoints per cloud; more are subsampled uniformly at
            random with `seed`. `None`: no cap.
        seed: seed of that subsample.
        iss_salient_factor: ISS salient radius, in voxel sizes.
        iss_non_max_factor: ISS non-maximum-suppression radius, in voxel sizes.
        iss_gamma_21: ISS eigenvalue ratio bound lambda2 / lambda1.
        iss_gamma_32: ISS eigenvalue ratio bound lambda3 / lambda2.
        iss_min_neighbors: ISS minimum neighbours within the salient radius.
    """

    method: Literal["voxel", "iss"] = "voxel"
    max_count: int | None = 5000
    seed: int = 0
    iss_salient_factor: float = 3.0
    iss_non_max_factor: float = 2.0
    iss_gamma_21: float = 0.975
    iss_gamma_32: float = 0.975
    iss_min_neighbors: int = 5

    def __post_init__(self) -> None:
        owner = "KeypointConfig"
        _choice(owner, "method", self.method, ("voxel", "iss"))
        _integer(owner, "max_count", self.max_count, 1, optional=True)
        _integer(owner, "seed", self.seed, 0)
        _positive(owner, "iss_salient_factor", self.iss_salient_factor)
        _positive(owner, "iss_non_max_factor", self.iss_non_max_factor)
        _positive(owner, "iss_gamma_21", self.iss_gamma_21)
        _positive(owner, "iss_gamma_32", self.iss_gamma_32)
        _integer(owner, "iss_min_neighbors", self.iss_min_neighbors, 1)


@dataclass(frozen=True)
class DescriptorConfig:
    """The local descriptor at each keypoint.

    Attributes:
        kind: a name registered with `register_descriptor`; built in: `"fpfh"` (Rusu 2009, Open3D
            `compute_fpfh_feature`, 33-d). MVDesc registers itself as `"mvdesc"` when available.
        normal_radius_factor: radius of the normal estimation, in voxel sizes.
        normal_max_nn: most neighbours in the normal estimation.
        feature_radius_factor: FPFH support radius, in voxel sizes.
        feature_max_nn: most neighbours in the FPFH histogram.
    """

    kind: str = "fpfh"
    normal_radius_factor: float = 2.0
    normal_max_nn: int = 30
    feature_radius_factor: float = 5.0
    feature_max_nn: int = 100

    def __post_init__(self) -> None:
        owner = "DescriptorConfig"
        if not isinstance(self.kind, str) or self.kind not in _DESCRIPTORS:
            raise _fail(owner, "kind", "one of " + ", ".join(repr(k) for k in sorted(_DESCRIPTORS)), self.kind)
        _positive(owner, "normal_radius_factor", self.normal_radius_factor)
        _integer(owner, "normal_max_nn", self.normal_max_nn, 3)
        _positive(owner, "feature_radius_factor", self.feature_radius_factor)
        _integer(owner, "feature_max_nn", self.feature_max_nn, 3)


@dataclass(frozen=True)
class MatchConfig:
    """Putative matches: nearest neighbours in descriptor space (`rmbp_rs.putative_matches`).

    Attributes:
        mutual: keep (i, j) only when i is also j's nearest source descriptor. `None`: derived,
            `True` unless `FilterConfig.method == "none"` (the no-filter baseline).
        ratio: Lowe's ratio test on Euclidean distances (keep when d1 < ratio * d2); `None`: off.
    """

    mutual: bool | None = None
    ratio: float | None = None

    def __post_init__(self) -> None:
        _boolean("MatchConfig", "mutual", self.mutual, optional=True)
        _positive("MatchConfig", "ratio", self.ratio, optional=True)
        if self.ratio is not None and self.ratio > 1.0:
            raise _fail("MatchConfig", "ratio", "a number in (0, 1] or None", self.ratio)


@dataclass(frozen=True)
class FilterConfig:
    """Which putative matches go on to the solver.

    Attributes:
        method: `"rmbp"`: robust matching by belief propagation (Zhou et al. 2018, section 4);
            `"mutual"`: keep every (mutual) putative match; `"none"`: keep every match of
            one-directional nearest neighbours (with `MatchConfig.mutual=None`), the plain baseline.
        rmbp: configuration of RMBP.
        prior: RMBP's unary term per match. `"uniform"`: 0.5 for all (as in the paper's
            experiments, so the graph alone decides); `"descriptor"`: from the rank of the
            match's descriptor distance, see `descriptor_prior`.
        sampling_weights: give RANSAC the RMBP beliefs of the kept matches as sampling weights.
        rigid_distance_factor: RMBP's rigidity test with an absolute tolerance of this many voxel
            sizes (`RMBPConfig.rigid_distance`, in the clouds' unit), unless `rmbp` sets one
            itself. `None` (default): `rmbp`'s own test (relative `rigid_tolerance` 0.2). As a
            filter the absolute test is better: at 1.5 voxels (the solver's inlier distance), on
            the stress generator (3DMatch demo pair, 150 true matches with 2 cm of noise per axis,
            ratios 1/4-1/256, 3 seeds; `benches/tune_rigidity.py`) inlier recall rose from
            0.82/0.91/0.87/0.75/0.62 (relative 0.2) to 0.96/0.98/0.95/0.92/0.84 at IP >= 0.97
            (1 and 2 voxels: 0.94-0.82 and 0.98-0.81). But the pipeline registered fewer pairs with it: 77 against 79 of the 90
            generated-room pairs it was tuned on, and on the decoy scene of
            `tests/test_pipeline.py` it kept 7 decoy matches (2 with the relative test), so the
            solve never proposed the true pose (benches/RESULTS.md).
        consensus_factor: RMBP's consensus step (`RMBPConfig.consensus_distance`) at this many
            voxel sizes, unless `rmbp` sets one itself: the kept set becomes the matches within it
            of the rigid pose best supported by samples drawn from RMBP's kept matches. `None`:
            RMBP's threshold decides (default). At 1.5 voxels the filter's inlier recall on the
            same stress generator rose to 1.00 at every ratio 1/4-1/512 (IP >= 0.95 down to
            1/256, 0.90 at 1/512), but the pipeline does not need it: on the 90 generated-room
            pairs the verdict was tuned on, recall went from 78 to 79 of 90 and verdict precision
            fell from 77/81 to 77/84, since a consensus-only kept set leaves RANSAC one basin to
            propose and the margin test nothing to compare.
    """

    method: Literal["rmbp", "mutual", "none"] = "rmbp"
    rmbp: RMBPConfig = RMBPConfig()
    prior: Literal["uniform", "descriptor"] = "uniform"
    sampling_weights: bool = False
    rigid_distance_factor: float | None = None
    consensus_factor: float | None = None

    def __post_init__(self) -> None:
        _choice("FilterConfig", "method", self.method, ("rmbp", "mutual", "none"))
        _instance("FilterConfig", "rmbp", self.rmbp, RMBPConfig)
        _choice("FilterConfig", "prior", self.prior, ("uniform", "descriptor"))
        _boolean("FilterConfig", "sampling_weights", self.sampling_weights)
        _positive("FilterConfig", "rigid_distance_factor", self.rigid_distance_factor, optional=True)
        _positive("FilterConfig", "consensus_factor", self.consensus_factor, optional=True)


# The margin test's threshold when it is turned on (`SolveConfig.min_margin`, see there).
STRICT_MIN_MARGIN = 0.3


@dataclass(frozen=True)
class SolveConfig:
    """The rigid transform from the kept matches.

    Attributes:
        method: `"ransac"`: the engine's 3-point RANSAC with least-squares refit; `"fgr"`: Fast
            Global Registration (Zhou, Park, Koltun 2016) on the kept matches, Open3D's
            `registration_fgr_based_on_correspondence`.
        max_correspondence_distance: a match is an inlier when its residual is below this.
            `None`: 1.5 x voxel size.
        ransac: configuration of RANSAC. The default asks for 1,000,000 hypotheses at most (the
            confidence rule stops far earlier when the kept matches are good) and the 32 best
            distinct ones, for `verify`.
        fgr_iterations: FGR's iteration count.
        min_inliers: fewer surviving inliers than this and the result says it failed
            (`converged=False`): the 3DMatch protocol counts a registration as positive when more
            than 20 matches survive RANSAC.
        consensus: which correspondences RANSAC samples from and counts as support.
            `"nearest"` (default): every source keypoint's nearest target descriptor (the
            one-directional set Open3D's feature RANSAC uses); samples are drawn with weight 1
            from the matches the filter kept and `unkept_weight` from the others, support is
            counted over all of them. `"putative"`: samples from the kept matches only, support
            over the putative (mutual) matches the filter saw. `"kept"`: RANSAC sees the kept
            matches alone. FGR always uses the kept matches. Why not `"kept"`: on real 7-Scenes
            pairs with 2-6% true matches RMBP keeps few true ones, and a filter that rejects
            true matches must not make a correct pose look unsupported (benches/RESULTS.md).
        unkept_weight: sampling weight of the correspondences the filter did not keep, with
            `consensus="nearest"` (kept ones weigh 1); 0 samples from kept matches only.
        verify: how the final transform is chosen among RANSAC's best distinct hypotheses
            (`ransac.num_hypotheses`). `"fitness"` (default): the highest fitness of the source
            keypoints against the target keypoints (fraction with a target keypoint within
            `max_correspondence_distance`; ties: lower `inlier_rmse`), the criterion by which
            Open3D's feature RANSAC scores every hypothesis; it measures overlap, which wrong
            poses rarely fake, where support among 2-6% true matches often favours a wrong pose.
            `"support"`: the hypothesis with most support (plain RANSAC).
        uniform_stream: with `consensus="nearest"`, also run RANSAC with samples drawn uniformly
            from every candidate (as Open3D's feature RANSAC does) and let its hypotheses compete
            with the weighted stream's (same budget and rules, `verify` picks among all). Without
            it, when the filter keeps mostly wrong matches, the weighted stream settles on their
            basin: on the decoy scene of `tests/test_pipeline.py` (60 decoy matches, 40 true) the
            filter kept 7 decoys and the true pose was never proposed (with the absolute rigidity
            test, `FilterConfig.rigid_distance_factor=1.5`). Off by default: on the 90
            generated-room pairs it cost 6 registrations (72 against 78 of 90), because keypoint
            fitness then prefers wrong poses the uniform samples propose (floors, repeated boxes).
        basin_factor: with `verify="fitness"`, two hypotheses lie in different basins when they
            move the source keypoints apart by more than this many voxel sizes (RMS; 6 x 5 cm =
            0.3 m, the translation bound of the field's RE/TE success test). The best hypothesis of
            another basin is the runner-up (`RegistrationResult.T_runner_up`).
        min_margin: the verdict's margin test: the result is `converged` only when the chosen
            pose's keypoint fitness exceeds the runner-up's by at least this fraction of it,
            `(f_best - f_runner_up) / f_best >= min_margin`; otherwise `converged=False` with the
            margin and the runner-up in the reason. `None` (default): no margin test; the margin
            is still reported. `STRICT_MIN_MARGIN` (0.3), with `rival_support_ratio`, was chosen on
            90 pairs of six generated rooms (`rmbp_rs.synthetic`, 300 frames each, none of the
            harness's data), from the margins and rival supports measured there: verdict
            precision 79/90 -> 79/85, no right pose given up (benches/RESULTS.md).
            It is not the default because on the harness's pairs it also turned one
            right pose of 18 above 30% overlap into a failure (a rival with 0.94 x the support and
            a margin of 0.08): the gain in verdict precision there is in `benches/REPORT.md`
            (method `ours-strict`).
        rival_support_ratio: a hypothesis of another basin competes (is a runner-up) only when
            RANSAC found at least this fraction of the chosen pose's support for it: a rival that
            fits the keypoints about as well and is about as well supported makes the evidence
            ambiguous; one with clearly less support does not.
    """

    method: Literal["ransac", "fgr"] = "ransac"
    max_correspondence_distance: float | None = None
    ransac: RansacConfig = RansacConfig(max_iterations=1_000_000, num_hypotheses=32)
    fgr_iterations: int = 64
    min_inliers: int = 20
    consensus: Literal["nearest", "putative", "kept"] = "nearest"
    unkept_weight: float = 0.02
    verify: Literal["fitness", "support"] = "fitness"
    uniform_stream: bool = False
    basin_factor: float = 6.0
    min_margin: float | None = None
    rival_support_ratio: float = 0.85

    def __post_init__(self) -> None:
        _choice("SolveConfig", "method", self.method, ("ransac", "fgr"))
        _positive("SolveConfig", "max_correspondence_distance", self.max_correspondence_distance, optional=True)
        _instance("SolveConfig", "ransac", self.ransac, RansacConfig)
        _integer("SolveConfig", "fgr_iterations", self.fgr_iterations, 1)
        _integer("SolveConfig", "min_inliers", self.min_inliers, 3)
        _choice("SolveConfig", "consensus", self.consensus, ("nearest", "putative", "kept"))
        if isinstance(self.unkept_weight, bool) or not isinstance(self.unkept_weight, (int, float)) or not (
            0.0 <= float(self.unkept_weight) <= 1.0
        ):
            raise _fail("SolveConfig", "unkept_weight", "a number in [0, 1]", self.unkept_weight)
        _choice("SolveConfig", "verify", self.verify, ("fitness", "support"))
        _boolean("SolveConfig", "uniform_stream", self.uniform_stream)
        _positive("SolveConfig", "basin_factor", self.basin_factor)
        _positive("SolveConfig", "rival_support_ratio", self.rival_support_ratio)
        if self.min_margin is not None and (
            isinstance(self.min_margin, bool) or not isinstance(self.min_margin, (int, float)) or not 0.0 <= float(self.min_margin) < 1.0
        ):
            raise _fail("SolveConfig", "min_margin", "a number in [0, 1) or None", self.min_margin)


@dataclass(frozen=True)
class RefineConfig:
    """Optional point-to-plane ICP on the downsampled clouds (Open3D `registration_icp`).

    Attributes:
        icp: run it. Off by default: the global estimate is the product; ICP is a finishing step.
        max_correspondence_distance: ICP's pairing distance. `None`: 1.0 x voxel size.
        max_iterations: most ICP iterations.
    """

    icp: bool = False
    max_correspondence_distance: float | None = None
    max_iterations: int = 30

    def __post_init__(self) -> None:
        _boolean("RefineConfig", "icp", self.icp)
        _positive("RefineConfig", "max_correspondence_distance", self.max_correspondence_distance, optional=True)
        _integer("RefineConfig", "max_iterations", self.max_iterations, 1)


@dataclass(frozen=True)
class RegistrationConfig:
    """Every stage's configuration, in pipeline order."""

    downsample: DownsampleConfig = DownsampleConfig()
    keypoints: KeypointConfig = KeypointConfig()
    descriptors: DescriptorConfig = DescriptorConfig()
    match: MatchConfig = MatchConfig()
    filter: FilterConfig = FilterConfig()
    solve: SolveConfig = SolveConfig()
    refine: RefineConfig = RefineConfig()

    def __post_init__(self) -> None:
        owner = "RegistrationConfig"
        _instance(owner, "downsample", self.downsample, DownsampleConfig)
        _instance(owner, "keypoints", self.keypoints, KeypointConfig)
        _instance(owner, "descriptors", self.descriptors, DescriptorConfig)
        _instance(owner, "match", self.match, MatchConfig)
        _instance(owner, "filter", self.filter, FilterConfig)
        _instance(owner, "solve", self.solve, SolveConfig)
        _instance(owner, "refine", self.refine, RefineConfig)

    @property
    def mutual(self) -> bool:
        """The mutual flag matching uses (`MatchConfig.mutual`, or derived from the filter)."""
        if self.match.mutual is not None:
            return self.match.mutual
        return self.filter.method != "none"

    @property
    def solve_distance(self) -> float:
        """The solver's inlier distance (given, or 1.5 x voxel size)."""
        given = self.solve.max_correspondence_distance
        return float(given) if given is not None else 1.5 * self.downsample.voxel_size

    @property
    def refine_distance(self) -> float:
        """ICP's pairing distance (given, or 1.0 x voxel size)."""
        given = self.refine.max_correspondence_distance
        return float(given) if given is not None else 1.0 * self.downsample.voxel_size


# ----------------------------------------------------------------------------------------------
# Results.
# ----------------------------------------------------------------------------------------------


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
        parameters: the derived values the run used (voxel size, distances, radii, counts).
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


# ----------------------------------------------------------------------------------------------
# Descriptors: a small protocol so FPFH, MVDesc and user code plug in the same way.
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DescriptorContext:
    """What a descriptor extractor may need beyond the points.

    Attributes:
        cloud: the downsampled `open3d.geometry.PointCloud` (normals estimated when FPFH ran).
        keypoint_indices: (K,) int64 rows of `cloud_points` that are the keypoints, or `None`
            when the keypoints are arbitrary points (user-supplied).
        voxel_size: the pipeline's scale.
        config: the descriptor configuration.
        side: `"source"` or `"target"`.
        original: the object the caller passed (a path, array, PointCloud or Fragment); MVDesc
            reads the RGB-D views and poses of a Fragment from it.
    """

    cloud: Any
    keypoint_indices: NDArray[np.int64] | None
    voxel_size: float
    config: DescriptorConfig
    side: str
    original: Any = None


@runtime_checkable
class DescriptorExtractor(Protocol):
    """Computes one descriptor per keypoint: `(K, D)` float32, row i describes keypoint i."""

    def __call__(
        self,
        cloud_points: NDArray[np.float64],
        keypoints: NDArray[np.float64],
        context: DescriptorContext,
    ) -> NDArray[np.float32]: ...


class FPFHExtractor:
    """Fast Point Feature Histograms (Rusu et al. 2009) through Open3D, 33-d.

    Normals are estimated on the downsampled cloud (radius `normal_radius_factor` x voxel) and the
    histogram uses `feature_radius_factor` x voxel. Keypoints that are not cloud points are added
    to the cloud for the computation so that each gets its own histogram.
    """

    def __call__(
        self,
        cloud_points: NDArray[np.float64],
        keypoints: NDArray[np.float64],
        context: DescriptorContext,
    ) -> NDArray[np.float32]:
        import open3d as o3d

        config = context.config
        voxel = context.voxel_size
        if context.keypoint_indices is not None:
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud_points))
            rows = context.keypoint_indices
        else:
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.vstack([cloud_points, keypoints])))
            rows = np.arange(len(cloud_points), len(cloud_points) + len(keypoints))
        cloud.estimate_normals(
            o3d.geometry.KDTreeSearchParamHybrid(radius=config.normal_radius_factor * voxel, max_nn=config.normal_max_nn)
        )
        feature = o3d.pipelines.registration.compute_fpfh_feature(
            cloud,
            o3d.geometry.KDTreeSearchParamHybrid(radius=config.feature_radius_factor * voxel, max_nn=config.feature_max_nn),
            # Every row, then a selection: Open3D 0.20's histograms for an index subset differ from
            # the same rows of the full computation.
            list(range(len(cloud.points))),
        )
        data = np.asarray(feature.data).T
        return np.ascontiguousarray(data[rows], dtype=np.float32)


def register_descriptor(kind: str, factory: Callable[[DescriptorConfig], DescriptorExtractor]) -> None:
    """Makes `DescriptorConfig(kind=kind)` valid; `factory(config)` builds the extractor."""
    if not isinstance(kind, str) or not kind:
        raise InvalidInputError(f"kind: expected a non-empty str, got {kind!r}")
    if not callable(factory):
        raise InvalidInputError(f"factory: expected a callable, got {factory!r}")
    _DESCRIPTORS[kind] = factory


def descriptor_extractor(config: DescriptorConfig) -> DescriptorExtractor:
    """The extractor registered for `config.kind`."""
    return _DESCRIPTORS[config.kind](config)


# ----------------------------------------------------------------------------------------------
# The steps.
# ----------------------------------------------------------------------------------------------


def load_cloud(cloud: CloudLike, *, name: str = "cloud") -> Any:
    """`cloud` as an `open3d.geometry.PointCloud` with at least one finite point.

    Accepts a path (`.ply`, `.pcd`, `.xyz`, `.pts`, read by `open3d.io.read_point_cloud`), an
    (N, 3) float array, a PointCloud (used as is, never modified), or any object with a `.points`
    (N, 3) attribute. Errors name `name` and the path or shape.
    """
    import open3d as o3d

    if isinstance(cloud, (str, os.PathLike)):
        path = Path(cloud)
        if path.is_dir():
            raise InvalidInputError(
                f"{name}: {str(path)!r} is a directory; build a fragment from it first "
                "(rmbp_rs.fragments.build_fragment) or pass a point-cloud file"
            )
        if not path.is_file():
            raise InvalidInputError(f"{name}: no such file {str(path)!r}")
        if path.suffix.lower() not in POINT_CLOUD_SUFFIXES:
            raise InvalidInputError(
                f"{name}: {str(path)!r} is not a point-cloud file (expected one of {', '.join(POINT_CLOUD_SUFFIXES)})"
            )
        loaded = o3d.io.read_point_cloud(path)
        if len(loaded.points) == 0:
            raise InvalidInputError(f"{name}: {str(path)!r} holds no points (empty or unreadable)")
        as_float_matrix(name, np.asarray(loaded.points), dtype=np.float64, columns=3)
        return loaded
    if isinstance(cloud, o3d.geometry.PointCloud):
        points = np.asarray(cloud.points)
        if points.shape[0] == 0:
            raise InvalidInputError(f"{name}: the PointCloud holds no points")
        as_float_matrix(name, points, dtype=np.float64, columns=3)
        return cloud
    if hasattr(cloud, "points") and not isinstance(cloud, np.ndarray):
        points = as_float_matrix(f"{name}.points", np.asarray(cloud.points), dtype=np.float64, columns=3)
    else:
        points = as_float_matrix(name, cloud, dtype=np.float64, columns=3)
    # Vector3dVector needs a writeable buffer; read-only inputs (e.g. a Fragment's) are copied.
    if not points.flags.writeable:
        points = points.copy()
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


def downsample(cloud: Any, config: DownsampleConfig = DownsampleConfig()) -> Any:
    """Voxel-grid downsampling: one point (the centroid) per occupied voxel; a new PointCloud."""
    return cloud.voxel_down_sample(config.voxel_size)


def detect_keypoints(cloud: Any, config: KeypointConfig = KeypointConfig(), *, voxel_size: float) -> NDArray[np.int64]:
    """Keypoint rows of the downsampled `cloud`, ascending, at most `config.max_count`."""
    import open3d as o3d

    points = np.asarray(cloud.points)
    if config.method == "voxel":
        indices = np.arange(len(points), dtype=np.int64)
    else:
        detected = o3d.geometry.keypoint.compute_iss_keypoints(
            cloud,
            salient_radius=config.iss_salient_factor * voxel_size,
            non_max_radius=config.iss_non_max_factor * voxel_size,
            gamma_21=config.iss_gamma_21,
            gamma_32=config.iss_gamma_32,
            min_neighbors=config.iss_min_neighbors,
        )
        # ISS returns copies of cloud points; their rows are found back exactly by a 1-NN search.
        tree = o3d.geometry.KDTreeFlann(cloud)
        found = [tree.search_knn_vector_3d(p, 1)[1][0] for p in np.asarray(detected.points)]
        indices = np.unique(np.asarray(found, dtype=np.int64))
    if config.max_count is not None and len(indices) > config.max_count:
        rng = np.random.default_rng(config.seed)
        indices = np.sort(rng.choice(indices, size=config.max_count, replace=False))
    return indices


def compute_descriptors(
    cloud: Any,
    keypoints: NDArray[np.int64] | NDArray[np.float64],
    config: DescriptorConfig = DescriptorConfig(),
    *,
    voxel_size: float,
    extractor: DescriptorExtractor | None = None,
    side: str = "source",
    original: Any = None,
) -> NDArray[np.float32]:
    """(K, D) float32 descriptors of the downsampled `cloud` at `keypoints`.

    `keypoints` is either (K,) integer rows of `cloud` (from `detect_keypoints`) or (K, 3) points.
    `extractor` overrides the one registered for `config.kind`.
    """
    points = np.asarray(cloud.points)
    keys = np.asarray(keypoints)
    if keys.ndim == 1 and keys.dtype.kind in "iu":
        indices: NDArray[np.int64] | None = keys.astype(np.int64)
        keypoint_points = points[keys]
    else:
        indices = None
        keypoint_points = as_float_matrix(f"keypoints_{side}", keys, dtype=np.float64, columns=3)
    context = DescriptorContext(
        cloud=cloud, keypoint_indices=indices, voxel_size=voxel_size, config=config, side=side, original=original
    )
    run = extractor if extractor is not None else descriptor_extractor(config)
    descriptors = np.asarray(run(points, keypoint_points, context))
    if descriptors.ndim != 2 or descriptors.shape[0] != len(keypoint_points):
        raise InvalidInputError(
            f"descriptors_{side}: the extractor returned shape {descriptors.shape}, expected ({len(keypoint_points)}, D)"
        )
    return np.ascontiguousarray(descriptors, dtype=np.float32)


def match(
    desc_source: ArrayLike, desc_target: ArrayLike, config: MatchConfig = MatchConfig(), *, mutual: bool | None = None
) -> PutativeMatches:
    """Putative matches by nearest descriptor; `mutual` overrides `config.mutual` (default True)."""
    flag = mutual if mutual is not None else (config.mutual if config.mutual is not None else True)
    return putative_matches(desc_source, desc_target, mutual=flag, ratio=config.ratio)


def descriptor_prior(distances: ArrayLike, *, low: float = 0.3, high: float = 0.7) -> NDArray[np.float64]:
    """A unary inlier likelihood per match from its descriptor distance: linear in the distance's
    rank, `high` for the closest match and `low` for the farthest.

    Ranks, not raw distances, so the prior means the same for any descriptor's scale (FPFH
    histograms vs unit-norm MVDesc); a mild range so it nudges the graph's verdict, not replaces it.
    """
    d = np.asarray(distances, dtype=np.float64).reshape(-1)
    if len(d) < 2:
        return np.full(len(d), 0.5 * (low + high))
    ranks = np.empty(len(d), dtype=np.float64)
    ranks[np.argsort(d, kind="stable")] = np.arange(len(d))
    return high - (high - low) * ranks / (len(d) - 1)


def filter_matches(
    keypoints_source: NDArray[np.float64],
    keypoints_target: NDArray[np.float64],
    matches: PutativeMatches,
    config: FilterConfig = FilterConfig(),
    *,
    voxel_size: float | None = None,
) -> FilterResult:
    """Decides which putative matches go to the solver (see `FilterConfig.method`); `voxel_size`
    scales `FilterConfig.rigid_distance_factor` (no absolute test without it)."""
    count = len(matches)
    if config.prior == "descriptor":
        prior = descriptor_prior(matches.distances)
    else:
        prior = np.full(count, 0.5)
    if config.method != "rmbp":
        return FilterResult(kept=np.ones(count, dtype=bool), prior=prior, belief=None)
    points_source = keypoints_source[matches.pairs[:, 0]]
    points_target = keypoints_target[matches.pairs[:, 1]]
    rmbp_config = config.rmbp
    if voxel_size is not None and rmbp_config.algorithm == "rmbp_rs":
        if config.rigid_distance_factor is not None and rmbp_config.rigid_distance is None:
            rmbp_config = replace(rmbp_config, rigid_distance=config.rigid_distance_factor * voxel_size)
        if config.consensus_factor is not None and rmbp_config.consensus_distance is None and count >= 3:
            rmbp_config = replace(rmbp_config, consensus_distance=config.consensus_factor * voxel_size)
    outcome = rmbp(points_source, points_target, None if config.prior == "uniform" else prior, config=rmbp_config)
    return FilterResult(kept=outcome.inliers, prior=prior, belief=outcome.belief, iterations=outcome.iterations)


def solve(
    points_source: NDArray[np.float64],
    points_target: NDArray[np.float64],
    config: SolveConfig = SolveConfig(),
    *,
    max_correspondence_distance: float,
    sampling_weights: NDArray[np.float64] | None = None,
) -> SolveResult:
    """`T_target_source` from correspondences (row i of each (K, 3) array is one match)."""
    import open3d as o3d

    if config.method == "ransac":
        found = ransac(
            points_source,
            points_target,
            max_correspondence_distance=max_correspondence_distance,
            sampling_weights=sampling_weights,
            config=config.ransac,
        )
        return SolveResult(
            T_target_source=np.asarray(found.T_target_source, dtype=np.float64),
            inliers=np.asarray(found.inliers, dtype=bool),
            iterations=found.iterations,
            max_correspondence_distance=max_correspondence_distance,
            hypotheses=np.asarray(found.hypotheses, dtype=np.float64),
            hypothesis_support=np.asarray(found.hypothesis_inliers, dtype=np.int64),
        )
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points_source, dtype=np.float64)))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points_target, dtype=np.float64)))
    rows = np.arange(len(points_source), dtype=np.int32)
    correspondences = o3d.utility.Vector2iVector(np.stack([rows, rows], axis=1))
    option = o3d.pipelines.registration.FastGlobalRegistrationOption(
        maximum_correspondence_distance=max_correspondence_distance,
        iteration_number=config.fgr_iterations,
    )
    outcome = o3d.pipelines.registration.registration_fgr_based_on_correspondence(source, target, correspondences, option)
    T = np.asarray(outcome.transformation, dtype=np.float64).copy()
    residual = np.linalg.norm(points_source @ T[:3, :3].T + T[:3, 3] - points_target, axis=1)
    return SolveResult(
        T_target_source=T,
        inliers=residual < max_correspondence_distance,
        iterations=config.fgr_iterations,
        max_correspondence_distance=max_correspondence_distance,
    )


def keypoint_fitness(
    keypoints_source: NDArray[np.float64],
    keypoints_target: NDArray[np.float64],
    hypotheses: NDArray[np.float64],
    *,
    max_correspondence_distance: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(fitness, inlier_rmse) of each (4, 4) hypothesis: the fraction of source keypoints with a
    target keypoint within `max_correspondence_distance` once moved, and their RMS distance
    (Open3D's `evaluate_registration` on the keypoint clouds, the score Open3D's feature RANSAC
    gives every hypothesis). One nearest-neighbour index over the target serves all hypotheses."""
    import open3d.core as o3c

    source = as_float_matrix("keypoints_source", keypoints_source, dtype=np.float64, columns=3)
    target = as_float_matrix("keypoints_target", keypoints_target, dtype=np.float64, columns=3)
    poses = np.asarray(hypotheses)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or not np.issubdtype(poses.dtype, np.floating) or not np.isfinite(poses).all():
        raise InvalidInputError(f"hypotheses: expected a finite float (H, 4, 4) array, got shape {poses.shape} of {poses.dtype}")
    limit = positive_number("max_correspondence_distance", max_correspondence_distance) ** 2
    index = o3c.nns.NearestNeighborSearch(o3c.Tensor(target))
    index.knn_index()
    fitness = np.zeros(len(poses))
    rmse = np.zeros(len(poses))
    for h, T in enumerate(poses.astype(np.float64)):
        moved = np.ascontiguousarray(source @ T[:3, :3].T + T[:3, 3])
        _, squared = index.knn_search(o3c.Tensor(moved), 1)
        d2 = squared.numpy().reshape(-1)
        close = d2 < limit
        fitness[h] = np.count_nonzero(close) / len(source)
        rmse[h] = float(np.sqrt(d2[close].mean())) if close.any() else 0.0
    return fitness, rmse


def _rows_in(pool: NDArray[np.int64], pairs: NDArray[np.int64], num_source: int) -> NDArray[np.int64]:
    """Row of each of `pairs` in `pool` (both (., 2) [source, target]; `pool` holds at most one
    row per source keypoint), or -1 where `pool` lacks it."""
    row_of = np.full(num_source, -1, dtype=np.int64)
    row_of[pool[:, 0]] = np.arange(len(pool))
    rows = row_of[pairs[:, 0]]
    found = rows >= 0
    rows[found & (pool[np.maximum(rows, 0), 1] != pairs[:, 1])] = -1
    return rows


def _runner_up(
    T_chosen: NDArray[np.float64],
    first: SolveResult,
    keypoints_source: NDArray[np.float64],
    keypoints_target: NDArray[np.float64],
    *,
    distance: float,
    basin_distance: float,
    min_support: int,
    chosen_support: int,
    rival_support_ratio: float,
    parameters: dict[str, Any],
) -> tuple[float, NDArray[np.float64] | None]:
    """(margin, runner-up pose): the best-fitting of RANSAC's hypotheses that lies in another
    basin and has at least `min_support` supporting matches and `rival_support_ratio` x the
    chosen pose's support; margin 1 when there is none.

    Only RANSAC's own hypotheses compete. A second RANSAC on the matches that disagree with the
    chosen pose was tried: on the generated rooms it was tuned on it found rivals for nearly every
    pair (floors and repeated boxes), and no threshold then separated right poses from wrong ones
    (at min_margin 0.3 recall fell from 78 to 58 of 90; benches/RESULTS.md)."""
    supported = first.hypothesis_support >= max(min_support, rival_support_ratio * chosen_support)
    rivals_all = first.hypotheses[supported]
    rival_support = first.hypothesis_support[supported]
    pool = np.concatenate([np.asarray(T_chosen, dtype=np.float64)[None], rivals_all])
    rivals = np.flatnonzero(_other_basins(pool, 0, keypoints_source, basin_distance))
    fitness, _ = keypoint_fitness(keypoints_source, keypoints_target, pool[np.concatenate([[0], rivals])], max_correspondence_distance=distance)
    best = float(fitness[0])
    parameters["chosen_keypoint_fitness"] = best
    parameters["num_runner_up_candidates"] = int(len(rivals))
    if not len(rivals):
        parameters["runner_up_keypoint_fitness"] = 0.0
        return 1.0, None
    top = int(np.argmax(fitness[1:]))
    runner_up_fitness = float(fitness[1 + top])
    parameters["runner_up_keypoint_fitness"] = runner_up_fitness
    parameters["runner_up_support"] = int(rival_support[rivals[top] - 1])
    margin = (best - runner_up_fitness) / best if best > 0 else 0.0
    return margin, pool[rivals[top]].copy()


def _other_basins(
    hypotheses: NDArray[np.float64], chosen: int, keypoints_source: NDArray[np.float64], distance: float
) -> NDArray[np.bool_]:
    """(H,) whether each hypothesis moves the source keypoints (RMS) more than `distance` away
    from where hypothesis `chosen` puts them: a different basin, a different answer."""
    # RMS displacement of the points under T_a vs T_b equals that of (T_a - T_b) applied to them:
    # computed from the keypoints' mean and scatter, one 4x4 difference per hypothesis.
    centred = keypoints_source - keypoints_source.mean(axis=0)
    scatter = centred.T @ centred / max(1, len(centred))
    mean = keypoints_source.mean(axis=0)
    delta = hypotheses - hypotheses[chosen]
    A, b = delta[:, :3, :3], delta[:, :3, 3] + np.einsum("hij,j->hi", delta[:, :3, :3], mean)
    squared = np.einsum("hij,jk,hik->h", A, scatter, A) + np.einsum("hi,hi->h", b, b)
    return np.sqrt(np.maximum(squared, 0.0)) > distance


def _normals(cloud: Any, radius: float) -> Any:
    import open3d as o3d

    if not cloud.has_normals():
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
    return cloud


def refine(
    cloud_source: Any,
    cloud_target: Any,
    T_target_source: NDArray[np.float64],
    config: RefineConfig = RefineConfig(),
    *,
    max_correspondence_distance: float,
    normal_radius: float,
) -> RefineResult:
    """Point-to-plane ICP from `T_target_source` (target normals estimated when missing)."""
    import open3d as o3d

    registration = o3d.pipelines.registration
    target = _normals(o3d.geometry.PointCloud(cloud_target), normal_radius)
    outcome = registration.registration_icp(
        cloud_source,
        target,
        max_correspondence_distance,
        np.asarray(T_target_source, dtype=np.float64),
        registration.TransformationEstimationPointToPlane(),
        registration.ICPConvergenceCriteria(max_iteration=config.max_iterations),
    )
    return RefineResult(
        T_target_source=np.asarray(outcome.transformation, dtype=np.float64).copy(),
        fitness=float(outcome.fitness),
        inlier_rmse=float(outcome.inlier_rmse),
    )


def _evaluate(cloud_source: Any, cloud_target: Any, T: NDArray[np.float64], distance: float) -> tuple[float, float]:
    import open3d as o3d

    outcome = o3d.pipelines.registration.evaluate_registration(cloud_source, cloud_target, distance, T)
    return float(outcome.fitness), float(outcome.inlier_rmse)


@contextmanager
def _timed(timings: dict[str, float], stage: str) -> Iterator[None]:
    start = time.perf_counter()
    try:
        yield
    finally:
        timings[stage] = timings.get(stage, 0.0) + time.perf_counter() - start


def _pair(name: str, value: Any) -> tuple[Any, Any]:
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        raise InvalidInputError(f"{name}: expected a pair (source, target), got {type(value).__name__}")
    return value[0], value[1]


def register(
    source: CloudLike,
    target: CloudLike,
    *,
    config: RegistrationConfig = RegistrationConfig(),
    keypoints: tuple[ArrayLike, ArrayLike] | None = None,
    descriptors: tuple[ArrayLike, ArrayLike] | None = None,
    extractor: DescriptorExtractor | None = None,
) -> RegistrationResult:
    """Registers `source` into `target`'s frame: returns `T_target_source` and the evidence.

    `source`, `target`: see `load_cloud`. `keypoints=(kp_source, kp_target)` ((K, 3) points in
    each cloud's frame) replaces keypoint detection; with `descriptors=(desc_source,
    desc_target)` ((K, D) rows matching those keypoints) the descriptor stage is skipped too, so
    any external descriptor plugs in. `extractor` replaces the one registered for
    `config.descriptors.kind`.

    Weak evidence is a result, not an exception: fewer than `config.solve.min_inliers` inliers
    gives `converged=False` with a `reason`. Bad input raises `InvalidInputError`.
    """
    if not isinstance(config, RegistrationConfig):
        raise InvalidInputError(f"config: expected a RegistrationConfig, got {type(config).__name__}")
    if descriptors is not None and keypoints is None:
        raise InvalidInputError("keypoints: required with descriptors (row i of each descriptor array describes keypoint i)")
    voxel = config.downsample.voxel_size
    timings: dict[str, float] = {}
    start = time.perf_counter()

    with _timed(timings, "load"):
        cloud_source = load_cloud(source, name="source")
        cloud_target = load_cloud(target, name="target")

    # 1. Downsample: the voxel grid fixes the scale of every radius below.
    with _timed(timings, "downsample"):
        down_source = downsample(cloud_source, config.downsample)
        down_target = downsample(cloud_target, config.downsample)

    # 2. Keypoints: rows of the downsampled clouds, or the caller's points.
    with _timed(timings, "keypoints"):
        if keypoints is None:
            rows_source: Any = detect_keypoints(down_source, config.keypoints, voxel_size=voxel)
            rows_target: Any = detect_keypoints(down_target, config.keypoints, voxel_size=voxel)
            keypoints_source = np.asarray(down_source.points)[rows_source]
            keypoints_target = np.asarray(down_target.points)[rows_target]
        else:
            given_source, given_target = _pair("keypoints", keypoints)
            keypoints_source = as_float_matrix("keypoints_source", given_source, dtype=np.float64, columns=3)
            keypoints_target = as_float_matrix("keypoints_target", given_target, dtype=np.float64, columns=3)
            rows_source, rows_target = keypoints_source, keypoints_target

    # 3. Descriptors, one row per keypoint.
    with _timed(timings, "descriptors"):
        if descriptors is None:
            desc_source = compute_descriptors(
                down_source, rows_source, config.descriptors, voxel_size=voxel, extractor=extractor, side="source", original=source
            )
            desc_target = compute_descriptors(
                down_target, rows_target, config.descriptors, voxel_size=voxel, extractor=extractor, side="target", original=target
            )
        else:
            given_desc_source, given_desc_target = _pair("descriptors", descriptors)
            desc_source = as_float_matrix("desc_source", given_desc_source, dtype=np.float32)
            desc_target = as_float_matrix("desc_target", given_desc_target, dtype=np.float32)
            for side, desc, keys in (("source", desc_source, keypoints_source), ("target", desc_target, keypoints_target)):
                if len(desc) != len(keys):
                    raise InvalidInputError(
                        f"desc_{side}: expected {len(keys)} rows like keypoints_{side}, got shape {desc.shape}"
                    )

    # 4. Putative matches: nearest neighbours in descriptor space (and, for the solver's
    # consensus, every source keypoint's nearest target, see SolveConfig.consensus).
    solve_config = config.solve
    on_nearest = solve_config.method == "ransac" and solve_config.consensus == "nearest"
    with _timed(timings, "match"):
        matches = match(desc_source, desc_target, config.match, mutual=config.mutual)
        nearest = match(desc_source, desc_target, config.match, mutual=False) if on_nearest and config.mutual else matches

    parameters: dict[str, Any] = {
        "voxel_size": voxel,
        "normal_radius": config.descriptors.normal_radius_factor * voxel,
        "feature_radius": config.descriptors.feature_radius_factor * voxel,
        "mutual": config.mutual,
        "solve_max_correspondence_distance": config.solve_distance,
        "num_points_source": len(cloud_source.points),
        "num_points_target": len(cloud_target.points),
        "num_downsampled_source": len(down_source.points),
        "num_downsampled_target": len(down_target.points),
    }
    evidence = dict(
        keypoints_source=keypoints_source,
        keypoints_target=keypoints_target,
        putative_matches=matches.pairs,
        descriptor_distances=matches.distances,
        parameters=parameters,
        config=config,
    )
    min_inliers = config.solve.min_inliers
    if len(matches) < min_inliers:
        # Too few matches for any verdict to reach min_inliers; RMBP's graph would be degenerate.
        timings["total"] = time.perf_counter() - start
        return _failed(
            f"only {len(matches)} putative matches, fewer than min_inliers = {min_inliers}",
            prior=np.full(len(matches), 0.5),
            belief=None,
            kept=np.zeros(len(matches), dtype=bool),
            timings=timings,
            **evidence,
        )

    # 5. Filter: RMBP's beliefs (or a baseline's keep-all) decide what the solver sees.
    with _timed(timings, "filter"):
        filtered = filter_matches(keypoints_source, keypoints_target, matches, config.filter, voxel_size=voxel)
    kept_pairs = matches.pairs[filtered.kept]
    # With a wider consensus set a few kept matches (or none, when the others are sampled too)
    # suffice; otherwise the kept ones must reach min_inliers on their own.
    on_putative = solve_config.method == "ransac" and solve_config.consensus == "putative"
    if on_nearest:
        needed = 3 if solve_config.unkept_weight == 0 else 0
    else:
        needed = 3 if on_putative else min_inliers
    if len(kept_pairs) < needed:
        timings["total"] = time.perf_counter() - start
        return _failed(
            f"the filter kept {len(kept_pairs)} of {len(matches)} matches, fewer than "
            + (f"the {needed} a RANSAC sample needs" if needed == 3 else f"min_inliers = {min_inliers}"),
            prior=filtered.prior,
            belief=filtered.belief,
            kept=filtered.kept,
            timings=timings,
            **evidence,
        )

    # 6. Solve: a rigid transform from the kept matches.
    distance = config.solve_distance
    margin: float | None = None
    T_runner_up: NDArray[np.float64] | None = None
    with _timed(timings, "solve"):
        weights = None
        if config.filter.sampling_weights and filtered.belief is not None:
            weights = filtered.belief[filtered.kept]
        if on_nearest or on_putative:
            # Samples mostly (or only) from the kept matches, support from the wider set.
            pool = nearest.pairs if on_nearest else matches.pairs
            sample_weights = np.full(len(pool), solve_config.unkept_weight if on_nearest else 0.0)
            rows = _rows_in(pool, kept_pairs, len(keypoints_source))
            kept_weight = np.ones(len(kept_pairs)) if weights is None else np.maximum(weights, 1e-12)
            sample_weights[rows[rows >= 0]] = kept_weight[rows >= 0]
            pool_source = keypoints_source[pool[:, 0]]
            pool_target = keypoints_target[pool[:, 1]]
            every = solve(pool_source, pool_target, solve_config, max_correspondence_distance=distance, sampling_weights=sample_weights)
            if solve_config.uniform_stream and on_nearest:
                # A second stream of samples drawn uniformly from the whole candidate set, as a
                # plain RANSAC (Open3D's) draws them: when the filter kept mostly wrong matches,
                # the weighted stream settles on their basin and never proposes the true pose.
                plain = solve(pool_source, pool_target, solve_config, max_correspondence_distance=distance)
                every = replace(
                    every,
                    iterations=every.iterations + plain.iterations,
                    hypotheses=np.concatenate([every.hypotheses, plain.hypotheses]),
                    hypothesis_support=np.concatenate([every.hypothesis_support, plain.hypothesis_support]),
                )
                if plain.num_inliers > every.num_inliers:
                    every = replace(every, T_target_source=plain.T_target_source)
            T_chosen, hypothesis_fitness = every.T_target_source, None
            if solve_config.verify == "fitness" and len(every.hypotheses) > 1:
                hypothesis_fitness, hypothesis_rmse = keypoint_fitness(
                    keypoints_source, keypoints_target, every.hypotheses, max_correspondence_distance=distance
                )
                # Among the hypotheses with enough support to count as a registration (all, if
                # none has): highest fitness, then lowest rmse, then best supported.
                eligible = every.hypothesis_support >= min_inliers
                if not eligible.any():
                    eligible[:] = True
                score = np.where(eligible, hypothesis_fitness, -1.0)
                order = np.lexsort((np.arange(len(every.hypotheses)), hypothesis_rmse, -score))
                T_chosen = every.hypotheses[order[0]]
                parameters["chosen_hypothesis"] = int(order[0])
                parameters["chosen_keypoint_fitness"] = float(hypothesis_fitness[order[0]])
            residual_pool = np.linalg.norm(pool_source @ T_chosen[:3, :3].T + T_chosen[:3, 3] - pool_target, axis=1)
            if solve_config.verify == "fitness" and len(every.hypotheses):
                margin, T_runner_up = _runner_up(
                    T_chosen,
                    every,
                    keypoints_source,
                    keypoints_target,
                    distance=distance,
                    basin_distance=solve_config.basin_factor * voxel,
                    min_support=min_inliers,
                    chosen_support=int(np.count_nonzero(residual_pool < distance)),
                    rival_support_ratio=solve_config.rival_support_ratio,
                    parameters=parameters,
                )
            kept_source = keypoints_source[kept_pairs[:, 0]]
            kept_target = keypoints_target[kept_pairs[:, 1]]
            residual_kept = np.linalg.norm(kept_source @ T_chosen[:3, :3].T + T_chosen[:3, 3] - kept_target, axis=1)
            solved = SolveResult(
                T_target_source=T_chosen,
                inliers=residual_kept < distance,
                iterations=every.iterations,
                max_correspondence_distance=distance,
                support=int(np.count_nonzero(residual_pool < distance)) if len(every.hypotheses) else 0,
                hypotheses=every.hypotheses,
                hypothesis_support=every.hypothesis_support,
                hypothesis_fitness=hypothesis_fitness,
            )
            parameters["num_consensus_candidates"] = len(pool)
            parameters["num_hypotheses"] = len(every.hypotheses)
        else:
            solved = solve(
                keypoints_source[kept_pairs[:, 0]],
                keypoints_target[kept_pairs[:, 1]],
                solve_config,
                max_correspondence_distance=distance,
                sampling_weights=weights,
            )
        T_target_source = solved.T_target_source
        fitness, inlier_rmse = _evaluate(down_source, down_target, T_target_source, distance)
    converged = solved.num_inliers >= min_inliers
    reason = None
    if converged and margin is not None and solve_config.min_margin is not None and margin < solve_config.min_margin:
        converged = False
        reason = (
            f"the evidence does not single out one pose: the best pose's keypoint fitness "
            f"{parameters['chosen_keypoint_fitness']:.3f} beats the best pose of another basin "
            f"({parameters['runner_up_keypoint_fitness']:.3f}, see T_runner_up) by a margin of {margin:.3f}, "
            f"below min_margin = {solve_config.min_margin:g}"
        )
    elif not converged:
        pool_size, pool_name = (
            (len(nearest), "nearest-descriptor")
            if on_nearest
            else ((len(matches), "putative") if on_putative else (len(kept_pairs), "kept"))
        )
        reason = (
            f"{solved.num_inliers} of {pool_size} {pool_name} matches agree with the best transform "
            f"(within {config.solve_distance:g}), fewer than min_inliers = {min_inliers}"
        )

    # 7. Refine: point-to-plane ICP, only from a pose the evidence supports.
    if config.refine.icp and converged:
        with _timed(timings, "refine"):
            refined = refine(
                down_source,
                down_target,
                T_target_source,
                config.refine,
                max_correspondence_distance=config.refine_distance,
                normal_radius=config.descriptors.normal_radius_factor * voxel,
            )
        T_target_source, fitness, inlier_rmse = refined.T_target_source, refined.fitness, refined.inlier_rmse
        parameters["refine_max_correspondence_distance"] = config.refine_distance

    timings["total"] = time.perf_counter() - start
    return RegistrationResult(
        T_target_source=T_target_source,
        converged=converged,
        reason=reason,
        fitness=fitness,
        inlier_rmse=inlier_rmse,
        num_inliers=solved.num_inliers,
        prior=filtered.prior,
        belief=filtered.belief,
        kept=filtered.kept,
        correspondence_set=kept_pairs,
        inliers=solved.inliers,
        iterations=solved.iterations,
        timings=timings,
        margin=margin,
        T_runner_up=T_runner_up,
        **evidence,  # type: ignore[arg-type]
    )


def _failed(reason: str, **fields: Any) -> RegistrationResult:
    """A result that says the registration failed before the solver could run."""
    kept = fields["kept"]
    return RegistrationResult(
        T_target_source=np.eye(4),
        converged=False,
        reason=reason,
        fitness=0.0,
        inlier_rmse=0.0,
        num_inliers=0,
        correspondence_set=fields["putative_matches"][kept],
        inliers=np.zeros(int(np.count_nonzero(kept)), dtype=bool),
        iterations=0,
        **fields,
    )


# ----------------------------------------------------------------------------------------------
# Files: the 3DMatch ground-truth log and the match file with beliefs.
# ----------------------------------------------------------------------------------------------


def read_3dmatch_log(path: str | os.PathLike[str]) -> dict[tuple[int, int], NDArray[np.float64]]:
    """Reads a 3DMatch `.log` file: per entry a header `i j n`, then the 4 rows of the 4x4
    transform that maps fragment j into fragment i's frame. Returns `{(i, j): T}`."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InvalidInputError(f"log: no such file {str(path)!r}") from None
    lines = [line.split() for line in text.splitlines() if line.strip()]
    if len(lines) % 5 != 0:
        raise InvalidInputError(f"log: {str(path)!r} has {len(lines)} non-empty lines, expected a multiple of 5")
    entries: dict[tuple[int, int], NDArray[np.float64]] = {}
    for start in range(0, len(lines), 5):
        header = lines[start]
        try:
            i, j = int(header[0]), int(header[1])
            T = np.array([[float(v) for v in lines[start + r]] for r in range(1, 5)], dtype=np.float64)
        except (ValueError, IndexError):
            raise InvalidInputError(f"log: entry at line {start + 1} of {str(path)!r} is malformed: {' '.join(header)!r}") from None
        if T.shape != (4, 4):
            raise InvalidInputError(f"log: entry {i} {j} of {str(path)!r} is not a 4x4 matrix")
        entries[(i, j)] = T
    return entries


def format_belief_match_file(
    points_source: NDArray[np.float64],
    points_target: NDArray[np.float64],
    prior: NDArray[np.float64],
    belief: NDArray[np.float64],
) -> str:
    """The authors' match-file layout with the belief as an 8th column: a first line N, then
    `x1 y1 z1 x2 y2 z2 prior belief` per match (`repr`-exact floats)."""
    lines = [str(len(prior))]
    for p, q, a, b in zip(points_source.tolist(), points_target.tolist(), prior.tolist(), belief.tolist()):
        lines.append(f"{p[0]!r} {p[1]!r} {p[2]!r}\t{q[0]!r} {q[1]!r} {q[2]!r}\t{a!r}\t{b!r}")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------
# The `rmbp register` command (wired into rmbp_rs.cli by the lead).
# ----------------------------------------------------------------------------------------------


def _frames(text: str) -> tuple[int, int]:
    try:
        first, last = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected frames as A:B (integers), got {text!r}") from None
    if first < 0 or last <= first:
        raise argparse.ArgumentTypeError(f"expected 0 <= A < B, got {text!r}")
    return first, last


def add_register_command(subparsers: Any) -> argparse.ArgumentParser:
    """Adds `rmbp register SOURCE TARGET ...` to an argparse sub-parser collection."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "register",
        help="register SOURCE into TARGET's frame (FPFH + RMBP + RANSAC by default)",
        description="Registers SOURCE into TARGET's frame and prints T_target_source. Exit status: "
        "0 registered, 1 the evidence was too weak (converged=false), 2 bad input.",
    )
    defaults = RegistrationConfig()
    parser.add_argument("source", help="point cloud (.ply/.pcd/.xyz/.pts) or an RGB-D sequence folder (with --source-frames)")
    parser.add_argument("target", help="point cloud (.ply/.pcd/.xyz/.pts) or an RGB-D sequence folder (with --target-frames)")
    parser.add_argument("--descriptor", default=defaults.descriptors.kind, help="descriptor kind (default fpfh)")
    parser.add_argument("--voxel-size", type=float, default=defaults.downsample.voxel_size, help="voxel size in the clouds' unit (default 0.05)")
    parser.add_argument("--keypoints", choices=("voxel", "iss"), default=defaults.keypoints.method, help="keypoint detector (default voxel)")
    parser.add_argument("--max-keypoints", type=int, default=defaults.keypoints.max_count, help="keypoints per cloud (default 5000)")
    parser.add_argument("--filter", choices=("rmbp", "mutual", "none"), default=defaults.filter.method, help="match filter (default rmbp)")
    parser.add_argument("--solver", choices=("ransac", "fgr"), default=defaults.solve.method, help="transform solver (default ransac)")
    parser.add_argument("--icp", action="store_true", help="refine with point-to-plane ICP")
    parser.add_argument("--source-frames", type=_frames, default=None, metavar="A:B", help="frames A..B-1 of a SOURCE sequence folder (B exclusive; fused by rmbp_rs.fragments.build_fragment)")
    parser.add_argument("--target-frames", type=_frames, default=None, metavar="A:B", help="frames A..B-1 of a TARGET sequence folder (B exclusive)")
    parser.add_argument("--frames", type=_frames, nargs="+", default=None, metavar="A:B", help="frame ranges for sequence folders: one for both, or one for SOURCE then one for TARGET")
    parser.add_argument("--json", default=None, metavar="OUT.json", help="write the result (transform, counts, timings, parameters); '-' for stdout")
    parser.add_argument("--matches", default=None, metavar="OUT.txt", help="write the putative matches: N, then `x1 y1 z1 x2 y2 z2 prior belief`")
    parser.add_argument("--png", default=None, metavar="OUT.png", help="write a picture of the alignment and the matches")
    parser.add_argument("--ply", default=None, metavar="OUT.ply", help="write both clouds aligned, in two colours")
    parser.add_argument("--quiet", action="store_true", help="print nothing on success")
    parser.set_defaults(handler=run_register)
    return parser


def _cli_input(spec: str, frames: tuple[int, int] | None, name: str) -> Any:
    path = Path(spec)
    if path.is_dir():
        if frames is None:
            raise InvalidInputError(f"{name}: {spec!r} is a sequence folder; give its frames with --{name}-frames A:B")
        # Imported here: fragment building pulls in RGB-D fusion, which plain registration never needs.
        from rmbp_rs.fragments import build_fragment  # type: ignore[import-not-found,unused-ignore]

        return build_fragment(path, frames)
    if frames is not None:
        raise InvalidInputError(f"--{name}-frames: {spec!r} is not a sequence folder")
    return path


def run_register(args: argparse.Namespace) -> int:
    """Runs `rmbp register`; returns 0 when registered, 1 when the evidence was too weak.
    Bad input raises `InvalidInputError` (the caller maps it to exit status 2)."""
    from rmbp_rs.render import render_registration_png, write_aligned_ply

    config = RegistrationConfig(
        downsample=DownsampleConfig(voxel_size=args.voxel_size),
        keypoints=KeypointConfig(method=args.keypoints, max_count=args.max_keypoints),
        descriptors=DescriptorConfig(kind=args.descriptor),
        filter=FilterConfig(method=args.filter),
        solve=SolveConfig(method=args.solver),
        refine=RefineConfig(icp=bool(args.icp)),
    )
    if args.frames is not None:
        if len(args.frames) > 2:
            raise InvalidInputError(f"--frames: expected one or two ranges A:B, got {len(args.frames)}")
        # --frames only applies to the inputs that are sequence folders.
        if Path(args.source).is_dir():
            args.source_frames = args.source_frames or args.frames[0]
        if Path(args.target).is_dir():
            args.target_frames = args.target_frames or args.frames[-1]
    source = _cli_input(args.source, args.source_frames, "source")
    target = _cli_input(args.target, args.target_frames, "target")
    inputs = tuple(Path(p) for p in (args.source, args.target) if Path(p).is_file())
    outputs = [p for p in (args.json, args.matches, args.png, args.ply) if p not in (None, "-")]
    for output in outputs:
        for guarded in inputs:
            if Path(output).exists() and os.path.samefile(output, guarded):
                raise InvalidInputError(f"output: {output!r} is an input file; refusing to overwrite it")

    result = register(source, target, config=config)
    summary = result.to_dict()
    summary["source"], summary["target"] = str(args.source), str(args.target)

    if args.json == "-":
        print(json.dumps(summary, indent=2))
    elif args.json is not None:
        write_atomically(args.json, json.dumps(summary, indent=2) + "\n", protect=inputs)
    if args.matches is not None:
        pairs = result.putative_matches
        # Baseline filters have no belief: their hard keep/reject decision stands in (1 or 0).
        belief = result.belief if result.belief is not None else result.kept.astype(np.float64)
        text = format_belief_match_file(
            result.keypoints_source[pairs[:, 0]], result.keypoints_target[pairs[:, 1]], result.prior, belief
        )
        write_atomically(args.matches, text, protect=inputs)
    if args.png is not None or args.ply is not None:
        points_source = np.asarray(load_cloud(source, name="source").points)
        points_target = np.asarray(load_cloud(target, name="target").points)
        if args.png is not None:
            title = f"{Path(args.source).name} -> {Path(args.target).name}: " + (
                f"{result.num_kept} kept, {result.num_inliers} in the consensus, fitness {result.fitness:.2f}" if result.converged else f"FAILED ({result.reason})"
            )
            render_registration_png(
                args.png,
                points_source,
                points_target,
                result.T_target_source,
                keypoints_source=result.keypoints_source,
                keypoints_target=result.keypoints_target,
                correspondence_set_kept=result.correspondence_set[result.inliers],
                correspondence_set_rejected=result.putative_matches[~inlier_mask(result)],
                title=title,
                protect=inputs,
            )
        if args.ply is not None:
            write_aligned_ply(args.ply, points_source, points_target, result.T_target_source, protect=inputs)

    if not args.quiet and args.json != "-":
        T = result.T_target_source
        status = "registered" if result.converged else f"FAILED: {result.reason}"
        print(f"rmbp register: {status}")
        print(
            f"  matches {result.num_putative} putative, {result.num_kept} kept, {int(inlier_mask(result).sum())} kept and agreeing, "
            f"{result.num_inliers} in the consensus; "
            f"fitness {result.fitness:.3f}, inlier_rmse {result.inlier_rmse:.4f}"
        )
        print("  T_target_source =")
        for row in T:
            print("    " + " ".join(f"{v: .6f}" for v in row))
        print("  seconds " + ", ".join(f"{k} {v:.2f}" for k, v in result.timings.items()))
    return 0 if result.converged else 1


def inlier_mask(result: RegistrationResult) -> NDArray[np.bool_]:
    """(M,) bool over the putative matches: kept by the filter and an inlier of the solver."""
    mask = np.zeros(result.num_putative, dtype=bool)
    kept_rows = np.flatnonzero(result.kept)
    if len(kept_rows) == len(result.inliers):
        mask[kept_rows[result.inliers]] = True
    return mask


if __name__ == "__main__":  # pragma: no cover - convenience for development
    root = argparse.ArgumentParser(prog="rmbp")
    add_register_command(root.add_subparsers(dest="command", required=True))
    parsed = root.parse_args()
    sys.exit(parsed.handler(parsed))
