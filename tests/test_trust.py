"""Registration a user can trust: the absolute rigidity test, the verdict's margin against the
best pose of another basin and its planarity test, and the CLI's outputs (names, permissions)."""

from __future__ import annotations

import dataclasses
import json
import os
import stat

import numpy as np
import pytest

import rmbp_rs
from rmbp_rs import InvalidInputError, RMBPConfig, SolveConfig
from rmbp_rs.cli import main
from rmbp_rs.io import write_match_file
from rmbp_rs.pipeline import _other_basins
from rmbp_rs.stress import match_quality
from test_rmbp import room_matches


def _noisy(inlier_ratio: float, seed: int, sigma: float = 0.02):
    """Stress matches whose true targets carry `sigma` of localisation noise per axis."""
    matches = room_matches(inlier_ratio, seed=seed)
    target = matches.points_target.copy()
    noise = np.random.default_rng(seed + 100).normal(0.0, sigma, size=(int(matches.is_inlier.sum()), 3))
    target[matches.is_inlier] += noise
    return matches.points_source, target, matches.is_inlier


def test_absolute_rigidity_keeps_noisy_true_matches():
    p, q, is_true = _noisy(1 / 16, seed=3)
    relative = match_quality(rmbp_rs.rmbp(p, q).inliers, is_true)
    absolute = match_quality(rmbp_rs.rmbp(p, q, config=RMBPConfig(rigid_distance=0.075)).inliers, is_true)
    assert absolute.inlier_recall > relative.inlier_recall, (absolute, relative)
    assert absolute.inlier_precision >= 0.95 and absolute.inlier_recall >= 0.8, absolute  # 0.99 / 0.82 here


def test_absolute_rigidity_is_invariant_to_rigid_motion_of_a_cloud():
    p, q, _ = _noisy(1 / 8, seed=4)
    config = RMBPConfig(rigid_distance=0.075)
    from rmbp_rs.demo import rotation_about

    R = rotation_about(np.array([1.0, -0.4, 0.3]), 70.0)
    moved = q @ R.T + np.array([3.0, -1.0, 0.5])
    a, b = rmbp_rs.rmbp(p, q, config=config), rmbp_rs.rmbp(p, moved, config=config)
    # Ranks and distances are the same up to rounding; the beliefs barely move.
    assert np.abs(a.belief - b.belief).max() < 1e-6


@pytest.mark.parametrize("value", [0.0, -0.1, float("nan"), float("inf"), True])
def test_rigid_distance_is_validated(value):
    with pytest.raises(InvalidInputError, match="rigid_distance"):
        RMBPConfig(rigid_distance=value)


def test_other_basins_is_the_rms_displacement(rng):
    keypoints = rng.uniform(-1, 1, size=(200, 3)) * [2.0, 1.0, 0.5] + [1.0, 2.0, 3.0]
    from rmbp_rs.demo import rotation_about

    hypotheses = np.tile(np.eye(4), (6, 1, 1))
    for h in range(1, 6):
        hypotheses[h, :3, :3] = rotation_about(rng.normal(size=3), 3.0 * h)
        hypotheses[h, :3, 3] = rng.normal(scale=0.05 * h, size=3)
    moved = np.einsum("hij,nj->hni", hypotheses[:, :3, :3], keypoints) + hypotheses[:, None, :3, 3]
    rms = np.sqrt(np.mean(np.sum((moved - moved[2]) ** 2, axis=2), axis=1))
    for distance in (0.05, 0.2, 0.5):
        np.testing.assert_array_equal(_other_basins(hypotheses, 2, keypoints, distance), rms > distance)


@pytest.mark.parametrize("value", [-0.1, 1.01, 2, True, "0.3"])
def test_min_margin_is_validated(value):
    with pytest.raises(InvalidInputError, match="min_margin"):
        SolveConfig(min_margin=value)


def test_runner_up_is_the_best_fitting_pose_of_another_basin(demo_pair):
    from rmbp_rs.pipeline import SolveResult, _runner_up

    src, ref, T_truth = demo_pair
    keypoints_source, keypoints_target = src[::20], ref[::20]
    near, far, weak = T_truth.copy(), T_truth.copy(), T_truth.copy()
    near[:3, 3] += [0.02, 0.0, 0.0]  # same basin as the truth (2 cm away)
    far[:3, 3] += [0.6, 0.0, 0.0]  # another basin (60 cm away)
    weak[:3, 3] += [0.0, 0.8, 0.0]  # another basin, but too little support to count
    first = SolveResult(
        T_target_source=T_truth, inliers=np.zeros(0, dtype=bool), iterations=1, max_correspondence_distance=0.075,
        hypotheses=np.stack([T_truth, near, far, weak]), hypothesis_support=np.array([300, 280, 40, 5]),
    )
    parameters: dict = {}
    common = dict(distance=0.075, basin_distance=0.3, min_support=20, chosen_support=300, rival_support_ratio=0.1)
    margin, T_runner_up = _runner_up(T_truth, first, keypoints_source, keypoints_target, **common, parameters=parameters)
    fitness, _ = rmbp_rs.pipeline.keypoint_fitness(keypoints_source, keypoints_target, np.stack([T_truth, far]), max_correspondence_distance=0.075)
    np.testing.assert_array_equal(T_runner_up, far)
    assert margin == pytest.approx((fitness[0] - fitness[1]) / fitness[0]) and 0.0 < margin < 1.0
    assert parameters["runner_up_keypoint_fitness"] == pytest.approx(fitness[1])
    # No other basin with support: margin 1, no runner-up.
    alone = SolveResult(
        T_target_source=T_truth, inliers=np.zeros(0, dtype=bool), iterations=1, max_correspondence_distance=0.075,
        hypotheses=np.stack([T_truth, near, weak]), hypothesis_support=np.array([300, 280, 5]),
    )
    assert _runner_up(T_truth, alone, keypoints_source, keypoints_target, **common, parameters={}) == (1.0, None)
    # A rival with too little support next to the chosen pose's does not compete either.
    common["rival_support_ratio"] = 0.5
    assert _runner_up(T_truth, first, keypoints_source, keypoints_target, **common, parameters={}) == (1.0, None)


def test_margin_below_min_margin_is_an_honest_failure(demo_pair):
    src, ref, _ = demo_pair
    result = rmbp_rs.register(src, ref, config=rmbp_rs.RegistrationConfig(solve=SolveConfig(min_margin=None)))
    assert result.converged and result.margin is not None
    # With min_margin above the measured margin (capped at 0.999: a margin of 1 means no rival
    # at all) the same pose is reported as a failure only when a rival exists.
    strict = rmbp_rs.register(src, ref, config=rmbp_rs.RegistrationConfig(solve=SolveConfig(min_margin=0.999)))
    assert strict.converged == (result.margin >= 0.999)
    np.testing.assert_allclose(strict.T_target_source, result.T_target_source)
    if not strict.converged:
        assert "does not single out one pose" in strict.reason and "min_margin = 0.999" in strict.reason


def test_a_clear_pair_passes_the_margin_test(demo_pair):
    src, ref, _ = demo_pair
    result = rmbp_rs.register(src, ref)
    assert SolveConfig().min_margin == 0.5
    assert result.converged and result.margin is not None and result.margin >= 0.5


def test_thickness_is_the_spread_out_of_the_best_plane(rng):
    from rmbp_rs.pipeline.registration import _thickness
    from rmbp_rs.demo import rotation_about

    # A tilted 2 m x 1 m sheet with 1 cm of normal noise: thickness 0.01 whatever its pose.
    sheet = np.column_stack([rng.uniform(0, 2, 4000), rng.uniform(0, 1, 4000), rng.normal(0, 0.01, 4000)])
    R = rotation_about(np.array([0.3, 1.0, -0.2]), 40.0)
    assert _thickness(sheet @ R.T + [5.0, -2.0, 1.0]) == pytest.approx(0.01, rel=0.05)
    box = rng.uniform(-0.5, 0.5, size=(4000, 3)) * [4.0, 2.0, 1.0]
    assert _thickness(box) == pytest.approx(1 / np.sqrt(12), rel=0.05)
    assert _thickness(box[:3]) == 0.0


@pytest.mark.parametrize("value", [-0.1, float("nan"), float("inf"), True, "0.5"])
def test_min_thickness_factor_is_validated(value):
    with pytest.raises(InvalidInputError, match="min_thickness_factor"):
        SolveConfig(min_thickness_factor=value)


def test_planar_support_is_an_honest_failure(demo_pair):
    src, ref, _ = demo_pair
    result = rmbp_rs.register(src, ref)
    voxel = rmbp_rs.RegistrationConfig().downsample.voxel_size
    assert SolveConfig().min_thickness_factor == 0.5
    # The demo pair's support spans the room, far more than half a voxel out of any plane.
    assert result.converged and result.parameters["support_thickness"] >= 0.5 * voxel
    # A floor the support does not reach: the same pose, reported as a failure with the reason.
    factor = 2 * result.parameters["support_thickness"] / voxel
    strict = rmbp_rs.register(src, ref, config=rmbp_rs.RegistrationConfig(solve=SolveConfig(min_thickness_factor=factor)))
    assert not strict.converged and "lie on one plane" in strict.reason and f"{factor:g} x" in strict.reason
    np.testing.assert_allclose(strict.T_target_source, result.T_target_source)


def test_filter_rigid_tolerance_and_scale_free(tmp_path, capsys):
    p, q, _ = _noisy(1 / 8, seed=2)
    path = tmp_path / "m.txt"
    write_match_file(path, p, q, np.full(len(p), 0.5))
    assert main(["filter", str(path), "-o", str(tmp_path / "a.txt"), "--rigid-tolerance", "0.075", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    # The JSON names the test in effect: the absolute one, with the relative one off.
    assert summary["rigid_distance"] == 0.075 and summary["rigid_tolerance"] is None
    expected = rmbp_rs.rmbp(p, q, np.full(len(p), 0.5), config=RMBPConfig(rigid_distance=0.075))
    assert summary["num_kept"] == int(expected.inliers.sum())
    assert main(["filter", str(path), "-o", str(tmp_path / "b.txt"), "--scale-free", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["rigid_distance"] is None and summary["rigid_tolerance"] is None and summary["similarity_consensus"]
    expected = rmbp_rs.rmbp(p, q, np.full(len(p), 0.5), config=RMBPConfig.scale_free())
    assert summary["num_kept"] == int(expected.inliers.sum())
    np.testing.assert_array_equal(np.array(summary["similarity"]), expected.similarity)
    assert main(["filter", str(path), "-o", str(tmp_path / "c.txt"), "--ranks-only", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["rigid_distance"] is None and summary["rigid_tolerance"] is None and not summary["similarity_consensus"]
    expected = rmbp_rs.rmbp(p, q, np.full(len(p), 0.5), config=RMBPConfig(rigid_tolerance=None))
    assert summary["num_kept"] == int(expected.inliers.sum())
    assert main(["filter", str(path), "--rigid-tolerance", "-1"]) == 2
    assert "rigid_distance" in capsys.readouterr().err
    assert main(["filter", str(path), "--rigid-tolerance", "0.1", "--scale-free"]) == 2
    assert main(["filter", str(path), "--consensus", "0.1", "--scale-free"]) == 2
    assert "--consensus" in capsys.readouterr().err
    assert main(["filter", str(path), "--ranks-only", "--scale-free"]) == 2
    assert "--ranks-only" in capsys.readouterr().err


def test_similarity_consensus_is_checked():
    with pytest.raises(InvalidInputError, match="consensus_distance.*similarity_consensus"):
        RMBPConfig(similarity_consensus=True, consensus_distance=0.1)
    with pytest.raises(InvalidInputError, match="similarity_consensus"):
        RMBPConfig(similarity_consensus=1)
    with pytest.raises(InvalidInputError, match="similarity_consensus"):
        dataclasses.replace(RMBPConfig.authors(), similarity_consensus=True)


def test_register_cli_sets_and_checks_the_verdict_tests(tmp_path, demo_pair, capsys):
    src, ref, _ = demo_pair
    np.savetxt(tmp_path / "src.xyz", src[::4])
    np.savetxt(tmp_path / "ref.xyz", ref[::4])
    paths = [str(tmp_path / "src.xyz"), str(tmp_path / "ref.xyz")]
    assert main(["register", *paths, "--json", "-", "--min-margin", "none", "--min-thickness", "none"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["converged"] and summary["config"]["solve"]["min_margin"] is None
    assert summary["config"]["solve"]["min_thickness_factor"] is None
    # A thickness floor the support cannot reach: exit status 1, the reason names the test.
    assert main(["register", *paths, "--json", "-", "--min-thickness", "1000"]) == 1
    summary = json.loads(capsys.readouterr().out)
    assert not summary["converged"] and "lie on one plane" in summary["reason"]
    assert main(["register", *paths, "--min-thickness", "-1"]) == 2
    assert "min_thickness_factor" in capsys.readouterr().err
    # Bare clouds: the free-space test has no views to read; its option is still checked.
    assert main(["register", *paths, "--json", "-", "--max-free-space", "none"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["config"]["solve"]["max_free_space"] is None and summary["parameters"]["free_space_violation"] is None
    assert main(["register", *paths, "--max-free-space", "2"]) == 2
    assert "max_free_space" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["register", *paths, "--min-margin", "half"])


def test_written_files_get_the_umask_permissions(tmp_path, demo_pair):
    src, ref, _ = demo_pair
    np.savetxt(tmp_path / "src.xyz", src[::4])
    np.savetxt(tmp_path / "ref.xyz", ref[::4])
    previous = os.umask(0o022)
    try:
        status = main(
            ["register", str(tmp_path / "src.xyz"), str(tmp_path / "ref.xyz"), "--png", str(tmp_path / "out.png"),
             "--json", str(tmp_path / "out.json"), "--quiet"]
        )
    finally:
        os.umask(previous)
    assert status in (0, 1)
    for name in ("out.png", "out.json"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o644, name


def test_consensus_step_keeps_the_true_matches_of_one_pose():
    p, q, is_true = _noisy(1 / 32, seed=6)
    plain = match_quality(rmbp_rs.rmbp(p, q, config=RMBPConfig(rigid_distance=0.075)).inliers, is_true)
    config = RMBPConfig(rigid_distance=0.075, consensus_distance=0.1)
    result = rmbp_rs.rmbp(p, q, config=config)
    consensus = match_quality(result.inliers, is_true)
    assert consensus.inlier_recall > plain.inlier_recall and consensus.inlier_recall >= 0.95, (consensus, plain)
    assert consensus.inlier_precision >= 0.9, consensus
    # Beliefs are RMBP's own; only the kept set changes. Deterministic.
    np.testing.assert_array_equal(result.belief, rmbp_rs.rmbp(p, q, config=RMBPConfig(rigid_distance=0.075)).belief)
    np.testing.assert_array_equal(result.inliers, rmbp_rs.rmbp(p, q, config=config).inliers)


@pytest.mark.parametrize("value", [0.0, -1.0, float("nan")])
def test_consensus_distance_is_validated(value):
    with pytest.raises(InvalidInputError, match="consensus_distance"):
        RMBPConfig(consensus_distance=value)


def test_filter_consensus_flag(tmp_path, capsys):
    p, q, _ = _noisy(1 / 8, seed=2)
    path = tmp_path / "m.txt"
    write_match_file(path, p, q, np.full(len(p), 0.5))
    assert main(["filter", str(path), "-o", str(tmp_path / "c.txt"), "--rigid-tolerance", "0.075", "--consensus", "0.1", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    expected = rmbp_rs.rmbp(p, q, np.full(len(p), 0.5), config=RMBPConfig(rigid_distance=0.075, consensus_distance=0.1))
    assert summary["consensus_distance"] == 0.1 and summary["num_kept"] == int(expected.inliers.sum())
    assert main(["filter", str(path), "--preset", "authors", "--consensus", "0.1"]) == 2


def _kitchen_fragments():
    from conftest import require_data
    from rmbp_rs.fragments import build_fragment, fragment_ground_truth

    data = require_data("7scenes-redkitchen")
    source = build_fragment(data, (650, 700))
    target = build_fragment(data, (600, 650))
    return source, target, fragment_ground_truth(target, source)


def test_free_space_violation_separates_the_true_pose_from_wrong_ones():
    # Real Kinect fragments: under the truth nearly every projection lies on or behind the other
    # fragment's measured surfaces; turning or shifting the pose puts many in front of them.
    from rmbp_rs.demo import rotation_about
    from rmbp_rs.pipeline.visibility import free_space_violation

    source, target, truth = _kitchen_fragments()
    points_source, points_target = np.asarray(source.points)[::20], np.asarray(target.points)[::20]
    right, projections = free_space_violation(points_source, source, points_target, target, truth, tolerance=0.1)
    assert right < 0.05 and projections > 10_000, (right, projections)  # 0.021 of 31,162 here
    centre = points_target.mean(axis=0)
    for degrees in (30, 180):
        turn = np.eye(4)
        turn[:3, :3] = rotation_about(np.array([0.0, 1.0, 0.0]), degrees)
        turn[:3, 3] = centre - turn[:3, :3] @ centre
        wrong, _ = free_space_violation(points_source, source, points_target, target, turn @ truth, tolerance=0.1)
        assert wrong > 0.2, (degrees, wrong)  # 0.31 and 0.35 here
    towards = np.eye(4)
    towards[2, 3] = -0.5  # half a metre towards the target's first camera
    wrong, _ = free_space_violation(points_source, source, points_target, target, towards @ truth, tolerance=0.1)
    assert wrong > 0.5, wrong  # 0.79 here


def test_register_reports_and_applies_the_free_space_test():
    from rmbp_rs.pipeline import RegistrationConfig, register

    source, target, _ = _kitchen_fragments()
    result = register(source, target)
    violation = result.parameters["free_space_violation"]
    assert result.converged and 0 < violation < 0.05, (result.reason, violation)
    assert result.parameters["free_space_projections"] > 1000
    # A bound below the measured fraction: the same pose, now reported as not converged.
    strict = register(source, target, config=RegistrationConfig(solve=SolveConfig(max_free_space=violation / 2)))
    assert not strict.converged and "in front of the measured surface" in strict.reason
    np.testing.assert_array_equal(strict.T_target_source, result.T_target_source)
    off = register(source, target, config=RegistrationConfig(solve=SolveConfig(max_free_space=None)))
    assert off.converged and off.parameters["free_space_violation"] == violation
    # Bare clouds have no views: no test, and the figure says so.
    bare = register(np.asarray(source.points), np.asarray(target.points))
    assert bare.parameters["free_space_violation"] is None


@pytest.mark.parametrize(
    "field, value",
    [("max_free_space", -0.1), ("max_free_space", 1.5), ("max_free_space", float("nan")), ("max_free_space", True),
     ("free_space_tolerance_factor", 0.0), ("free_space_frames", 0), ("free_space_frames", 2.5)],
)  # fmt: skip
def test_free_space_settings_are_checked(field, value):
    with pytest.raises(InvalidInputError, match=field):
        SolveConfig(**{field: value})


def test_free_space_test_with_unreadable_frames_names_the_side(tmp_path):
    from rmbp_rs.pipeline import register

    source, target, _ = _kitchen_fragments()
    moved = dataclasses.replace(target, sequence_dir=tmp_path)  # no frames there
    with pytest.raises(InvalidInputError, match="target: the fragment's depth frames cannot be read"):
        register(source, moved)


def test_a_rival_through_the_free_space_is_no_rival():
    # 7-Scenes 950->650 (10-30% overlap): RANSAC's runner-up of another basin fits the keypoints
    # almost as well (margin 0.32 < 0.5) but puts 44% of the projections in observed free space.
    # It is dismissed, so the right pose converges; without the free-space test the margin test
    # gives the right pose up.
    from conftest import require_data
    from rmbp_rs.fragments import build_fragment, fragment_ground_truth
    from rmbp_rs.pipeline import RegistrationConfig, register
    from rmbp_rs.stress import pose_errors

    data = require_data("7scenes-redkitchen")
    source, target = build_fragment(data, (950, 1000)), build_fragment(data, (650, 700))
    result = register(source, target)
    rotation, translation = pose_errors(result.T_target_source, fragment_ground_truth(target, source))
    assert result.converged and rotation < 10 and translation < 0.3, (result.reason, rotation, translation)
    assert result.margin < SolveConfig().min_margin
    assert result.parameters["runner_up_free_space_violation"] > SolveConfig().max_free_space
    blind = register(source, target, config=RegistrationConfig(solve=SolveConfig(max_free_space=None)))
    assert not blind.converged and "does not single out one pose" in blind.reason


def test_pipeline_filter_keeps_the_unit_free_consensus_of_a_scale_free_config():
    # The pipeline adds its metric consensus step (consensus_factor x voxel) only to a config
    # without one; RMBPConfig.scale_free() has the unit-free step, and the two cannot be combined.
    from rmbp_rs.pipeline import FilterConfig, filter_matches

    p, q, is_true = _noisy(1 / 8, seed=3)
    rows = np.arange(len(p))
    matches = rmbp_rs.PutativeMatches(pairs=np.stack([rows, rows], axis=1), distances=np.zeros(len(p), dtype=np.float32))
    config = FilterConfig(rmbp=RMBPConfig.scale_free(), consensus_factor=1.5)
    kept = filter_matches(p, q, matches, config, voxel_size=0.05).kept
    expected = rmbp_rs.rmbp(p, q, config=RMBPConfig.scale_free()).inliers
    np.testing.assert_array_equal(kept, expected)
    assert match_quality(kept, is_true).inlier_recall > 0.9


def test_the_planarity_test_does_not_depend_on_which_cloud_is_the_source():
    # 7-Scenes 650->900 as bare clouds (13% overlap, no views, so no free-space test): RANSAC's
    # pose is 177 degrees off and its support, each source keypoint's nearest target descriptor,
    # gathers a few stray matches off the floor it lays onto a floor (4 cm thick); read from the
    # target (each target keypoint's nearest source descriptor) the same pose rests on one plane
    # (under 1 cm). Both directions must come back not converged, for the same reason.
    from conftest import require_data
    from rmbp_rs.fragments import build_fragment, fragment_ground_truth
    from rmbp_rs.pipeline import register
    from rmbp_rs.stress import pose_errors

    data = require_data("7scenes-redkitchen")
    first, second = build_fragment(data, (650, 700)), build_fragment(data, (900, 950))
    voxel = rmbp_rs.RegistrationConfig().downsample.voxel_size
    # The margin test's rivals from the source only: read from the target too, the margin test
    # fails this pose first (margin 0.14), and this test is about the planarity test.
    config = rmbp_rs.RegistrationConfig(solve=SolveConfig(rivals_both_ways=False))
    for source, target in ((first, second), (second, first)):
        result = register(np.asarray(source.points), np.asarray(target.points), config=config)
        rotation, _ = pose_errors(result.T_target_source, fragment_ground_truth(target, source))
        assert rotation > 90, rotation  # the wrong pose, found both ways
        each = (result.parameters["support_thickness_source_to_target"], result.parameters["support_thickness_target_to_source"])
        assert max(each) > 0.5 * voxel > min(each) == result.parameters["support_thickness"], each
        assert not result.converged and "lie on one plane" in result.reason, result.reason


def test_the_margin_test_looks_for_rivals_from_the_target_too():
    # 7-Scenes 600->800 as bare clouds (14% overlap): RANSAC from the source finds a pose 91 deg
    # off and no rival of another basin as well supported (margin 1.0); RANSAC on each target
    # keypoint's nearest source descriptor finds one (margin about 0.11). The verdict reads both.
    from conftest import require_data
    from rmbp_rs.fragments import build_fragment, fragment_ground_truth
    from rmbp_rs.pipeline import RegistrationConfig, register
    from rmbp_rs.stress import pose_errors

    data = require_data("7scenes-redkitchen")
    source, target = build_fragment(data, (600, 650)), build_fragment(data, (800, 850))
    result = register(np.asarray(source.points), np.asarray(target.points))
    rotation, _ = pose_errors(result.T_target_source, fragment_ground_truth(target, source))
    assert rotation > 45, rotation  # the wrong pose
    p = result.parameters
    assert p["margin_source_to_target"] >= SolveConfig().min_margin > p["margin_target_to_source"] == result.margin, p
    assert p["margin_direction"] == "target_to_source" and result.T_runner_up is not None
    assert not result.converged and "read from the target" in result.reason, result.reason
    one_way = register(np.asarray(source.points), np.asarray(target.points), config=RegistrationConfig(solve=SolveConfig(rivals_both_ways=False)))
    assert "margin_target_to_source" not in one_way.parameters and one_way.margin == p["margin_source_to_target"]
    # A right pose keeps its verdict: no rival either way.
    right = register(np.asarray(build_fragment(data, (650, 700)).points), np.asarray(source.points))
    assert right.converged and right.parameters["margin_target_to_source"] >= SolveConfig().min_margin, right.parameters
    with pytest.raises(InvalidInputError, match="rivals_both_ways"):
        SolveConfig(rivals_both_ways="yes")
