"""Registration recall on fragments built from 7-Scenes redkitchen frames 600-999 (8 fragments of
50 frames; never the frames 0-599 that learned descriptors train on): every pair with ground-truth
overlap above 30% is attempted. FPFH + RMBP + RANSAC must reach a recall at least that of FPFH +
Open3D's registration_ransac_based_on_feature_matching with 1,000,000 iterations on the same pairs
and the same features, computed in this same run."""

from __future__ import annotations

import itertools
import json
import os
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO, require_data
from rmbp_rs.evaluation import PairOutcome, correspondence_rmse, fpfh_features, open3d_feature_ransac, registration_recall, timed
from rmbp_rs.fragments import build_fragment, fragment_ground_truth, fragment_overlap
from rmbp_rs.pipeline import RegistrationConfig, register

VOXEL = 0.05
FRAMES = range(600, 1000, 50)


@pytest.fixture(scope="module")
def fragments(tmp_path_factory):
    sequence = require_data("7scenes-redkitchen")
    cache = Path(os.environ.get("RMBP_CACHE", tmp_path_factory.mktemp("cache")))
    return [build_fragment(sequence, (start, start + 50), cache_dir=cache) for start in FRAMES]


def test_recall_at_least_open3d_ransac(fragments):
    config = RegistrationConfig()
    distance = config.solve_distance
    features = [fpfh_features(np.asarray(f.points), VOXEL) for f in fragments]
    ours: list[PairOutcome] = []
    baseline: list[PairOutcome] = []
    for a, b in itertools.combinations(range(len(fragments)), 2):
        # 3DMatch pairs: overlap of the smaller side above 30% under the ground truth.
        overlap = fragment_overlap(fragments[a], fragments[b], direction="min")
        if overlap <= 0.3:
            continue
        T_truth = fragment_ground_truth(fragments[a], fragments[b])  # source b into target a
        (kp_b, desc_b), (kp_a, desc_a) = features[b], features[a]
        points_b, points_a = np.asarray(fragments[b].points), np.asarray(fragments[a].points)

        # The fragments themselves go in (with the shared keypoints and descriptors), so the
        # verdict's free-space test reads their depth frames, as for any user with fragments.
        result, seconds = timed(
            register, fragments[b], fragments[a], keypoints=(kp_b, kp_a), descriptors=(desc_b, desc_a), config=config
        )
        rmse = correspondence_rmse(points_b, points_a, result.T_target_source, T_truth) if result.converged else float("inf")
        ours.append(PairOutcome(b, a, overlap, rmse, seconds, result.num_inliers))

        reference, seconds = timed(open3d_feature_ransac, kp_b, kp_a, desc_b, desc_a, max_correspondence_distance=distance)
        rmse = correspondence_rmse(points_b, points_a, np.asarray(reference.transformation), T_truth)
        baseline.append(PairOutcome(b, a, overlap, rmse, seconds, len(reference.correspondence_set)))

    assert len(ours) >= 15, "expected about 17 pairs above 30% overlap"
    report = {
        "pairs": len(ours),
        "recall_rmbp": registration_recall(ours),
        "recall_open3d_ransac_1M": registration_recall(baseline),
        "per_pair": [
            {"source": o.source, "target": o.target, "overlap": round(o.overlap, 3), "rmse_rmbp": o.rmse, "seconds_rmbp": o.seconds,
             "rmse_open3d": r.rmse, "seconds_open3d": r.seconds}
            for o, r in zip(ours, baseline)
        ],
    }
    out = REPO / "target" / "reports"
    out.mkdir(parents=True, exist_ok=True)
    (out / "registration_recall_7scenes.json").write_text(json.dumps(report, indent=2))
    print(json.dumps({k: v for k, v in report.items() if k != "per_pair"}))
    # Issue 3's acceptance point: at least Open3D's recall on the same pairs, same features, same run.
    assert report["recall_rmbp"] >= report["recall_open3d_ransac_1M"], report
    # And a floor of our own, so that a weak day for Open3D cannot hide a regression (17/17 here).
    assert report["recall_rmbp"] >= 0.9, report
