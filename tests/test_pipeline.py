"""`rmbp_rs.register` end to end on a real 3DMatch pair, plus its inputs, failures and outputs.

The golden case: 3DMatch redkitchen fragments cloud_bin_4 (source) into cloud_bin_0 (target),
ground truth from the benchmark's gt.log (entry `0 4` maps bin 4 into bin 0's frame). Note that
point-to-plane ICP started from that ground truth moves about 1.4 deg / 3.6 cm and fits better
(fitness at 1 cm 0.38 vs 0.30), so errors near 1.5 deg are the ground truth's own slack.
"""

from __future__ import annotations

import argparse
import json
import struct
from pathlib import Path

import numpy as np
import pytest

from conftest import require_data
from rmbp_rs._core import InvalidInputError
from rmbp_rs.cli import main
from rmbp_rs.io import read_match_file

o3d = pytest.importorskip("open3d")
pipeline = pytest.importorskip("rmbp_rs.pipeline")
render = pytest.importorskip("rmbp_rs.render")

from rmbp_rs.pipeline import (  # noqa: E402
    DescriptorConfig,
    DescriptorContext,
    DownsampleConfig,
    FilterConfig,
    KeypointConfig,
    MatchConfig,
    RefineConfig,
    RegistrationConfig,
    SolveConfig,
    compute_descriptors,
    detect_keypoints,
    downsample,
    keypoint_fitness,
    load_cloud,
    read_3dmatch_log,
    register,
)

MAX_ROTATION_DEG = 5.0
MAX_TRANSLATION = 0.10  # metres


def pose_error(T: np.ndarray, T_ref: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, translation error) of T against T_ref."""
    R = T[:3, :3] @ T_ref[:3, :3].T
    angle = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))
    return angle, float(np.linalg.norm(T[:3, 3] - T_ref[:3, 3]))


def assert_pose(T: np.ndarray, T_ref: np.ndarray, what: str) -> None:
    angle, shift = pose_error(T, T_ref)
    assert angle < MAX_ROTATION_DEG and shift < MAX_TRANSLATION, f"{what}: {angle:.2f} deg, {shift * 100:.1f} cm off"


@pytest.fixture(scope="module")
def kitchen() -> dict:
    folder = require_data("3dmatch-redkitchen")
    return {
        "source": folder / "cloud_bin_4.ply",
        "target": folder / "cloud_bin_0.ply",
        "T_target_source": read_3dmatch_log(folder / "gt.log")[(0, 4)],
    }


@pytest.fixture(scope="module")
def kitchen_points(kitchen) -> tuple[np.ndarray, np.ndarray]:
    return (
        np.asarray(o3d.io.read_point_cloud(str(kitchen["source"])).points),
        np.asarray(o3d.io.read_point_cloud(str(kitchen["target"])).points),
    )


@pytest.fixture(scope="module")
def default_result(kitchen):
    return register(kitchen["source"], kitchen["target"])


# --- the golden pair ------------------------------------------------------------------------


def test_read_3dmatch_log(kitchen):
    entries = read_3dmatch_log(kitchen["source"].parent / "gt.log")
    assert (0, 4) in entries and all(T.shape == (4, 4) for T in entries.values())
    T = entries[(0, 4)]
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4)  # 9-digit text, slightly off-orthonormal
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


def test_default_pipeline_registers_the_kitchen_pair(default_result, kitchen):
    result = default_result
    assert result.converged and result.reason is None
    assert_pose(result.T_target_source, kitchen["T_target_source"], "FPFH + RMBP + RANSAC")
    assert result.num_inliers >= result.config.solve.min_inliers
    # Consensus over all putative matches (SolveConfig.consensus="putative"): at least the kept inliers.
    assert result.num_inliers >= int(result.inliers.sum()) > 0
    # About 55% of bin 4 lies within 5 cm of bin 0 under the ground truth.
    assert result.fitness > 0.4 and 0 < result.inlier_rmse < result.parameters["solve_max_correspondence_distance"]
    # The evidence is all there and consistent.
    M = result.num_putative
    assert result.putative_matches.shape == (M, 2) and result.putative_matches.dtype == np.int64
    assert result.belief is not None and result.belief.shape == (M,) and result.prior.shape == (M,)
    np.testing.assert_array_equal(result.correspondence_set, result.putative_matches[result.kept])
    assert result.correspondence_set.shape[0] == result.inliers.shape[0] < M
    assert result.correspondence_set[:, 0].max() < len(result.keypoints_source)
    assert result.correspondence_set[:, 1].max() < len(result.keypoints_target)
    expected_stages = ["load", "downsample", "keypoints", "descriptors", "match", "filter", "solve", "total"]
    assert list(result.timings) == expected_stages
    assert all(seconds >= 0 for seconds in result.timings.values())
    json.dumps(result.to_dict())


def test_swapping_source_and_target_gives_the_inverse(default_result, kitchen):
    swapped = register(kitchen["target"], kitchen["source"])
    assert swapped.converged
    assert_pose(swapped.T_target_source, np.linalg.inv(kitchen["T_target_source"]), "swapped pair")
    angle, shift = pose_error(swapped.T_target_source @ default_result.T_target_source, np.eye(4))
    assert angle < 2.0 and shift < 0.05, (angle, shift)


def test_numpy_pointcloud_path_and_duck_typed_inputs_agree(default_result, kitchen, kitchen_points):
    class Fragment:  # what rmbp_rs.fragments hands over: an object with .points
        def __init__(self, points):
            self.points = points

    points_source, points_target = kitchen_points
    cloud_target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_target))
    before = np.asarray(cloud_target.points).copy()
    for source, target in ((points_source, points_target), (Fragment(points_source), cloud_target)):
        result = register(source, target)
        np.testing.assert_allclose(result.T_target_source, default_result.T_target_source, atol=1e-9)
        np.testing.assert_array_equal(result.putative_matches, default_result.putative_matches)
    np.testing.assert_array_equal(np.asarray(cloud_target.points), before)  # inputs are not modified


@pytest.mark.parametrize(
    "name, config",
    [
        ("mutual filter", RegistrationConfig(filter=FilterConfig(method="mutual"))),
        ("no filter", RegistrationConfig(filter=FilterConfig(method="none"))),
        ("RMBP + FGR", RegistrationConfig(solve=SolveConfig(method="fgr"))),
        ("RMBP + RANSAC + ICP", RegistrationConfig(refine=RefineConfig(icp=True))),
        ("support, not fitness, picks the pose", RegistrationConfig(solve=SolveConfig(verify="support"))),
        ("support over the mutual matches", RegistrationConfig(solve=SolveConfig(consensus="putative"))),
        ("samples from kept matches only", RegistrationConfig(solve=SolveConfig(unkept_weight=0.0))),
    ],
)
def test_variants_run_through_the_same_pipeline(name, config, kitchen, default_result):
    result = register(kitchen["source"], kitchen["target"], config=config)
    assert result.converged, result.reason
    assert_pose(result.T_target_source, kitchen["T_target_source"], name)
    if config.filter.method == "rmbp":
        assert result.belief is not None
    else:
        assert result.belief is None and result.kept.all()
    if config.filter.method == "none":
        # One-directional matching: every source keypoint has a match.
        assert result.num_putative == len(result.keypoints_source) > default_result.num_putative
    if config.refine.icp:
        assert "refine" in result.timings


def test_user_supplied_keypoints_and_descriptors(default_result, kitchen):
    # The public steps, run by hand, then handed over: the path any external descriptor takes.
    config = RegistrationConfig()
    voxel = config.downsample.voxel_size
    keypoints, descriptors = [], []
    for path, side in ((kitchen["source"], "source"), (kitchen["target"], "target")):
        cloud = downsample(load_cloud(path, name=side), config.downsample)
        rows = detect_keypoints(cloud, config.keypoints, voxel_size=voxel)
        keypoints.append(np.asarray(cloud.points)[rows])
        descriptors.append(compute_descriptors(cloud, rows, config.descriptors, voxel_size=voxel, side=side))
    result = register(kitchen["source"], kitchen["target"], keypoints=tuple(keypoints), descriptors=tuple(descriptors))
    assert result.converged
    np.testing.assert_allclose(result.T_target_source, default_result.T_target_source, atol=1e-9)
    # Several descriptor sets per side (a list of arrays): their matches are united. The same set
    # twice unites to itself; nested lists of numbers are still one set.
    twice = register(
        kitchen["source"], kitchen["target"], keypoints=tuple(keypoints), descriptors=([descriptors[0]] * 2, [descriptors[1]] * 2)
    )
    np.testing.assert_array_equal(twice.putative_matches, result.putative_matches)
    with pytest.raises(InvalidInputError, match="2 descriptor arrays for the source but 1"):
        register(kitchen["source"], kitchen["target"], keypoints=tuple(keypoints), descriptors=([descriptors[0]] * 2, descriptors[1]))


def test_a_custom_descriptor_extractor_plugs_in(kitchen):
    calls = []

    class Recording:
        def __call__(self, cloud_points, keypoints, context: DescriptorContext):
            calls.append((context.side, cloud_points.shape, keypoints.shape, context.original))
            return pipeline.FPFHExtractor()(cloud_points, keypoints, context)

    assert isinstance(Recording(), pipeline.DescriptorExtractor)
    result = register(kitchen["source"], kitchen["target"], extractor=Recording())
    assert result.converged
    assert [c[0] for c in calls] == ["source", "target"] and calls[0][3] == kitchen["source"]


def test_iss_keypoints_are_never_confidently_wrong(kitchen):
    result = register(kitchen["source"], kitchen["target"], config=RegistrationConfig(keypoints=KeypointConfig(method="iss")))
    assert len(result.keypoints_source) > 0
    if result.converged:
        assert_pose(result.T_target_source, kitchen["T_target_source"], "ISS")
    else:
        assert result.reason


# --- failures ---------------------------------------------------------------------------------


def test_missing_file_names_the_argument_and_the_path(tmp_path):
    missing = tmp_path / "nope.ply"
    with pytest.raises(InvalidInputError, match=r"source: no such file .*nope\.ply"):
        register(missing, np.zeros((10, 3)))
    with pytest.raises(InvalidInputError, match=r"target: no such file"):
        register(np.zeros((10, 3)), missing)


def test_empty_cloud_is_refused(tmp_path):
    empty = tmp_path / "empty.ply"
    empty.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n")
    with pytest.raises(InvalidInputError, match=r"target: .*empty\.ply.* holds no points"):
        register(np.random.default_rng(0).random((100, 3)), empty)
    with pytest.raises(InvalidInputError, match=r"source: expected at least 1 rows"):
        register(np.zeros((0, 3)), empty)


def test_bad_arrays_and_paths_are_refused(tmp_path):
    with pytest.raises(InvalidInputError, match=r"target: expected shape \(N, 3\)"):
        register(np.zeros((10, 3)), np.zeros((10, 2)))
    with pytest.raises(InvalidInputError, match=r"source: non-finite"):
        register(np.full((10, 3), np.nan), np.zeros((10, 3)))
    with pytest.raises(InvalidInputError, match=r"source: .* is a directory"):
        register(tmp_path, np.zeros((10, 3)))
    (tmp_path / "cloud.txt").write_text("0 0 0\n")
    with pytest.raises(InvalidInputError, match=r"source: .* is not a point-cloud file"):
        register(tmp_path / "cloud.txt", np.zeros((10, 3)))
    # A stray point a billion units out (a scanner's "no return"): wider than Open3D's voxel grid
    # can index at the default voxel size, which Open3D reports as a RuntimeError.
    stray = np.random.default_rng(0).random((100, 3))
    stray[7] = [1e9, 0.0, 0.0]
    with pytest.raises(InvalidInputError, match=r"target: the cloud spans 1e\+09 .*voxel_size = 0.05"):
        register(np.random.default_rng(1).random((100, 3)), stray)


@pytest.mark.parametrize("voxel_size", [0.0, -0.05, float("nan"), float("inf")])
def test_voxel_size_must_be_positive(voxel_size):
    with pytest.raises(InvalidInputError, match=r"DownsampleConfig\.voxel_size"):
        DownsampleConfig(voxel_size=voxel_size)


@pytest.mark.parametrize(
    "build, field",
    [
        (lambda: KeypointConfig(method="sift"), "KeypointConfig.method"),
        (lambda: KeypointConfig(max_count=0), "KeypointConfig.max_count"),
        (lambda: DescriptorConfig(kind="shot"), "DescriptorConfig.kind"),
        (lambda: DescriptorConfig(feature_radius_factor=0), "DescriptorConfig.feature_radius_factor"),
        (lambda: MatchConfig(ratio=1.5), "MatchConfig.ratio"),
        (lambda: FilterConfig(method="teaser"), "FilterConfig.method"),
        (lambda: FilterConfig(rmbp=None), "FilterConfig.rmbp"),
        (lambda: SolveConfig(method="icp"), "SolveConfig.method"),
        (lambda: SolveConfig(min_inliers=2), "SolveConfig.min_inliers"),
        (lambda: SolveConfig(max_correspondence_distance=-1.0), "SolveConfig.max_correspondence_distance"),
        (lambda: SolveConfig(consensus="all"), "SolveConfig.consensus"),
        (lambda: SolveConfig(unkept_weight=-0.1), "SolveConfig.unkept_weight"),
        (lambda: SolveConfig(unkept_weight=float("nan")), "SolveConfig.unkept_weight"),
        (lambda: SolveConfig(verify="inliers"), "SolveConfig.verify"),
        (lambda: RefineConfig(icp=1), "RefineConfig.icp"),
        (lambda: RegistrationConfig(solve=FilterConfig()), "RegistrationConfig.solve"),
    ],
)
def test_config_validation_names_the_field(build, field):
    with pytest.raises(InvalidInputError, match=field.replace(".", r"\.")):
        build()


def test_keypoint_fitness_is_open3d_evaluate_registration():
    import open3d as o3d

    rng = np.random.default_rng(5)
    source, target = rng.uniform(0, 1, (3000, 3)), rng.uniform(0, 1, (2500, 3))
    shift = np.eye(4)
    shift[:3, 3] = [0.01, -0.02, 0.0]
    hypotheses = np.stack([shift, np.eye(4)])
    fitness, rmse = keypoint_fitness(source, target, hypotheses, max_correspondence_distance=0.03)
    cloud = lambda x: o3d.geometry.PointCloud(o3d.utility.Vector3dVector(x))  # noqa: E731
    for h, T in enumerate(hypotheses):
        expected = o3d.pipelines.registration.evaluate_registration(cloud(source), cloud(target), 0.03, T)
        assert fitness[h] == pytest.approx(expected.fitness, abs=1e-12)
        assert rmse[h] == pytest.approx(expected.inlier_rmse, rel=1e-9)


@pytest.mark.parametrize(
    "change, match",
    [
        ({"keypoints_source": np.zeros((0, 3))}, "keypoints_source"),
        ({"keypoints_target": np.full((5, 3), np.nan)}, "keypoints_target.*nan"),
        ({"keypoints_source": np.zeros((5, 2))}, r"keypoints_source.*\(N, 3\)"),
        ({"keypoints_target": np.zeros((5, 3), dtype=object)}, "keypoints_target"),
        ({"hypotheses": np.eye(4)}, r"hypotheses.*\(4, 4\)"),
        ({"hypotheses": np.full((1, 4, 4), np.inf)}, "hypotheses"),
        ({"max_correspondence_distance": 0.0}, "max_correspondence_distance"),
    ],
)
def test_keypoint_fitness_refuses_bad_input(change, match):
    arguments = {"keypoints_source": np.ones((5, 3)), "keypoints_target": np.ones((5, 3)), "hypotheses": np.eye(4)[None], "max_correspondence_distance": 0.1}
    arguments.update(change)
    with pytest.raises(InvalidInputError, match=match):
        keypoint_fitness(arguments.pop("keypoints_source"), arguments.pop("keypoints_target"), arguments.pop("hypotheses"), **arguments)


def test_default_solve_counts_support_over_nearest_matches(default_result):
    parameters = default_result.parameters
    # Every source keypoint's nearest target is a candidate, more than the mutual matches.
    assert parameters["num_consensus_candidates"] == len(default_result.keypoints_source) > default_result.num_putative
    # On an easy pair the best hypotheses are variants of one pose, which the refit merges.
    assert 1 <= parameters["num_hypotheses"] <= default_result.config.solve.ransac.num_hypotheses
    assert default_result.num_inliers >= default_result.config.solve.min_inliers


def decoy_scene(seed: int = 11):
    """Keypoints and descriptors where 60 matches follow a decoy motion and only 40 the true one,
    while the true motion overlays the whole target cloud: support favours the decoy, keypoint
    fitness the truth."""
    from rmbp_rs.demo import rotation_about

    rng = np.random.default_rng(seed)
    x, y = rng.uniform(0, 3, 2000), rng.uniform(0, 2, 2000)
    source = np.stack([x, y, 0.3 * np.sin(2 * x) * np.cos(3 * y)], axis=1)

    def motion(axis, degrees, t):
        T = np.eye(4)
        T[:3, :3] = rotation_about(np.asarray(axis, float), degrees)
        T[:3, 3] = t
        return T

    truth, decoy = motion([0.2, 1, 0.3], 35.0, [0.4, -0.2, 0.3]), motion([1, -0.4, 0.2], 80.0, [-1.5, 0.8, 2.0])
    rows = rng.permutation(2000)
    true_rows, decoy_rows = rows[:40], rows[40:100]
    target = np.concatenate([source @ truth[:3, :3].T + truth[:3, 3], source[decoy_rows] @ decoy[:3, :3].T + decoy[:3, 3]])
    desc_source = rng.normal(size=(2000, 32)).astype(np.float32)
    desc_target = rng.normal(size=(2060, 32)).astype(np.float32)
    desc_target[true_rows] = desc_source[true_rows]
    desc_target[2000:] = desc_source[decoy_rows]
    return source, target, desc_source, desc_target, truth, decoy


@pytest.mark.parametrize("verify", ["fitness", "support"])
def test_keypoint_fitness_picks_the_pose_that_overlays_the_clouds(verify):
    source, target, desc_source, desc_target, truth, decoy = decoy_scene()
    config = RegistrationConfig(solve=SolveConfig(verify=verify, max_correspondence_distance=0.02))
    result = register(source, target, keypoints=(source, target), descriptors=(desc_source, desc_target), config=config)
    assert result.converged, result.reason
    expected = truth if verify == "fitness" else decoy
    assert_pose(result.T_target_source, expected, f"verify={verify}")
    if verify == "fitness":
        assert result.parameters["num_hypotheses"] >= 2
        assert result.parameters["chosen_keypoint_fitness"] > 0.9


def test_unrelated_clouds_fail_with_a_reason():
    rng = np.random.default_rng(7)
    result = register(rng.uniform(0, 2, (20_000, 3)), rng.uniform(0, 2, (20_000, 3)))
    assert not result.converged
    assert result.reason and ("min_inliers" in result.reason or "RANSAC sample" in result.reason)
    assert result.num_inliers < result.config.solve.min_inliers


def test_a_few_far_away_points_fail_with_a_reason(kitchen_points):
    _, points_target = kitchen_points
    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    few = points_target[rng.choice(len(points_target), 40, replace=False)] @ q.T + 100.0
    result = register(few, points_target)
    assert not result.converged and result.reason
    np.testing.assert_array_equal(result.T_target_source, np.eye(4))  # no pose is claimed


# --- outputs ----------------------------------------------------------------------------------


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    return width, height


def test_png_and_ply_outputs(default_result, kitchen_points, tmp_path):
    points_source, points_target = kitchen_points
    result = default_result
    png = tmp_path / "registration.png"
    render.render_registration_png(
        png,
        points_source,
        points_target,
        result.T_target_source,
        keypoints_source=result.keypoints_source,
        keypoints_target=result.keypoints_target,
        correspondence_set_kept=result.correspondence_set[result.inliers],
        correspondence_set_rejected=result.correspondence_set[~result.inliers],
        title="redkitchen bin 4 -> bin 0",
    )
    width, height = png_size(png)
    assert width >= 800 and height >= 500 and png.stat().st_size > 50_000
    ply = tmp_path / "aligned.ply"
    render.write_aligned_ply(ply, points_source, points_target, result.T_target_source)
    merged = o3d.io.read_point_cloud(str(ply))
    assert len(merged.points) == len(points_source) + len(points_target) and merged.has_colors()
    np.testing.assert_allclose(np.asarray(merged.points)[len(points_source):], points_target, atol=1e-6)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["aligned.ply", "registration.png"]  # no temp files left
    with pytest.raises(InvalidInputError, match="input file"):
        render.write_aligned_ply(ply, points_source, points_target, np.eye(4), protect=(ply,))


def test_register_command_writes_every_output(kitchen, tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="rmbp")
    pipeline.add_register_command(parser.add_subparsers(dest="command", required=True))
    out = {name: tmp_path / name for name in ("result.json", "matches.txt", "view.png", "aligned.ply")}
    argv = ["register", str(kitchen["source"]), str(kitchen["target"]), "--json", str(out["result.json"]),
            "--matches", str(out["matches.txt"]), "--png", str(out["view.png"]), "--ply", str(out["aligned.ply"])]
    args = parser.parse_args(argv)
    assert args.handler(args) == 0
    assert "registered" in capsys.readouterr().out
    summary = json.loads(out["result.json"].read_text())
    assert summary["converged"] and summary["num_inliers"] >= 20
    assert_pose(np.array(summary["T_target_source"]), kitchen["T_target_source"], "CLI")
    assert {"descriptors", "filter", "solve", "total"} <= summary["timings"].keys()
    assert summary["parameters"]["voxel_size"] == 0.05 and summary["config"]["filter"]["method"] == "rmbp"
    lines = out["matches.txt"].read_text().splitlines()
    assert int(lines[0]) == summary["num_putative"] == len(lines) - 1
    rows = np.array([[float(v) for v in line.split()] for line in lines[1:]])
    assert rows.shape[1] == 8 and ((0 <= rows[:, 6:]) & (rows[:, 6:] <= 1)).all()
    # The file reads back (the prior as the value, the belief beside it), and `rmbp filter` takes it.
    back = read_match_file(out["matches.txt"])
    np.testing.assert_array_equal(back.values, rows[:, 6])
    np.testing.assert_array_equal(back.belief, rows[:, 7])
    filtered = tmp_path / "filtered.txt"
    assert main(["filter", str(out["matches.txt"]), "-o", str(filtered)]) in (0, 1)
    assert read_match_file(filtered).belief is None
    png_size(out["view.png"])
    assert out["aligned.ply"].stat().st_size > 0
    # An output that names an input is refused before anything runs.
    clash = parser.parse_args(["register", str(kitchen["source"]), str(kitchen["target"]), "--json", str(kitchen["target"])])
    with pytest.raises(InvalidInputError, match="input file"):
        clash.handler(clash)


def test_register_command_reports_failure_with_status_1(tmp_path, capsys):
    rng = np.random.default_rng(11)
    paths = []
    for name in ("a.ply", "b.ply"):
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rng.uniform(0, 2, (5000, 3))))
        o3d.io.write_point_cloud(str(tmp_path / name), cloud)
        paths.append(str(tmp_path / name))
    parser = argparse.ArgumentParser(prog="rmbp")
    pipeline.add_register_command(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["register", *paths, "--json", "-"])
    assert args.handler(args) == 1
    assert json.loads(capsys.readouterr().out)["converged"] is False
