"""Every method the harness compares, ours and the peers a user would pick instead, behind two
small signatures:

- a registration method takes a `PreparedPair` and returns an `Estimate` (pose, verdict, kept set);
- a correspondence method takes matched points and an inlier distance and returns a `Filtered`
  (kept mask, then the pose of that method's own solve).

A peer whose package is missing, or that failed to build here, is not dropped: `availability()`
gives the reason, and the harness writes a row with that reason as its `error`.
"""

from __future__ import annotations

import dataclasses
import importlib
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

from rmbp_rs.bench.cases import PreparedPair
from rmbp_rs.config import RansacConfig, RMBPConfig

__all__ = [
    "CORRESPONDENCE_METHODS",
    "Estimate",
    "Filtered",
    "REGISTRATION_METHODS",
    "availability",
    "paper_rmbp_config",
    "peer_versions",
]

# Open3D's usual inlier distance for 3DMatch-scale FPFH at 5 cm voxels, and ours: 1.5 voxels.
SOLVE_DISTANCE_FACTOR = 1.5
# A registration is reported as a positive when more than 20 matches survive (3DMatch protocol);
# peers that report no verdict of their own get this one.
MIN_INLIERS = 20

# Why a peer cannot run here, measured when this harness was written (shown in every report).
TEASER_REASON = (
    "TEASER++: no PyPI build installs here: cmeel-teaser-plusplus 2.0 is a source build whose CMake "
    "step downloads googletest from github.com at build time, and this machine reaches PyPI only "
    "(`pip install cmeel-teaser-plusplus`: 'Could not resolve: github.com'); teaserpp-python has no "
    "PyPI release"
)


def paper_rmbp_config() -> RMBPConfig:
    """The paper's one-round RMBP as the authors' command line runs it (DESIGN.md): no cascade,
    no rigid test, no refinement rounds, 20 iterations, belief >= 0.45."""
    return RMBPConfig(cascade=False, rigid_tolerance=None, refine_rounds=0, max_iterations=20, belief_threshold=0.45)


def _module_version(module: str, distribution: str) -> str | None:
    try:
        importlib.import_module(module)
    except Exception:  # noqa: BLE001 - any import failure means "not available"
        return None
    try:
        return metadata.version(distribution)
    except metadata.PackageNotFoundError:
        return "unknown"


def availability(package: str) -> str | None:
    """`None` when `package` ("open3d", "kiss_matcher", "teaser", "ray", "torch") can run, else why not."""
    if package == "teaser":
        for module in ("teaserpp_python", "teaser_python"):
            if _module_version(module, "cmeel-teaser-plusplus") is not None:
                return None
        return TEASER_REASON
    distribution = {"open3d": "open3d-cpu", "kiss_matcher": "kiss-matcher", "ray": "ray", "torch": "torch"}[package]
    if _module_version(package, distribution) is None:
        return f"{package}: not installed (pip install {distribution})"
    return None


def peer_versions() -> dict[str, str]:
    """Installed versions of ours and every peer (or why a peer is absent)."""
    versions: dict[str, str] = {}
    for name, module, distribution in (
        ("rmbp_rs", "rmbp_rs", "rmbp_rs"),
        ("numpy", "numpy", "numpy"),
        ("open3d", "open3d", "open3d-cpu"),
        ("kiss-matcher", "kiss_matcher", "kiss-matcher"),
        ("ray", "ray", "ray"),
        ("matplotlib", "matplotlib", "matplotlib"),
    ):
        version = _module_version(module, distribution)
        versions[name] = version if version is not None else "not installed"
    versions["teaser++"] = "not available: " + TEASER_REASON if availability("teaser") else "installed"
    return versions


# ----------------------------------------------------------------------------------------------
# Registration methods (suite 1): a pair in, a pose and verdict out.
# ----------------------------------------------------------------------------------------------


@dataclass
class Estimate:
    """A registration method's answer. `kept` (over `putative`) when the method has a kept set."""

    T_target_source: NDArray[np.float64]
    converged: bool
    putative: NDArray[np.int64] | None = None
    kept: NDArray[np.bool_] | None = None
    num_inliers: int | None = None
    reason: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def _ours(
    filter_method: str = "rmbp",
    solver: str = "ransac",
    min_margin: float | None | str = "default",
    rigid_factor: float | None | str = "default",
    rival_support_ratio: float | None = None,
    min_thickness_factor: float | None | str = "default",
    max_free_space: float | None | str = "default",
    far_estimate: bool = False,
    rivals_both_ways: bool | None = None,
) -> Callable[[PreparedPair], Estimate]:
    def run(pair: PreparedPair) -> Estimate:
        from rmbp_rs.pipeline import FilterConfig, RegistrationConfig, SolveConfig, register

        filter_config = FilterConfig(method=filter_method)  # type: ignore[arg-type]
        if far_estimate:
            filter_config = dataclasses.replace(filter_config, rmbp=RMBPConfig())
        if rigid_factor != "default":
            filter_config = dataclasses.replace(filter_config, rigid_distance_factor=rigid_factor)
        # Only the verdict fields a row names; the others keep SolveConfig's defaults.
        verdict: dict[str, Any] = {}
        if min_margin != "default":
            verdict["min_margin"] = min_margin
        if rival_support_ratio is not None:
            verdict["rival_support_ratio"] = rival_support_ratio
        if min_thickness_factor != "default":
            verdict["min_thickness_factor"] = min_thickness_factor
        if max_free_space != "default":
            verdict["max_free_space"] = max_free_space
        if rivals_both_ways is not None:
            verdict["rivals_both_ways"] = rivals_both_ways
        config = RegistrationConfig(
            downsample=dataclasses.replace(RegistrationConfig().downsample, voxel_size=pair.voxel_size),
            filter=filter_config,
            solve=SolveConfig(method=solver, **verdict),  # type: ignore[arg-type]
        )
        kp = (pair.keypoints_source, pair.keypoints_target)
        # Fragments of an RGB-D sequence go in as Fragments (the shared keypoints and descriptors
        # with them), as a user with fragments calls register: their depth frames are the
        # free-space test's evidence, which no peer uses. 3DMatch fragments are clouds only.
        # Reading them is reading the inputs, which no method's time includes (`input_seconds`).
        clouds: tuple[Any, Any] = kp
        start = time.perf_counter()
        if pair.spec.kind == "sequence":
            from rmbp_rs.bench.cases import _fragment, source_rows

            source = _fragment(Path(pair.spec.folder), pair.spec.source, None)
            rows = source_rows(pair.spec)
            if rows is not None:
                # A pair cut apart: the source fragment keeps the same points as the prepared
                # keypoints came from, and all of its depth frames (they still see the cut part).
                colors = None if source.colors is None else source.colors[rows]
                source = dataclasses.replace(source, points=source.points[rows], colors=colors)
            clouds = (source, _fragment(Path(pair.spec.folder), pair.spec.target, None))
        input_seconds = time.perf_counter() - start
        result = register(*clouds, keypoints=kp, descriptors=(pair.desc_source, pair.desc_target), config=config)
        return Estimate(
            T_target_source=result.T_target_source,
            converged=result.converged,
            putative=result.putative_matches,
            kept=result.kept,
            num_inliers=result.num_inliers,
            reason=result.reason,
            extra={
                "fitness": result.fitness,
                "margin": result.margin,
                "runner_up_support": result.parameters.get("runner_up_support"),
                "chosen_keypoint_fitness": result.parameters.get("chosen_keypoint_fitness"),
                "runner_up_keypoint_fitness": result.parameters.get("runner_up_keypoint_fitness"),
                "support_thickness": result.parameters.get("support_thickness"),
                "free_space_violation": result.parameters.get("free_space_violation"),
                "input_seconds": input_seconds,
            },
        )

    return run


def _open3d_ransac(iterations: int) -> Callable[[PreparedPair], Estimate]:
    def run(pair: PreparedPair) -> Estimate:
        from rmbp_rs.evaluation import open3d_feature_ransac

        outcome = open3d_feature_ransac(
            pair.keypoints_source,
            pair.keypoints_target,
            pair.desc_source,
            pair.desc_target,
            max_correspondence_distance=SOLVE_DISTANCE_FACTOR * pair.voxel_size,
            max_iteration=iterations,
        )
        count = len(outcome.correspondence_set)
        return Estimate(np.asarray(outcome.transformation).copy(), count > MIN_INLIERS, num_inliers=count, extra={"fitness": float(outcome.fitness)})

    return run


def _open3d_fgr(pair: PreparedPair) -> Estimate:
    import open3d as o3d

    registration = o3d.pipelines.registration
    clouds = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)) for p in (pair.keypoints_source, pair.keypoints_target)]
    features = []
    for desc in (pair.desc_source, pair.desc_target):
        feature = registration.Feature()
        feature.data = np.ascontiguousarray(desc.T, dtype=np.float64)
        features.append(feature)
    distance = SOLVE_DISTANCE_FACTOR * pair.voxel_size
    outcome = registration.registration_fgr_based_on_feature_matching(
        clouds[0], clouds[1], features[0], features[1], registration.FastGlobalRegistrationOption(maximum_correspondence_distance=distance)
    )
    T = np.asarray(outcome.transformation).copy()
    # FGR reports no verdict: support is counted like Open3D's evaluate_registration on keypoints.
    evaluated = registration.evaluate_registration(clouds[0], clouds[1], distance, T)
    count = len(evaluated.correspondence_set)
    return Estimate(T, count > MIN_INLIERS, num_inliers=count, extra={"fitness": float(evaluated.fitness)})


def _kiss_matcher(pair: PreparedPair) -> Estimate:
    """KISS-Matcher end to end (its own voxelisation, faster-PFH, ROBIN pruning, GNC solver) on
    the same downsampled clouds, at the same voxel size."""
    import kiss_matcher

    config = kiss_matcher.KISSMatcherConfig(pair.voxel_size)
    matcher = kiss_matcher.KISSMatcher(config)
    solution = matcher.estimate(pair.down_source.astype(np.float32), pair.down_target.astype(np.float32))
    T = np.eye(4)
    T[:3, :3] = np.asarray(solution.rotation, dtype=np.float64)
    T[:3, 3] = np.asarray(solution.translation, dtype=np.float64).reshape(3)
    inliers = int(matcher.get_num_final_inliers())
    return Estimate(T, bool(solution.valid) and inliers > MIN_INLIERS, num_inliers=inliers)


# name -> (runner, package it needs or None)
REGISTRATION_METHODS: dict[str, tuple[Callable[[PreparedPair], Estimate], str | None]] = {
    "ours": (_ours(), None),
    # The verdict's tests: the margin test off, at 0.3, the planarity test off, both off (the
    # verdict of min_inliers alone, as before issue 10).
    "ours-no-margin": (_ours(min_margin=None), None),
    "ours-margin-0.3": (_ours(min_margin=0.3, rival_support_ratio=0.85), None),
    "ours-no-thickness": (_ours(min_thickness_factor=None), None),
    # The planarity test at one voxel: a candidate tuned on the generated rooms' pairs cut apart.
    "ours-thickness-1.0": (_ours(min_thickness_factor=1.0), None),
    # The margin test's rivals from the source's RANSAC only (before 2026-12-18 16:20).
    "ours-rivals-one-way": (_ours(rivals_both_ways=False), None),
    # The free-space test off, and at 0.05, the bound the generated tuning rooms suggested before
    # any real pair was seen (the default, 0.15, was set after this harness's 7-Scenes rows).
    "ours-no-free-space": (_ours(max_free_space=None), None),
    "ours-free-space-0.05": (_ours(max_free_space=0.05), None),
    "ours-no-verdict": (_ours(min_margin=None, min_thickness_factor=None, max_free_space=None), None),
    "ours-relative": (_ours(rigid_factor=None), None),
    "ours-absolute": (_ours(rigid_factor=1.5), None),
    # RMBP's far radii estimated from its seeded subsample (the engine's default), not exact as
    # the pipeline's default has them.
    "ours-far-estimate": (_ours(far_estimate=True), None),
    "ours-mutual": (_ours(filter_method="mutual"), None),
    "ours-none": (_ours(filter_method="none"), None),
    "ours-fgr": (_ours(solver="fgr"), "open3d"),
    "open3d-ransac-100k": (_open3d_ransac(100_000), "open3d"),
    "open3d-ransac-1m": (_open3d_ransac(1_000_000), "open3d"),
    "open3d-fgr": (_open3d_fgr, "open3d"),
    "kiss-matcher": (_kiss_matcher, "kiss_matcher"),
    "teaser": (lambda pair: _teaser_unavailable(), "teaser"),
}


def _teaser_unavailable() -> Any:
    raise RuntimeError(TEASER_REASON)


# ----------------------------------------------------------------------------------------------
# Correspondence methods (suites 2 and 3): matched points in, a kept mask and a pose out.
# ----------------------------------------------------------------------------------------------


@dataclass
class Filtered:
    """`kept` (N,) bool; the pose of the method's own solve and whether it claims success."""

    kept: NDArray[np.bool_]
    T_target_source: NDArray[np.float64]
    converged: bool
    filter_seconds: float
    solve_seconds: float


def _engine_ransac(p: NDArray[np.float64], q: NDArray[np.float64], distance: float) -> tuple[NDArray[np.float64], NDArray[np.bool_], bool]:
    from rmbp_rs._engine import ransac

    if len(p) < 3:
        return np.eye(4), np.zeros(len(p), dtype=bool), False
    found = ransac(p, q, max_correspondence_distance=distance, config=RansacConfig(max_iterations=1_000_000))
    inliers = np.asarray(found.inliers, dtype=bool)
    return np.asarray(found.T_target_source, dtype=np.float64), inliers, int(inliers.sum()) > MIN_INLIERS


def _filter_then_ransac(select: Callable[[NDArray[np.float64], NDArray[np.float64], float, NDArray[np.bool_] | None], NDArray[np.bool_]]) -> Callable[..., Filtered]:
    """A filter whose kept matches then go through the engine's RANSAC (one solve for all)."""

    def run(p: NDArray[np.float64], q: NDArray[np.float64], distance: float, ratio_pass: NDArray[np.bool_] | None) -> Filtered:
        start = time.perf_counter()
        kept = select(p, q, distance, ratio_pass)
        middle = time.perf_counter()
        T, _, converged = _engine_ransac(p[kept], q[kept], distance)
        return Filtered(kept, T, converged, middle - start, time.perf_counter() - middle)

    return run


def _rmbp_select(config: RMBPConfig, *, rigid_fraction: float | None = None, consensus: bool = False) -> Callable[..., NDArray[np.bool_]]:
    """RMBP with `config`; with `rigid_fraction`, its absolute rigidity test at that fraction of
    the inlier distance; with `consensus`, its consensus step at the inlier distance."""

    def select(p: NDArray[np.float64], q: NDArray[np.float64], distance: float, ratio_pass: NDArray[np.bool_] | None) -> NDArray[np.bool_]:
        from rmbp_rs._engine import rmbp

        used = config if rigid_fraction is None else dataclasses.replace(config, rigid_distance=rigid_fraction * distance)
        if consensus:
            used = dataclasses.replace(used, consensus_distance=distance)
        return np.asarray(rmbp(p, q, config=used).inliers, dtype=bool)

    return select


def _keep_all(p: NDArray[np.float64], q: NDArray[np.float64], distance: float, ratio_pass: NDArray[np.bool_] | None) -> NDArray[np.bool_]:
    return np.ones(len(p), dtype=bool)


def _ratio_only(p: NDArray[np.float64], q: NDArray[np.float64], distance: float, ratio_pass: NDArray[np.bool_] | None) -> NDArray[np.bool_]:
    if ratio_pass is None:
        raise RuntimeError("ratio test: these correspondences come without descriptors (a --corr file), so no ratio can be computed")
    return np.asarray(ratio_pass, dtype=bool)


def _solver_keeps(solve: Callable[[NDArray[np.float64], NDArray[np.float64], float], tuple[NDArray[np.float64], NDArray[np.bool_], bool]]) -> Callable[..., Filtered]:
    """A method that solves on all matches; its kept set is the final pose's inliers."""

    def run(p: NDArray[np.float64], q: NDArray[np.float64], distance: float, ratio_pass: NDArray[np.bool_] | None) -> Filtered:
        start = time.perf_counter()
        T, inliers, converged = solve(p, q, distance)
        return Filtered(inliers, T, converged, time.perf_counter() - start, 0.0)

    return run


def _inliers_of(T: NDArray[np.float64], p: NDArray[np.float64], q: NDArray[np.float64], distance: float) -> NDArray[np.bool_]:
    return np.linalg.norm(p @ T[:3, :3].T + T[:3, 3] - q, axis=1) < distance


def _open3d_correspondence_ransac(p: NDArray[np.float64], q: NDArray[np.float64], distance: float) -> tuple[NDArray[np.float64], NDArray[np.bool_], bool]:
    import open3d as o3d

    registration = o3d.pipelines.registration
    o3d.utility.random.seed(0)
    rows = np.arange(len(p), dtype=np.int32)
    outcome = registration.registration_ransac_based_on_correspondence(
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)),
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(q)),
        o3d.utility.Vector2iVector(np.stack([rows, rows], axis=1)),
        distance,
        registration.TransformationEstimationPointToPoint(False),
        3,
        [registration.CorrespondenceCheckerBasedOnEdgeLength(0.9), registration.CorrespondenceCheckerBasedOnDistance(distance)],
        registration.RANSACConvergenceCriteria(1_000_000, 0.999),
    )
    T = np.asarray(outcome.transformation).copy()
    inliers = _inliers_of(T, p, q, distance)
    return T, inliers, int(inliers.sum()) > MIN_INLIERS


def _open3d_fgr_correspondences(p: NDArray[np.float64], q: NDArray[np.float64], distance: float) -> tuple[NDArray[np.float64], NDArray[np.bool_], bool]:
    import open3d as o3d

    registration = o3d.pipelines.registration
    rows = np.arange(len(p), dtype=np.int32)
    outcome = registration.registration_fgr_based_on_correspondence(
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)),
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(q)),
        o3d.utility.Vector2iVector(np.stack([rows, rows], axis=1)),
        registration.FastGlobalRegistrationOption(maximum_correspondence_distance=distance),
    )
    T = np.asarray(outcome.transformation).copy()
    inliers = _inliers_of(T, p, q, distance)
    return T, inliers, int(inliers.sum()) > MIN_INLIERS


def _kiss_matcher_solve(p: NDArray[np.float64], q: NDArray[np.float64], distance: float) -> tuple[NDArray[np.float64], NDArray[np.bool_], bool]:
    """KISS-Matcher's `prune_and_solve` (ROBIN max-clique pruning, then GNC-TLS) on the matches,
    with its noise bounds set from the same inlier distance (its voxel-size parameter)."""
    import kiss_matcher

    matcher = kiss_matcher.KISSMatcher(kiss_matcher.KISSMatcherConfig(distance / SOLVE_DISTANCE_FACTOR))
    solution = matcher.prune_and_solve(p.astype(np.float32), q.astype(np.float32))
    T = np.eye(4)
    T[:3, :3] = np.asarray(solution.rotation, dtype=np.float64)
    T[:3, 3] = np.asarray(solution.translation, dtype=np.float64).reshape(3)
    inliers = _inliers_of(T, p, q, distance)
    return T, inliers, bool(solution.valid) and int(inliers.sum()) > MIN_INLIERS


def _sc2(p: NDArray[np.float64], q: NDArray[np.float64], distance: float) -> tuple[NDArray[np.float64], NDArray[np.bool_], bool]:
    from rmbp_rs.bench.sc2pcr import sc2pcr

    found = sc2pcr(p, q, inlier_distance=distance)
    return found.T_target_source, found.inliers, int(found.inliers.sum()) > MIN_INLIERS


# name -> (runner(points_source, points_target, distance, ratio_pass) -> Filtered, package or None)
CORRESPONDENCE_METHODS: dict[str, tuple[Callable[..., Filtered], str | None]] = {
    # RMBP with units, as a user filtering correspondences would run it (`rmbp filter
    # --rigid-tolerance 0.075 --consensus 0.1`): the absolute rigidity test at 0.75 x the suite's
    # inlier distance (the pipeline's 1.5 voxels for 0.1 m at 5 cm voxels) and the consensus step
    # at the inlier distance every solver here uses. `rmbp-no-consensus` drops the consensus
    # step, `rmbp-relative` is the engine's unit-less default (relative tolerance 0.2),
    # `rmbp-scale-free` scale-free mode (`RMBPConfig.scale_free()`: ranks, then the similarity
    # consensus step, no unit), `rmbp-ranks-only` ranks alone (the paper's evidence).
    "rmbp": (_filter_then_ransac(_rmbp_select(RMBPConfig(), rigid_fraction=0.75, consensus=True)), None),
    "rmbp-no-consensus": (_filter_then_ransac(_rmbp_select(RMBPConfig(), rigid_fraction=0.75)), None),
    "rmbp-relative": (_filter_then_ransac(_rmbp_select(RMBPConfig())), None),
    "rmbp-paper": (_filter_then_ransac(_rmbp_select(paper_rmbp_config())), None),
    "rmbp-authors": (_filter_then_ransac(_rmbp_select(RMBPConfig.authors())), None),
    "rmbp-scale-free": (_filter_then_ransac(_rmbp_select(RMBPConfig.scale_free())), None),
    "rmbp-ranks-only": (_filter_then_ransac(_rmbp_select(RMBPConfig(rigid_tolerance=None))), None),
    "mutual": (_filter_then_ransac(_keep_all), None),
    "ratio": (_filter_then_ransac(_ratio_only), None),
    "engine-ransac": (_solver_keeps(_engine_ransac), None),
    "open3d-ransac-1m": (_solver_keeps(_open3d_correspondence_ransac), "open3d"),
    "open3d-fgr": (_solver_keeps(_open3d_fgr_correspondences), "open3d"),
    "kiss-matcher": (_solver_keeps(_kiss_matcher_solve), "kiss_matcher"),
    "sc2pcr": (_solver_keeps(_sc2), None),
    "teaser": (lambda *args: _teaser_unavailable(), "teaser"),
}
