"""`register(source, target)`: the whole pipeline, one step after another."""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import replace
from typing import Any, Iterator, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rmbp_rs._core import InvalidInputError
from rmbp_rs._validate import as_float_matrix
from rmbp_rs.pipeline.clouds import CloudLike, detect_keypoints, downsample, load_cloud
from rmbp_rs.pipeline.config import RegistrationConfig
from rmbp_rs.pipeline.descriptors import DescriptorExtractor, compute_descriptor_sets
from rmbp_rs.pipeline.matching import filter_matches, match, unite_matches
from rmbp_rs.pipeline.multiview import has_views, require_views
from rmbp_rs.pipeline.refinement import _evaluate, refine
from rmbp_rs.pipeline.results import RegistrationResult, SolveResult
from rmbp_rs.pipeline.solver import _rows_in, _runner_up, keypoint_fitness, solve
from rmbp_rs.pipeline.visibility import free_space_violation

__all__ = ["register"]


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
    descriptors: tuple[ArrayLike | Sequence[ArrayLike], ArrayLike | Sequence[ArrayLike]] | None = None,
    extractor: DescriptorExtractor | None = None,
) -> RegistrationResult:
    """Registers `source` into `target`'s frame: returns `T_target_source` and the evidence.

    `source`, `target`: see `load_cloud`. `keypoints=(kp_source, kp_target)` ((K, 3) points in
    each cloud's frame) replaces keypoint detection; with `descriptors=(desc_source,
    desc_target)` ((K, D) rows matching those keypoints) the descriptor stage is skipped too, so
    any external descriptor plugs in; a list of arrays per side is several descriptors whose
    putative matches are united (`unite_matches`). `extractor` replaces the one registered for
    `config.descriptors.kind`. With `kind="mvdesc"` (or `"mvdesc+fpfh"`) both clouds must be
    Fragments (or carry their RGB-D views the same way).

    Weak evidence is a result, not an exception: fewer than `config.solve.min_inliers` inliers
    gives `converged=False` with a `reason`. Bad input raises `InvalidInputError`.
    """
    if not isinstance(config, RegistrationConfig):
        raise InvalidInputError(f"config: expected a RegistrationConfig, got {type(config).__name__}")
    if descriptors is not None and keypoints is None:
        raise InvalidInputError("keypoints: required with descriptors (row i of each descriptor array describes keypoint i)")
    if descriptors is None and extractor is None and "mvdesc" in config.descriptors.kinds:
        # Both sides before any work: describing the source takes seconds, only to fail on the target.
        require_views(source, "source")
        require_views(target, "target")
    voxel = config.downsample.voxel_size
    timings: dict[str, float] = {}
    start = time.perf_counter()

    with _timed(timings, "load"):
        cloud_source = load_cloud(source, name="source")
        cloud_target = load_cloud(target, name="target")

    # 1. Downsample: the voxel grid fixes the scale of every radius below.
    with _timed(timings, "downsample"):
        down_source = downsample(cloud_source, config.downsample, name="source")
        down_target = downsample(cloud_target, config.downsample, name="target")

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

    # 3. Descriptors, one row per keypoint: one array per descriptor kind (two for "mvdesc+fpfh").
    descriptor_report: dict[str, Any] = {}
    with _timed(timings, "descriptors"):
        if descriptors is None:
            sets_source = compute_descriptor_sets(
                down_source, rows_source, config.descriptors, voxel_size=voxel, extractor=extractor, side="source",
                original=source, report=descriptor_report,
            )  # fmt: skip
            sets_target = compute_descriptor_sets(
                down_target, rows_target, config.descriptors, voxel_size=voxel, extractor=extractor, side="target",
                original=target, report=descriptor_report,
            )  # fmt: skip
        else:
            given_desc_source, given_desc_target = _pair("descriptors", descriptors)
            sets_source = _descriptor_sets("desc_source", given_desc_source, len(keypoints_source))
            sets_target = _descriptor_sets("desc_target", given_desc_target, len(keypoints_target))
            if len(sets_source) != len(sets_target):
                raise InvalidInputError(
                    f"descriptors: {len(sets_source)} descriptor arrays for the source but {len(sets_target)} for the target"
                )

    # 4. Putative matches: nearest neighbours in descriptor space, united over the descriptor
    # sets (and, for the solver's consensus, every source keypoint's nearest target, see
    # SolveConfig.consensus).
    solve_config = config.solve
    on_nearest = solve_config.method == "ransac" and solve_config.consensus == "nearest"
    with _timed(timings, "match"):
        pairs_of_sets = list(zip(sets_source, sets_target))
        matches = unite_matches([match(s, t, config.match, mutual=config.mutual) for s, t in pairs_of_sets])
        nearest = (
            unite_matches([match(s, t, config.match, mutual=False) for s, t in pairs_of_sets])
            if on_nearest and config.mutual
            else matches
        )
        # The same consensus set seen from the target (each target keypoint's nearest source
        # descriptor, rows [target, source]): the verdict's planarity test reads the support of
        # both, so that it does not depend on which cloud is called the source.
        nearest_reverse = unite_matches([match(t, s, config.match, mutual=False) for s, t in pairs_of_sets]) if on_nearest else None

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
        "descriptor_kind": config.descriptors.kind if descriptors is None else f"{len(sets_source)} given",
        **descriptor_report,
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
    support_reverse: NDArray[np.float64] | None = None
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
            support_source = pool_source[residual_pool < distance]
            if nearest_reverse is not None:
                reverse = nearest_reverse.pairs
                residual_reverse = np.linalg.norm(
                    keypoints_source[reverse[:, 1]] @ T_chosen[:3, :3].T + T_chosen[:3, 3] - keypoints_target[reverse[:, 0]], axis=1
                )
                support_reverse = keypoints_target[reverse[residual_reverse < distance, 0]]
                # A second RANSAC, from the target: only where a margin test will read it.
                if solve_config.rivals_both_ways and solve_config.min_margin is not None and margin is not None:
                    margin, T_runner_up = _runner_up_from_the_target(
                        T_chosen, margin, T_runner_up, nearest_reverse.pairs, kept_pairs, keypoints_source, keypoints_target,
                        solve_config, distance=distance, voxel=voxel, min_inliers=min_inliers,
                        chosen_support=int(np.count_nonzero(residual_reverse < distance)), parameters=parameters,
                    )  # fmt: skip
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
            support_source = keypoints_source[kept_pairs[solved.inliers, 0]]
        T_target_source = solved.T_target_source
        fitness, inlier_rmse = _evaluate(down_source, down_target, T_target_source, distance)
    converged = solved.num_inliers >= min_inliers
    reason = None
    views = has_views(source) and has_views(target)
    ambiguous = converged and margin is not None and solve_config.min_margin is not None and margin < solve_config.min_margin
    if ambiguous and views and solve_config.max_free_space is not None and T_runner_up is not None:
        # A rival counts only if it is physically possible: one that puts a cloud through the
        # other's observed free space is no alternative explanation of the data.
        rival_violation, _ = _free_space(source, target, down_source, down_target, T_runner_up, solve_config, voxel)
        parameters["runner_up_free_space_violation"] = rival_violation
        ambiguous = rival_violation <= solve_config.max_free_space
    if ambiguous:
        converged = False
        from_target = parameters.get("margin_direction") == "target_to_source"
        chosen_fitness = parameters["chosen_keypoint_fitness_target_to_source" if from_target else "chosen_keypoint_fitness"]
        reason = (
            f"the evidence does not single out one pose: "
            + ("read from the target (RANSAC on each target keypoint's nearest source descriptor), " if from_target else "")
            + f"the best pose's keypoint fitness {chosen_fitness:.3f} beats the best pose of another basin "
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
    # Either direction's support may be the planar one: the consensus set is each source
    # keypoint's nearest target descriptor, which is not the same set read the other way, and a
    # wrong pose that lays a floor onto a floor can gather a few stray matches off the plane on
    # one side only (7scenes-redkitchen 650->900: 3.97 cm thick forward, 0.59 cm backward).
    thickness, support_size = _thickness(support_source), len(support_source)
    parameters["support_thickness_source_to_target"] = thickness
    if support_reverse is not None:
        thickness_reverse = _thickness(support_reverse)
        parameters["support_thickness_target_to_source"] = thickness_reverse
        parameters["num_support_target_to_source"] = len(support_reverse)
        if thickness_reverse < thickness:
            thickness, support_size = thickness_reverse, len(support_reverse)
    parameters["support_thickness"] = thickness
    if converged and solve_config.min_thickness_factor is not None and thickness < solve_config.min_thickness_factor * voxel:
        converged = False
        reason = (
            f"the {support_size} matches that agree with the best pose lie on one plane: they extend "
            f"{thickness:.4g} out of it, less than min_thickness_factor x voxel = "
            f"{solve_config.min_thickness_factor:g} x {voxel:g}; a planar support does not fix the pose"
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

    # 8. The free-space test, where both inputs carry their RGB-D views (pipeline/visibility.py).
    parameters["free_space_violation"] = None
    if views:
        with _timed(timings, "free_space"):
            violation, projections = _free_space(source, target, down_source, down_target, T_target_source, solve_config, voxel)
        parameters["free_space_violation"] = violation
        parameters["free_space_projections"] = projections
        if converged and solve_config.max_free_space is not None and violation > solve_config.max_free_space:
            converged = False
            reason = (
                f"the pose puts {violation:.1%} of one cloud's projections into the other's depth frames in front "
                f"of the measured surface (in space the camera saw empty; {projections} projections), above "
                f"max_free_space = {solve_config.max_free_space:g}"
            )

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


def _descriptor_sets(name: str, given: Any, rows: int) -> list[NDArray[np.float32]]:
    """`given` (one (K, D) array, or a list of them) as float32 arrays of `rows` rows each."""
    # A list of 2-D arrays is several descriptor sets; anything else (an array, nested lists of
    # numbers) is one.
    several = isinstance(given, (list, tuple)) and len(given) > 0 and all(np.ndim(item) == 2 for item in given)
    arrays = list(given) if several else [given]
    out = []
    for number, array in enumerate(arrays):
        label = name if len(arrays) == 1 else f"{name}[{number}]"
        desc = as_float_matrix(label, array, dtype=np.float32)
        if len(desc) != rows:
            raise InvalidInputError(f"{label}: expected {rows} rows like the keypoints, got shape {desc.shape}")
        out.append(desc)
    return out


def _runner_up_from_the_target(
    T_chosen: NDArray[np.float64],
    margin: float,
    T_runner_up: NDArray[np.float64] | None,
    reverse: NDArray[np.int64],
    kept_pairs: NDArray[np.int64],
    keypoints_source: NDArray[np.float64],
    keypoints_target: NDArray[np.float64],
    solve_config: Any,
    *,
    distance: float,
    voxel: float,
    min_inliers: int,
    chosen_support: int,
    parameters: dict[str, Any],
) -> tuple[float, NDArray[np.float64] | None]:
    """The margin test's rivals searched from the target too: RANSAC on the reverse consensus set
    (each target keypoint's nearest source descriptor), its hypotheses judged in the target's
    terms (support in that set, keypoint fitness of the target keypoints); the smaller margin
    and its runner-up win."""
    pool_target, pool_source = keypoints_target[reverse[:, 0]], keypoints_source[reverse[:, 1]]
    weights = np.full(len(reverse), solve_config.unkept_weight)
    rows = _rows_in(reverse, kept_pairs[:, ::-1], len(keypoints_target))
    weights[rows[rows >= 0]] = 1.0
    back = solve(pool_target, pool_source, solve_config, max_correspondence_distance=distance, sampling_weights=weights)
    seen: dict[str, Any] = {}
    if not len(back.hypotheses):
        parameters["margin_direction"] = "source_to_target"
        return margin, T_runner_up
    margin_back, rival_back = _runner_up(
        np.linalg.inv(T_chosen), back, keypoints_target, keypoints_source, distance=distance,
        basin_distance=solve_config.basin_factor * voxel, min_support=min_inliers, chosen_support=chosen_support,
        rival_support_ratio=solve_config.rival_support_ratio, parameters=seen,
    )  # fmt: skip
    parameters["margin_source_to_target"] = margin
    parameters["margin_target_to_source"] = margin_back
    parameters["num_runner_up_candidates_target_to_source"] = seen.get("num_runner_up_candidates")
    parameters["chosen_keypoint_fitness_target_to_source"] = seen.get("chosen_keypoint_fitness")
    if margin_back < margin and rival_back is not None:
        parameters["margin_direction"] = "target_to_source"
        parameters["runner_up_keypoint_fitness"] = seen["runner_up_keypoint_fitness"]
        parameters["runner_up_support"] = seen.get("runner_up_support")
        return margin_back, np.linalg.inv(rival_back)
    parameters["margin_direction"] = "source_to_target"
    return margin, T_runner_up


def _free_space(
    source: Any, target: Any, down_source: Any, down_target: Any, T_target_source: NDArray[np.float64], solve_config: Any, voxel: float
) -> tuple[float, int]:
    """`free_space_violation` of a pose on the downsampled clouds, with the solve config's settings."""
    return free_space_violation(
        np.asarray(down_source.points), source, np.asarray(down_target.points), target, T_target_source,
        tolerance=solve_config.free_space_tolerance_factor * voxel, num_frames=solve_config.free_space_frames,
    )  # fmt: skip


def _thickness(points: NDArray[np.float64]) -> float:
    """How far `points` (N, 3) extend out of their best-fitting plane: the standard deviation
    along their covariance's smallest axis (0 below 4 points, which always lie on a plane)."""
    if len(points) < 4:
        return 0.0
    centred = points - points.mean(axis=0)
    smallest = float(np.linalg.eigvalsh(centred.T @ centred / len(points))[0])
    return float(np.sqrt(max(smallest, 0.0)))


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
