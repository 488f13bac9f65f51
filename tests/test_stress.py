"""The stress protocol on real geometry (3DMatch demo pair with its ground truth): 150 true matches
plus uniform outliers at inlier ratios 1/4 ... 1/128. RMBP must keep IP >= 0.95 and IR >= 0.85,
and RANSAC on the kept matches must recover the ground truth within 2 degrees and 5 cm."""

from __future__ import annotations

import numpy as np
import pytest

import rmbp_rs
from rmbp_rs.stress import match_quality, pose_errors, stress_matches

RATIOS = [4, 8, 16, 32, 64, 128]
SEEDS = [0, 1, 2]


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("denominator", RATIOS)
def test_rmbp_then_ransac_on_real_pair(demo_pair, denominator, seed):
    src, ref, T_ref_src = demo_pair
    matches = stress_matches(src, ref, T_ref_src, inlier_ratio=1 / denominator, seed=seed)
    assert matches.is_inlier.sum() == 150 and len(matches.is_inlier) == 150 * denominator

    result = rmbp_rs.rmbp(matches.points_source, matches.points_target)
    quality = match_quality(result.inliers, matches.is_inlier)
    assert quality.inlier_precision >= 0.95, quality
    assert quality.inlier_recall >= 0.85, quality

    kept = result.inliers
    estimate = rmbp_rs.ransac(
        matches.points_source[kept],
        matches.points_target[kept],
        max_correspondence_distance=0.05,
        config=rmbp_rs.RansacConfig(seed=seed),
    )
    rotation_deg, translation = pose_errors(estimate.T_target_source, T_ref_src)
    assert rotation_deg < 2.0, (rotation_deg, translation)
    assert translation < 0.05, (rotation_deg, translation)


def test_stress_generator_is_what_it_claims(demo_pair):
    src, ref, T_ref_src = demo_pair
    matches = stress_matches(src, ref, T_ref_src, inlier_ratio=1 / 16, seed=0)
    aligned = matches.points_source @ T_ref_src[:3, :3].T + T_ref_src[:3, 3]
    residual = np.linalg.norm(aligned - matches.points_target, axis=1)
    assert (residual[matches.is_inlier] <= 0.02).all()
    # Uniform outliers: almost none agree with the truth by chance.
    assert (residual[~matches.is_inlier] <= 0.05).mean() < 0.01


@pytest.mark.parametrize("scale", [1.0, 2.5])
@pytest.mark.parametrize("denominator", [4, 64, 256])
def test_scale_free_mode_keeps_the_true_matches_at_any_scale(demo_pair, denominator, scale):
    """Scale-free mode (ranks, then the similarity consensus) on the stress protocol, one cloud
    scaled: the issue's example, where scaling one cloud by 2.5 took the relative test's kept true
    matches from 114 to 0. Tuning data of the step (see rust/src/similarity.rs)."""
    src, ref, T_ref_src = demo_pair
    matches = stress_matches(src, ref, T_ref_src, inlier_ratio=1 / denominator, seed=0)
    result = rmbp_rs.rmbp(matches.points_source, matches.points_target * scale, config=rmbp_rs.RMBPConfig.scale_free())
    quality = match_quality(result.inliers, matches.is_inlier)
    assert quality.inlier_precision >= 0.98, quality
    assert quality.inlier_recall >= 0.97, quality
    # The similarity it found: the truth, scaled (the true matches' residuals reach 2 cm).
    assert result.scale == pytest.approx(scale, rel=0.01)
    T = result.similarity.copy()
    T[:3] /= result.scale  # rotation and translation, back in the source's unit
    rotation_deg, translation = pose_errors(T, T_ref_src)
    assert rotation_deg < 1.0 and translation < 0.02, (rotation_deg, translation)


def test_similarity_is_none_without_the_scale_free_step(demo_pair):
    src, ref, T_ref_src = demo_pair
    matches = stress_matches(src, ref, T_ref_src, inlier_ratio=1 / 16, seed=0)
    result = rmbp_rs.rmbp(matches.points_source, matches.points_target)
    assert result.similarity is None and result.scale is None
