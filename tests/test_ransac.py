"""RANSAC through the Python API: forward, inverse and shifted cases with explicit tolerances."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import rmbp_rs
from rmbp_rs.demo import rotation_about
from rmbp_rs.stress import pose_errors, transform_points

ROTATION_TOLERANCE_DEG = 0.5
TRANSLATION_TOLERANCE = 0.01


def correspondences(rng, T, *, count=500, inlier_ratio=0.25, noise=0.005):
    source = rng.uniform(-2, 2, size=(count, 3))
    target = transform_points(T, source) + rng.normal(0, noise, size=(count, 3))
    is_inlier = rng.random(count) < inlier_ratio
    low, high = target.min(0), target.max(0)
    target[~is_inlier] = rng.uniform(low, high, size=(int((~is_inlier).sum()), 3))
    return source, target, is_inlier


def make_transform(axis, degrees, translation):
    T = np.eye(4)
    T[:3, :3] = rotation_about(np.asarray(axis, float), degrees)
    T[:3, 3] = translation
    return T


CASES = [
    make_transform([0, 0, 1], 30.0, [0.5, -0.2, 0.1]),
    make_transform([1, 1, 0], 90.0, [-1.0, 2.0, 0.5]),
    make_transform([0.2, -1, 0.4], 170.0, [3.0, 0.0, -2.0]),
]


@pytest.mark.parametrize("T", CASES)
def test_forward_and_inverse(rng, T):
    source, target, is_inlier = correspondences(rng, T)
    forward = rmbp_rs.ransac(source, target, max_correspondence_distance=0.03)
    rotation, translation = pose_errors(forward.T_target_source, T)
    assert rotation < ROTATION_TOLERANCE_DEG and translation < TRANSLATION_TOLERANCE
    assert forward.converged
    assert forward.inliers[is_inlier].mean() > 0.95
    assert forward.fitness == pytest.approx(forward.inliers.mean())
    assert 0 < forward.inlier_rmse < 0.03
    inverse = rmbp_rs.ransac(target, source, max_correspondence_distance=0.03)
    rotation, translation = pose_errors(inverse.T_target_source, np.linalg.inv(T))
    assert rotation < ROTATION_TOLERANCE_DEG and translation < TRANSLATION_TOLERANCE


@pytest.mark.parametrize("offset", [1000.0, -25000.0])
def test_shifted_far_from_origin(rng, offset):
    T = CASES[0]
    source, target, _ = correspondences(rng, T)
    # Both clouds shifted by the same large offset S: the transform becomes S T S^-1. Compare in
    # the data's own frame (S^-1 T_est S): at 1 km a 0.01 degree rotation error alone moves the
    # origin by 0.2 m, which says nothing about numerical robustness.
    shift = np.eye(4)
    shift[:3, 3] = offset
    result = rmbp_rs.ransac(source + offset, target + offset, max_correspondence_distance=0.03)
    unshifted = np.linalg.inv(shift) @ result.T_target_source @ shift
    rotation, translation = pose_errors(unshifted, T)
    assert rotation < ROTATION_TOLERANCE_DEG and translation < TRANSLATION_TOLERANCE
    plain = rmbp_rs.ransac(source, target, max_correspondence_distance=0.03)
    np.testing.assert_array_equal(result.inliers, plain.inliers)


@pytest.mark.parametrize("scale", [1e-200, 1e-40, 1e40, 1e100, 1e140])
def test_any_scale_the_engine_takes(rng, scale):
    # Clouds and distance scaled together are the same problem. The hypotheses are scored in f32,
    # whose squared residuals overflow at 1e40 and vanish at 1e-40: those scales returned the
    # identity with no inlier until the engine measured the clouds in units of the power of two
    # nearest the distance.
    T = CASES[1]
    source, target, is_inlier = correspondences(rng, T)
    plain = rmbp_rs.ransac(source, target, max_correspondence_distance=0.03)
    result = rmbp_rs.ransac(source * scale, target * scale, max_correspondence_distance=0.03 * scale)
    assert result.converged
    unscaled = result.T_target_source.copy()
    unscaled[:3, 3] /= scale
    rotation, translation = pose_errors(unscaled, T)
    assert rotation < ROTATION_TOLERANCE_DEG and translation < TRANSLATION_TOLERANCE
    assert result.inliers[is_inlier].mean() > 0.95
    assert abs(int(result.inliers.sum()) - int(plain.inliers.sum())) <= 2
    assert result.inlier_rmse / scale == pytest.approx(plain.inlier_rmse, rel=0.05)


def test_seeded_and_deterministic(rng):
    source, target, _ = correspondences(rng, CASES[1], inlier_ratio=0.1)
    config = rmbp_rs.RansacConfig(max_iterations=5000, seed=7)
    a = rmbp_rs.ransac(source, target, max_correspondence_distance=0.03, config=config)
    b = rmbp_rs.ransac(source, target, max_correspondence_distance=0.03, config=config)
    np.testing.assert_array_equal(a.T_target_source, b.T_target_source)
    np.testing.assert_array_equal(a.inliers, b.inliers)
    assert a.iterations == b.iterations


def test_sampling_weights_focus_on_inliers(rng):
    source, target, is_inlier = correspondences(rng, CASES[2], inlier_ratio=0.02, count=2000)
    weights = is_inlier.astype(float) + 1e-9
    config = rmbp_rs.RansacConfig(max_iterations=200, confidence=0.999)
    result = rmbp_rs.ransac(source, target, max_correspondence_distance=0.03, sampling_weights=weights, config=config)
    rotation, translation = pose_errors(result.T_target_source, CASES[2])
    assert rotation < ROTATION_TOLERANCE_DEG and translation < TRANSLATION_TOLERANCE


def test_several_distinct_hypotheses_include_a_weaker_true_motion(rng):
    # 60 matches follow a decoy motion, 40 the true one: the decoy wins on support; the true
    # motion must still be reported among the best distinct hypotheses, each refitted. (200k
    # samples hold about 12 from the 40; random samples almost never fit their own 3 points.)
    decoy = make_transform([1, -0.3, 0.4], 75.0, [-0.6, 0.4, 0.1])
    source, target, _ = correspondences(rng, CASES[0], count=1000, inlier_ratio=0.0)
    rows = rng.permutation(1000)
    target[rows[:40]] = transform_points(CASES[0], source[rows[:40]])
    target[rows[40:100]] = transform_points(decoy, source[rows[40:100]])
    config = rmbp_rs.RansacConfig(max_iterations=200_000, confidence=1.0, num_hypotheses=8)
    result = rmbp_rs.ransac(source, target, max_correspondence_distance=0.02, config=config)
    assert 2 <= len(result.hypotheses) <= 8 and result.hypotheses.shape[1:] == (4, 4)
    np.testing.assert_array_equal(result.hypotheses[0], result.T_target_source)
    assert result.hypothesis_inliers[0] == result.inliers.sum()
    assert (np.diff(result.hypothesis_inliers) <= 0).all()
    assert pose_errors(result.T_target_source, decoy)[0] < 1.0
    errors = [pose_errors(T, CASES[0]) for T in result.hypotheses]
    assert any(r < 1.0 and t < 0.02 for r, t in errors), errors
    single = rmbp_rs.ransac(source, target, max_correspondence_distance=0.02, config=rmbp_rs.RansacConfig(max_iterations=200_000, confidence=1.0))
    assert len(single.hypotheses) == 1


def test_any_distance_and_weight_scale(rng):
    # A distance far beyond the clouds counts every match (above about 6.7e80 it counted none),
    # and weights near 1e305 sample as weights of 1 do (their sum overflowed to infinity).
    p = rng.uniform(0, 1, (20, 3))
    for distance in (1e30, 1e100, 1e300):
        assert rmbp_rs.ransac(p, p + [0.1, 0, 0], max_correspondence_distance=distance).num_inliers == 20
    p, q = rng.uniform(0, 1, (5000, 3)), rng.uniform(0, 1, (5000, 3))
    q[-100:] = p[-100:] + [0.1, 0, 0]
    one = rmbp_rs.ransac(p, q, max_correspondence_distance=0.01, sampling_weights=np.full(5000, 1.0))
    huge = rmbp_rs.ransac(p, q, max_correspondence_distance=0.01, sampling_weights=np.full(5000, 2.0**1000))
    assert one.num_inliers == 100 and np.array_equal(one.T_target_source, huge.T_target_source)
    assert rmbp_rs.ransac(p, q, max_correspondence_distance=0.01, sampling_weights=np.full(5000, 1e305)).num_inliers == 100
    with pytest.raises(rmbp_rs.InvalidInputError, match="max_correspondence_distance: expected a positive number below 1.8e308"):
        rmbp_rs.ransac(p, q, max_correspondence_distance=10**400)


def test_no_consensus_is_reported_not_hidden(rng):
    # Three collinear correspondences: no rigid transform is determined.
    source = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    result = rmbp_rs.ransac(source, source + 0.5, max_correspondence_distance=0.01)
    assert not result.converged
    assert result.fitness == 0.0 and not result.inliers.any()
    assert len(result.hypotheses) == 0 and len(result.hypothesis_inliers) == 0


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"points_source": np.zeros((2, 3))}, "points_source.*at least 3"),
        ({"points_target": np.zeros((9, 3))}, "points_target"),
        ({"points_source": np.zeros((10, 2))}, r"points_source.*\(N, 3\)"),
        ({"points_source": np.full((10, 3), np.nan)}, "points_source.*nan"),
        ({"points_source": np.zeros((10, 3), np.int64)}, "points_source.*int64"),
        ({"points_source": np.full((10, 3), 1e200)}, "points_source: 1e200 .*at most 1e150"),
        ({"max_correspondence_distance": 0.0}, "max_correspondence_distance"),
        ({"max_correspondence_distance": -1.0}, "max_correspondence_distance"),
        ({"max_correspondence_distance": float("nan")}, "max_correspondence_distance"),
        ({"sampling_weights": np.zeros(10)}, "sampling_weights"),
        ({"sampling_weights": -np.ones(10)}, "sampling_weights"),
        ({"sampling_weights": np.ones(4)}, "sampling_weights"),
    ],
)
def test_bad_input_names_the_argument(kwargs, match):
    arguments = {"points_source": np.random.default_rng(0).random((10, 3)), "points_target": np.random.default_rng(1).random((10, 3)), "max_correspondence_distance": 0.1}
    arguments.update(kwargs)
    source, target = arguments.pop("points_source"), arguments.pop("points_target")
    with pytest.raises(rmbp_rs.InvalidInputError, match=match):
        rmbp_rs.ransac(source, target, **arguments)


@pytest.mark.parametrize(
    "field,value",
    [("max_iterations", 0), ("confidence", 0.0), ("confidence", 1.5), ("seed", -1), ("refit", "yes"), ("num_hypotheses", 0), ("num_hypotheses", 2.5)],
)
def test_bad_config_names_the_field(field, value):
    with pytest.raises(rmbp_rs.InvalidInputError, match=f"RansacConfig.{field}"):
        rmbp_rs.RansacConfig(**{field: value})


_INTERRUPTED_CALLS = r"""
import os, signal, sys, threading, time
import numpy as np
import rmbp_rs

# Python's own Ctrl-C handler, even where SIGINT came in ignored (a background job of a
# non-interactive shell, as CI may run the suite), which Python would then leave ignored.
signal.signal(signal.SIGINT, signal.default_int_handler)

rng = np.random.default_rng(0)
p, q = rng.uniform(0, 1, (20000, 3)), rng.uniform(0, 1, (20000, 3))
calls = {
    # Pure noise with confidence 1: a billion hypotheses, hours of work, unless stopped.
    "ransac": lambda: rmbp_rs.ransac(p, q, max_correspondence_distance=0.01,
                                     config=rmbp_rs.RansacConfig(max_iterations=10**9, confidence=1.0, edge_length_ratio=None)),
    # 200k x 200k descriptors: over a minute of work here, unless stopped.
    "putative_matches": lambda: rmbp_rs.putative_matches(rng.random((200000, 32), dtype=np.float32), rng.random((200000, 32), dtype=np.float32)),
}
for name, call in calls.items():
    threading.Timer(0.5, lambda: os.kill(os.getpid(), signal.SIGINT)).start()
    start = time.perf_counter()
    try:
        call()
        print(name, "not interrupted")
    except KeyboardInterrupt:
        print(name, "interrupted after", round(time.perf_counter() - start, 3))
# The engine works on after an interrupt (a call's stop flag is its own).
found = rmbp_rs.ransac(p[:200], p[:200] + [0.1, 0.0, 0.0], max_correspondence_distance=0.01)
print("after", found.num_inliers)
"""


def test_ctrl_c_stops_a_long_engine_call():
    # The engine runs without the GIL, so Python could only raise KeyboardInterrupt once a call
    # returned (58 s after Ctrl-C for a 10M-hypothesis RANSAC). In a child process with a time
    # limit, so that a call that ignores the interrupt fails this test instead of hanging it.
    done = subprocess.run([sys.executable, "-c", _INTERRUPTED_CALLS], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    lines = dict(line.split(" ", 1) for line in done.stdout.splitlines())
    for name in ("ransac", "putative_matches"):
        assert lines[name].startswith("interrupted after"), done.stdout
        assert float(lines[name].split()[-1]) < 20, done.stdout  # uninterrupted: hours, over a minute
    assert lines["after"] == "200"
    assert "panicked" not in done.stderr
