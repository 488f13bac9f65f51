"""RMBP through the Python API: small inputs, priors, determinism, duplicates and bad input."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

import rmbp_rs
from rmbp_rs.demo import rotation_about, synthetic_room
from rmbp_rs.stress import match_quality, stress_matches, transform_points


def room_matches(inlier_ratio, seed=0):
    room = synthetic_room(seed, density=800.0)
    T = np.eye(4)
    T[:3, :3] = rotation_about(np.array([0.0, 1.0, 1.0]), 40.0)
    T[:3, 3] = [0.3, 0.2, -0.1]
    return stress_matches(room, transform_points(T, room), T, inlier_ratio=inlier_ratio, seed=seed)


def test_keeps_true_matches_on_generated_scene():
    matches = room_matches(1 / 16)
    result = rmbp_rs.rmbp(matches.points_source, matches.points_target)
    quality = match_quality(result.inliers, matches.is_inlier)
    assert quality.inlier_precision >= 0.9 and quality.inlier_recall >= 0.8, quality
    assert result.belief.shape == (len(matches.is_inlier),) and result.belief.dtype == np.float64
    assert ((result.belief >= 0) & (result.belief <= 1)).all()
    assert result.num_compatible > 0 and result.num_incompatible > 0
    assert result.lambda_ > 1.0 and result.iterations >= 1


def test_result_is_deterministic():
    matches = room_matches(1 / 8, seed=3)
    a = rmbp_rs.rmbp(matches.points_source, matches.points_target)
    b = rmbp_rs.rmbp(matches.points_source, matches.points_target)
    np.testing.assert_array_equal(a.belief, b.belief)


@pytest.mark.parametrize("count", [2, 3, 5, 20])
def test_small_inputs_are_accepted(rng, count):
    source = rng.random((count, 3))
    result = rmbp_rs.rmbp(source, source + 1.0)
    assert result.belief.shape == (count,)
    assert np.isfinite(result.belief).all()


def test_float32_and_strided_points(rng):
    matches = room_matches(1 / 4, seed=1)
    expected = rmbp_rs.rmbp(matches.points_source, matches.points_target)
    wide = np.zeros((len(matches.is_inlier), 6))
    wide[:, ::2] = matches.points_source
    strided = rmbp_rs.rmbp(wide[:, ::2], np.asfortranarray(matches.points_target))
    np.testing.assert_array_equal(strided.belief, expected.belief)
    single = rmbp_rs.rmbp(matches.points_source.astype(np.float32), matches.points_target.astype(np.float32))
    assert single.belief.shape == expected.belief.shape


def test_prior_moves_beliefs(rng):
    matches = room_matches(1 / 4, seed=2)
    low = rmbp_rs.rmbp(matches.points_source, matches.points_target, np.full(len(matches.is_inlier), 0.2))
    high = rmbp_rs.rmbp(matches.points_source, matches.points_target, np.full(len(matches.is_inlier), 0.8))
    assert high.belief.mean() > low.belief.mean()


def duplicated_source_matches():
    matches = room_matches(1 / 8, seed=4)
    # One source keypoint matched to 60 different target points (60 copies of the same source
    # point), as happens when putative matching is not mutual.
    source = np.concatenate([matches.points_source, np.repeat(matches.points_source[:1], 60, axis=0)])
    target = np.concatenate([matches.points_target, np.random.default_rng(0).uniform(-1, 4, (60, 3))])
    is_inlier = np.concatenate([matches.is_inlier, np.zeros(60, bool)])
    return matches, source, target, is_inlier


def test_duplicate_points_keep_precision():
    _, source, target, is_inlier = duplicated_source_matches()
    result = rmbp_rs.rmbp(source, target)
    quality = match_quality(result.inliers, is_inlier)
    assert np.isfinite(result.belief).all()
    assert not result.inliers[-60:].any()  # none of the 60 one-to-many matches is kept
    assert quality.inlier_precision >= 0.95, quality


def test_duplicate_points_do_not_cost_recall():
    # Without the per-site cap on incompatible edges (rust/src/graph.rs) recall fell from 0.77 to
    # 0.45 here: the copies' cliques set lambda for the whole graph.
    matches, source, target, is_inlier = duplicated_source_matches()
    plain = match_quality(rmbp_rs.rmbp(matches.points_source, matches.points_target).inliers, matches.is_inlier)
    duplicated = match_quality(rmbp_rs.rmbp(source, target).inliers, is_inlier)
    assert duplicated.inlier_recall >= plain.inlier_recall - 0.1, (plain, duplicated)


@pytest.mark.parametrize(
    "arguments,match",
    [
        ((np.zeros((0, 3)), np.zeros((0, 3))), "points_source"),
        ((np.zeros((1, 3)), np.zeros((1, 3))), "points_source.*at least 2"),
        ((np.zeros((5, 3)), np.zeros((6, 3))), "points_target"),
        ((np.zeros((5, 4)), np.zeros((5, 4))), r"points_source.*\(N, 3\)"),
        ((np.zeros((5, 3)), np.full((5, 3), np.inf)), "points_target.*inf"),
        ((np.zeros((5, 3), np.int32), np.zeros((5, 3))), "points_source.*int32"),
        ((np.zeros((5, 3)), np.zeros((5, 3)), np.full(5, 1.5)), "prior.*1.5"),
        ((np.zeros((5, 3)), np.zeros((5, 3)), np.full(5, np.nan)), "prior.*nan"),
        ((np.zeros((5, 3)), np.zeros((5, 3)), np.full(4, 0.5)), "prior"),
        # Squared distances would overflow: a filter on infinities kept nothing without a word.
        ((np.zeros((5, 3)), np.full((5, 3), -1e160)), "points_target: -1e160 .*at most 1e150"),
        # ... or leave the normal doubles: beliefs moved by up to 0.33 at 1e-155.
        ((np.random.default_rng(0).random((5, 3)) * 1e-155, np.ones((5, 3))), "points_source: .*e-15[56] .*at least 1e-150"),
        # float16 would be widened in silence (and long double narrowed).
        ((np.zeros((5, 3), np.float16), np.zeros((5, 3))), "points_source.*float16"),
    ],
)
def test_bad_input_names_the_argument(arguments, match):
    with pytest.raises(rmbp_rs.InvalidInputError, match=match):
        rmbp_rs.rmbp(*arguments)


def test_k_must_be_below_the_match_count():
    with pytest.raises(rmbp_rs.InvalidInputError, match="k.*10"):
        rmbp_rs.rmbp(np.random.default_rng(0).random((10, 3)), np.random.default_rng(1).random((10, 3)), config=rmbp_rs.RMBPConfig(k=10))


@pytest.mark.parametrize(
    "field,value",
    [("k", 0), ("l", 0), ("lambda_", 1.0), ("lambda_", float("inf")), ("max_iterations", 0), ("tolerance", 0.0), ("belief_threshold", 1.5), ("max_compatible", -1), ("k", 2.5)],
)
def test_bad_config_names_the_field(field, value):
    with pytest.raises(rmbp_rs.InvalidInputError, match=f"RMBPConfig.{field}"):
        rmbp_rs.RMBPConfig(**{field: value})


@pytest.mark.parametrize("field", ["max_iterations", "max_compatible", "cascade_min_matches", "refine_rounds", "far_sample_rank"])
def test_counts_beyond_64_bits_name_the_field(field):
    # They failed inside the call with "failed to extract field RmbpOptions...", naming no value.
    with pytest.raises(rmbp_rs.InvalidInputError, match=rf"RMBPConfig.{field}: expected an int <= {2**63 - 1}, got {2**64}"):
        rmbp_rs.RMBPConfig(**{field: 2**64})


def test_numpy_scalars_are_numbers():
    config = rmbp_rs.RMBPConfig(k=np.int64(5), l=np.int32(50), belief_threshold=np.float32(0.5))
    matches = room_matches(0.25)
    assert rmbp_rs.rmbp(matches.points_source, matches.points_target, config=config).num_inliers > 0
    assert rmbp_rs.RansacConfig(confidence=np.float32(0.5), max_iterations=np.uint16(100)).confidence == 0.5
    # Stored as Python numbers: the config serialises as one given plain numbers does.
    assert type(config.k) is int and type(config.belief_threshold) is float
    assert json.loads(json.dumps(dataclasses.asdict(config)))["l"] == 50
    with pytest.raises(rmbp_rs.InvalidInputError, match="RMBPConfig.k: expected an int, got np.True_"):
        rmbp_rs.RMBPConfig(k=np.True_)
    with pytest.raises(rmbp_rs.InvalidInputError, match="RansacConfig.confidence: expected a finite number"):
        rmbp_rs.RansacConfig(confidence=10**400)
