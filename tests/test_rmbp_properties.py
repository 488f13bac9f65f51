"""Property tests (hypothesis) of RMBP's beliefs: invariant to a rigid motion of either cloud, to a
permutation of the matches and to swapping the clouds; in scale-free mode also to a uniform scale.

Each runs with exact far ranks (`far_exact_below` above N) and with the default estimate of the far
radius, whose subsample is drawn over a canonical order of each cloud's points (by their nearest
distances), not over the row order: it had been drawn by match index, and a permutation then moved
beliefs by up to ~0.3 (measured for issue 10).
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

import rmbp_rs
from rmbp_rs import RMBPConfig
from rmbp_rs.demo import rotation_about
from rmbp_rs.stress import transform_points

EXACT = dict(far_exact_below=10_000)
SETTINGS = settings(max_examples=12, deadline=None)


def _matches(seed: int, count: int = 400, inlier_ratio: float = 0.25):
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = rotation_about(rng.normal(size=3), rng.uniform(10, 80))
    T[:3, 3] = rng.uniform(-1, 1, 3)
    p = rng.uniform(0, 2, size=(count, 3))
    q = transform_points(T, p) + rng.normal(0, 0.005, size=(count, 3))
    outliers = rng.random(count) > inlier_ratio
    q[outliers] = rng.uniform(q.min(0), q.max(0), size=(int(outliers.sum()), 3))
    return p, q


def _motion(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed + 1000)
    T = np.eye(4)
    T[:3, :3] = rotation_about(rng.normal(size=3), rng.uniform(0, 180))
    T[:3, 3] = rng.uniform(-5, 5, 3)
    return T


CONFIGS = {
    "absolute": RMBPConfig(rigid_distance=0.03, **EXACT),
    "relative": RMBPConfig(**EXACT),
    "scale-free": RMBPConfig(rigid_tolerance=None, **EXACT),
    "absolute, far estimate": RMBPConfig(rigid_distance=0.03),
    "relative, far estimate (the default)": RMBPConfig(),
    "scale-free, far estimate": RMBPConfig(rigid_tolerance=None),
}
SCALE_FREE = ["scale-free", "scale-free, far estimate"]


@SETTINGS
@given(seed=st.integers(0, 10_000), which=st.sampled_from(sorted(CONFIGS)), side=st.sampled_from(["source", "target"]))
def test_beliefs_invariant_to_a_rigid_motion_of_either_cloud(seed, which, side):
    p, q = _matches(seed)
    config = CONFIGS[which]
    T = _motion(seed)
    moved = (transform_points(T, p), q) if side == "source" else (p, transform_points(T, q))
    a, b = rmbp_rs.rmbp(p, q, config=config), rmbp_rs.rmbp(*moved, config=config)
    # Rounding of the moved coordinates can only flip exact distance ties, which random points
    # do not have; beliefs agree to rounding.
    np.testing.assert_allclose(a.belief, b.belief, atol=1e-6)


@SETTINGS
@given(seed=st.integers(0, 10_000), which=st.sampled_from(sorted(CONFIGS)))
def test_beliefs_invariant_to_a_permutation_of_the_matches(seed, which):
    p, q = _matches(seed)
    config = CONFIGS[which]
    order = np.random.default_rng(seed).permutation(len(p))
    a, b = rmbp_rs.rmbp(p, q, config=config), rmbp_rs.rmbp(p[order], q[order], config=config)
    np.testing.assert_allclose(a.belief[order], b.belief, atol=1e-9)


@SETTINGS
@given(seed=st.integers(0, 10_000), which=st.sampled_from(sorted(CONFIGS)))
def test_beliefs_invariant_to_swapping_the_clouds(seed, which):
    p, q = _matches(seed)
    config = CONFIGS[which]
    a, b = rmbp_rs.rmbp(p, q, config=config), rmbp_rs.rmbp(q, p, config=config)
    np.testing.assert_allclose(a.belief, b.belief, atol=1e-9)


@SETTINGS
@given(seed=st.integers(0, 10_000), scale=st.floats(0.01, 100.0), which=st.sampled_from(SCALE_FREE))
def test_scale_free_beliefs_invariant_to_a_uniform_scale(seed, scale, which):
    p, q = _matches(seed)
    config = CONFIGS[which]
    a, b = rmbp_rs.rmbp(p, q, config=config), rmbp_rs.rmbp(p, q * scale, config=config)
    np.testing.assert_allclose(a.belief, b.belief, atol=1e-6)


# Scale-free mode's kept set (`RMBPConfig.scale_free()`: ranks, then the similarity consensus step)
# shares every invariance of the beliefs: the step's hypotheses are drawn over an order of the kept
# matches that a rigid motion, a uniform scale, swapping the clouds and a permutation all leave
# alone, and its residuals are symmetric in the clouds. The sets (40% true, so RMBP keeps enough
# for the step to decide) are compared exactly; rounding could only flip a match lying on the
# tolerance itself.
SCALE_FREE_MODES = {"scale-free": RMBPConfig.scale_free(), "scale-free, exact far ranks": RMBPConfig(rigid_tolerance=None, similarity_consensus=True, **EXACT)}


def _kept(p, q, config):
    return np.asarray(rmbp_rs.rmbp(p, q, config=config).inliers, dtype=bool)


@SETTINGS
@given(seed=st.integers(0, 10_000), scale=st.floats(0.01, 100.0), which=st.sampled_from(sorted(SCALE_FREE_MODES)), side=st.sampled_from(["source", "target"]))
def test_scale_free_kept_set_invariant_to_motion_and_scale_of_either_cloud(seed, scale, which, side):
    p, q = _matches(seed, inlier_ratio=0.4)
    config = SCALE_FREE_MODES[which]
    T = _motion(seed)
    moved = (transform_points(T, p) * scale, q) if side == "source" else (p, transform_points(T, q) * scale)
    np.testing.assert_array_equal(_kept(p, q, config), _kept(*moved, config))


@SETTINGS
@given(seed=st.integers(0, 10_000), which=st.sampled_from(sorted(SCALE_FREE_MODES)))
def test_scale_free_kept_set_invariant_to_permutation_and_swap(seed, which):
    p, q = _matches(seed, inlier_ratio=0.4)
    config = SCALE_FREE_MODES[which]
    kept = _kept(p, q, config)
    order = np.random.default_rng(seed).permutation(len(p))
    np.testing.assert_array_equal(kept[order], _kept(p[order], q[order], config))
    np.testing.assert_array_equal(kept, _kept(q, p, config))
