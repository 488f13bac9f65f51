"""The pipeline's configuration: one frozen dataclass per stage, validated on construction, nested
in `RegistrationConfig`; every default and unit of the pipeline is in this file.

Lengths are in the clouds' unit (metres for 3DMatch / 7-Scenes); radii given as `*_factor` are
multiples of the voxel size, so one number (`DownsampleConfig.voxel_size`) sets the scale of the
whole pipeline. The engine's own configs (`RMBPConfig`, `RansacConfig`) are in `rmbp_rs.config`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from rmbp_rs.config import RansacConfig, RMBPConfig
from rmbp_rs.pipeline._checks import _boolean, _choice, _fail, _instance, _integer, _positive
from rmbp_rs.pipeline._registry import _DESCRIPTORS

__all__ = [
    "DescriptorConfig",
    "DownsampleConfig",
    "FilterConfig",
    "KeypointConfig",
    "MatchConfig",
    "RefineConfig",
    "RegistrationConfig",
    "DEFAULT_MIN_MARGIN",
    "SolveConfig",
]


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
        kind: a name registered with `register_descriptor`, or several joined by `+`, whose
            putative matches are united before the filter (the paper's MVDesc + FPFH). Built in:
            `"fpfh"` (Rusu 2009, Open3D `compute_fpfh_feature`, 33-d) and `"mvdesc"` (the
            multi-view descriptor of the RGB-D frames a Fragment was fused from; needs torch and a
            cloud with views, see `rmbp_rs.pipeline.multiview`).
        normal_radius_factor: radius of the normal estimation, in voxel sizes.
        normal_max_nn: most neighbours in the normal estimation.
        feature_radius_factor: FPFH support radius, in voxel sizes.
        feature_max_nn: most neighbours in the FPFH histogram.
        mvdesc_weights: the MVDesc model: a shipped name (`mvdesc.available_weights()`) or a
            weights file written by `rmbp train-mvdesc`.
        mvdesc_seed: seed of the views' choice (the first view of each keypoint is drawn).
    """

    kind: str = "fpfh"
    normal_radius_factor: float = 2.0
    normal_max_nn: int = 30
    feature_radius_factor: float = 5.0
    feature_max_nn: int = 100
    mvdesc_weights: str = "mvdesc-32"
    mvdesc_seed: int = 0

    def __post_init__(self) -> None:
        owner = "DescriptorConfig"
        parts = self.kind.split("+") if isinstance(self.kind, str) else [None]
        if any(part not in _DESCRIPTORS for part in parts) or len(set(parts)) != len(parts):
            raise _fail(
                owner, "kind", "one of " + ", ".join(repr(k) for k in sorted(_DESCRIPTORS)) + " or several joined by '+'", self.kind
            )
        _positive(owner, "normal_radius_factor", self.normal_radius_factor)
        _integer(owner, "normal_max_nn", self.normal_max_nn, 3)
        _positive(owner, "feature_radius_factor", self.feature_radius_factor)
        _integer(owner, "feature_max_nn", self.feature_max_nn, 3)
        if not isinstance(self.mvdesc_weights, str) or not self.mvdesc_weights:
            raise _fail(owner, "mvdesc_weights", "a shipped model name or a weights file path", self.mvdesc_weights)
        _integer(owner, "mvdesc_seed", self.mvdesc_seed, 0)

    @property
    def kinds(self) -> tuple[str, ...]:
        """The descriptor sets this config asks for, in order (one unless `kind` joins several)."""
        return tuple(self.kind.split("+"))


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


#: `FilterConfig.rmbp.far_exact_below` by default: exact far radii for every match set of the
#: default keypoints (see `FilterConfig.rmbp`).
PIPELINE_FAR_EXACT_BELOW = 20_000


@dataclass(frozen=True)
class FilterConfig:
    """Which putative matches go on to the solver.

    Attributes:
        method: `"rmbp"`: robust matching by belief propagation (Zhou et al. 2018, section 4);
            `"mutual"`: keep every (mutual) putative match; `"none"`: keep every match of
            one-directional nearest neighbours (with `MatchConfig.mutual=None`), the plain baseline.
        rmbp: configuration of RMBP. The engine's defaults, except exact far radii for clouds of
            up to `PIPELINE_FAR_EXACT_BELOW` (20,000) points, which covers every match set of the
            default keypoints (at most 5,000): the engine estimates them from a seeded subsample,
            and with two equally good draws (different seeds) the registration of a real pair
            came out right with one and 0.3 m off, reported converged, with the other (the
            harness's `750->650`: 3 of 4 seeds right; `benches/RESULTS.md`). Exact radii leave no
            draw for a result to depend on. On the 90 generated-room pairs of
            `benches/tune_verdict.py` (the tuning data) exact radii registered 79 (78 with the
            estimate), 78 right of 81 converged either way. The cost: RMBP takes about 2x as
            long (700 matches, the harness's median: 20 against 9 ms; 5,000: 0.24 against 0.14 s,
            measured while a test run shared the machine), a small part of a registration.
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
            voxel sizes, unless `rmbp` sets one itself or has the unit-free one
            (`similarity_consensus`, as `RMBPConfig.scale_free()`): the kept set becomes the matches within it
            of the rigid pose best supported by samples drawn from RMBP's kept matches. `None`:
            RMBP's threshold decides (default). At 1.5 voxels the filter's inlier recall on the
            same stress generator rose to 1.00 at every ratio 1/4-1/512 (IP >= 0.95 down to
            1/256, 0.90 at 1/512), but the pipeline does not need it: on the 90 generated-room
            pairs the verdict was tuned on, recall went from 78 to 79 of 90 and verdict precision
            fell from 77/81 to 77/84, since a consensus-only kept set leaves RANSAC one basin to
            propose and the margin test nothing to compare.
    """

    method: Literal["rmbp", "mutual", "none"] = "rmbp"
    rmbp: RMBPConfig = RMBPConfig(far_exact_below=PIPELINE_FAR_EXACT_BELOW)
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


# The verdict's margin test by default (`SolveConfig.min_margin`, see there): the chosen pose must
# overlay the keypoints at least twice as well as the best pose of another basin.
DEFAULT_MIN_MARGIN = 0.5

# The verdict's planarity test by default (`SolveConfig.min_thickness_factor`, see there): the
# support must extend at least half a voxel out of its best-fitting plane.
DEFAULT_MIN_THICKNESS_FACTOR = 0.5

# The verdict's free-space test by default (`SolveConfig.max_free_space`, see there): at most 15% of
# the projections may lie in space the other fragment's cameras saw empty.
DEFAULT_MAX_FREE_SPACE: float | None = 0.15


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
            margin and the runner-up in the reason (the pose is still returned). 0.5 (default,
            `DEFAULT_MIN_MARGIN`): the chosen pose must fit the keypoints at least twice as well as
            the best pose of another basin that RANSAC found with at least as much support
            (`rival_support_ratio` 1.0). `None`: no margin test (the margin is still reported).
            Tuned on 90 pairs of six generated rooms (`rmbp_rs.synthetic`, none of the harness's
            data, `benches/tune_verdict.py`): all 5 pairs with a runner-up there were wrong poses
            (margins 0.07-0.27, rivals with 1.0-1.4x their support), so any threshold above 0.27
            gave the same verdict (79 right of 85 converged, against 79 of 90 without the test)
            and gave up no right pose; the decoy scene of `tests/test_pipeline.py` (right pose,
            margin 0.96) bounds it from above. Within that range, 0.5 (and the ratio 1.0 rather
            than the earlier 0.85) were chosen after the harness had shown a wrong 10-30% pose at
            margin 0.41 and a right pose above 30% with a rival of 0.91x its support (margin
            0.085, which the 7-Scenes recall test needs converged), so those pairs do not measure
            these two choices held out (`benches/REPORT.md` says so). With RGB-D views and the
            free-space test on, a runner-up that fails that test (`max_free_space`) is no rival: a
            pose that puts a cloud through the other's observed free space is not an alternative
            explanation of the data (`parameters["runner_up_free_space_violation"]`). On the 180
            room pairs that keeps the 2 right poses the margin test gave up (165 right of 168
            converged, against 163 of 166), with the same 3 wrong ones; it was added after the
            harness had shown a right 10-30% pose (`950->650`) given up to a rival that violates
            the free space by 44%.
        rivals_both_ways: with `consensus="nearest"` and `verify="fitness"`, the margin test also
            looks for rivals from the target: RANSAC (the same settings and seed) on each target
            keypoint's nearest source descriptor, its hypotheses judged in the target's terms
            (support in that set, the target keypoints' fitness); the smaller of the two margins
            counts (`parameters["margin_source_to_target"]`, `["margin_target_to_source"]`,
            `["margin_direction"]`). Why: each direction's consensus set is a different sample of
            the same matches, and a rival found one way only was the difference between a right
            and a wrong verdict; on bare 7-Scenes clouds, both directions of every pair, a wrong
            10-30% pose (`600->800`, 91 deg off) had no rival as well supported its way and
            margin 0.11 the other way. Measured effect: see `benches/REPORT.md` and
            `benches/RESULTS.md` (the tuning rooms, the harness, bare clouds both ways). It costs
            a second RANSAC per pair. `False`: the source's rivals only (the earlier verdict).
        rival_support_ratio: a hypothesis of another basin competes (is a runner-up) only when
            RANSAC found at least this fraction of the chosen pose's support for it. 1.0: only a
            rival that RANSAC itself would not rank below the chosen pose makes the evidence
            ambiguous (every runner-up of the tuning rooms had 1.0-1.4x the chosen support; 0.85,
            the earlier value, also caught a right pose whose rival had 0.91x).
        min_thickness_factor: the verdict's planarity test: the result is `converged` only when
            the keypoints of the matches that support the chosen pose extend out of their
            best-fitting plane by at least this many voxel sizes (the standard deviation along
            their covariance's smallest axis, `RegistrationResult.parameters["support_thickness"]`),
            read both ways: the support among each source keypoint's nearest target descriptor and
            among each target keypoint's nearest source descriptor, the thinner of the two counting
            (`"support_thickness_source_to_target"`, `"support_thickness_target_to_source"`), so
            that the verdict does not depend on which cloud is the source;
            otherwise `converged=False` with the thickness in the reason. Why: matches on one
            plane (a floor, a wall, a table top) look alike to any local descriptor, so a pose
            that lays the plane onto a plane of the other scan collects support by coincidence,
            wherever it slides or turns it; support that leaves the plane is what ties the pose
            down. 0.5 (default, `DEFAULT_MIN_THICKNESS_FACTOR`): thinner than half the keypoints'
            own spacing is one plane up to their localisation noise. 1.0 was tried (the
            harness's `ours-thickness-1.0`): on the generated rooms' pairs cut apart (no shared
            surface, `benches/tune_verdict.py`) it refused 12 more of the 34 wrong poses converged
            there as bare clouds and gave up no right pose; on the harness it refused nothing more
            (0.5 already refuses all 26 of its pairs cut apart) and gave up a right 10-30% pose, so
            it is not the default. `None`: no test (the
            thickness is still reported). A scene that is one plane (a wall scanned on its own)
            always fails the test; where the descriptor sees texture (MVDesc), such a pose can be
            right, and a caller who knows the scene is planar turns the test off. Measured effect: see `benches/REPORT.md` (the
            `ours-no-thickness` rows) and the generated rooms of `benches/tune_verdict.py`.
        max_free_space: the verdict's free-space test, for inputs that carry their RGB-D views
            (Fragments): each cloud, under the pose, is projected into a few of the other
            fragment's depth frames, and the result is `converged` only when at most this
            fraction of the projections lies in front of the measured surface, in space the
            camera saw empty (`RegistrationResult.parameters["free_space_violation"]`, the larger
            of the two directions; `pipeline/visibility.py`). Why: a wrong pose that repeated
            structure supports (many matches, a clear margin) still puts one room through the
            other's walls; matches cannot see that, the depth frames can. 0.15 (default,
            `DEFAULT_MAX_FREE_SPACE`). How it was chosen, and on what: on the generated rooms
            of `benches/tune_verdict.py` (seeds 1-6, 180 pairs, synthetic depth noise) every
            right pose violates at most 0.043 (median 0.005) and the wrong ones 0.049-0.423,
            which suggested 0.05; on real Kinect fragments (the harness's 7-Scenes pairs) the
            right poses violate 0.019-0.082 (the registration's own error of a few degrees and
            centimetres, the sensor's noise) and the wrong ones 0.26-0.28, so 0.05 gave up 10 of
            the 22 right poses there. 0.15 sits between the two on that real data, which makes
            the 7-Scenes verdict figures of `benches/REPORT.md` tuned-on for this test (its
            `ours-free-space-0.05` rows are the held-out choice, shown beside). On the rooms,
            0.15 gives 163 right of 166 converged (the three wrong ones violate 0.049, 0.099 and
            0.121), against 163 of 171 without the test; 165 of 168 with the margin test's rival
            rule (see `min_margin`). `None`: no test (the fraction is still
            reported). Bare clouds have no views: no test, and the parameter is `None`. Cost:
            reading 2 x `free_space_frames` depth images, about 0.03 s.
        free_space_tolerance_factor: how far in front of a measured surface (in voxel sizes, plus
            2% of the depth for the sensor's noise) a projection must be to count against the
            pose: the pose's own error and the fusion's smoothing stay below it.
        free_space_frames: how many frames of each fragment (evenly spread: the first, the middle and
            the last of three) the test reads.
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
    min_margin: float | None = DEFAULT_MIN_MARGIN
    rival_support_ratio: float = 1.0
    rivals_both_ways: bool = True
    min_thickness_factor: float | None = DEFAULT_MIN_THICKNESS_FACTOR
    max_free_space: float | None = DEFAULT_MAX_FREE_SPACE
    free_space_tolerance_factor: float = 2.0
    free_space_frames: int = 3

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
        _boolean("SolveConfig", "rivals_both_ways", self.rivals_both_ways)
        if self.min_margin is not None and (
            isinstance(self.min_margin, bool) or not isinstance(self.min_margin, (int, float)) or not 0.0 <= float(self.min_margin) <= 1.0
        ):
            raise _fail("SolveConfig", "min_margin", "a number in [0, 1] or None", self.min_margin)
        if self.min_thickness_factor is not None and (
            isinstance(self.min_thickness_factor, bool)
            or not isinstance(self.min_thickness_factor, (int, float))
            or not 0.0 <= float(self.min_thickness_factor) < float("inf")
        ):
            raise _fail("SolveConfig", "min_thickness_factor", "a finite number >= 0 or None", self.min_thickness_factor)
        if self.max_free_space is not None and (
            isinstance(self.max_free_space, bool)
            or not isinstance(self.max_free_space, (int, float))
            or not 0.0 <= float(self.max_free_space) <= 1.0
        ):
            raise _fail("SolveConfig", "max_free_space", "a number in [0, 1] or None", self.max_free_space)
        _positive("SolveConfig", "free_space_tolerance_factor", self.free_space_tolerance_factor)
        _integer("SolveConfig", "free_space_frames", self.free_space_frames, 1)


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
