"""The evaluation harness (`rmbp bench`): every suite's --quick on a tiny real subset (the rows,
the report, the plots), resuming, Ray against the pool, correspondence files, bad input, and the
SC2-PCR peer against the ground truth."""

from __future__ import annotations

import json
import re
import struct
from pathlib import Path

import numpy as np
import pytest

from conftest import require_data
from rmbp_rs import InvalidInputError
from rmbp_rs.bench.runner import read_rows
from rmbp_rs.bench.sc2pcr import sc2pcr
from rmbp_rs.bench.suites import ROW_FIELDS, SUITES, read_correspondence_file
from rmbp_rs.cli import main
from rmbp_rs.demo import rotation_about
from rmbp_rs.stress import pose_errors, transform_points

# Fields that measure time (they differ between two runs of the same case).
TIMING_FIELDS = {"seconds", "filter_seconds", "solve_seconds", "feature_seconds", "seconds_per_1000", "traceback"}


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    return struct.unpack(">II", data[16:24])


def _synthetic_correspondences(rng: np.random.Generator, count: int, inlier_ratio: float, noise: float = 0.005):
    T = np.eye(4)
    T[:3, :3] = rotation_about(np.array([0.3, 1.0, -0.2]), 40.0)
    T[:3, 3] = [0.5, -0.2, 0.3]
    p = rng.uniform(-1.0, 1.0, size=(count, 3))
    q = transform_points(T, p) + rng.normal(0.0, noise, size=(count, 3))
    outliers = rng.random(count) >= inlier_ratio
    q[outliers] = rng.uniform(-1.5, 1.5, size=(int(outliers.sum()), 3))
    return p, q, ~outliers, T


def test_sc2pcr_recovers_pose_and_inliers(rng):
    p, q, is_true, T = _synthetic_correspondences(rng, 1500, 0.1)
    found = sc2pcr(p, q, inlier_distance=0.05)
    re, te = pose_errors(found.T_target_source, T)
    assert re < 1.0 and te < 0.02, (re, te)
    kept_true = np.count_nonzero(found.inliers & is_true)
    assert kept_true / np.count_nonzero(found.inliers) >= 0.95
    assert kept_true / np.count_nonzero(is_true) >= 0.95


def test_sc2pcr_refuses_what_it_cannot_hold(rng):
    p, q, _, _ = _synthetic_correspondences(rng, 50, 0.5)
    with pytest.raises(InvalidInputError, match="max_matches"):
        sc2pcr(p, q, inlier_distance=0.05, max_matches=40)
    with pytest.raises(InvalidInputError, match="at least 3"):
        sc2pcr(p[:2], q[:2], inlier_distance=0.05)


def _write_corr(folder: Path, p: np.ndarray, q: np.ndarray, T: np.ndarray, *, header: bool = False) -> tuple[Path, Path]:
    corr, gt = folder / "corr.txt", folder / "gt.txt"
    lines = [str(len(p))] if header else []
    lines += [" ".join(repr(v) for v in np.concatenate([a, b]).tolist()) for a, b in zip(p, q)]
    corr.write_text("\n".join(lines) + "\n")
    gt.write_text("\n".join(" ".join(repr(v) for v in row) for row in T.tolist()) + "\n")
    return corr, gt


def test_correspondence_file_reader(tmp_path, rng):
    p, q, _, T = _synthetic_correspondences(rng, 20, 0.5)
    corr, gt = _write_corr(tmp_path, p, q, T, header=True)
    p2, q2, T2 = read_correspondence_file(corr, gt)
    np.testing.assert_array_equal(p2, p)
    np.testing.assert_array_equal(q2, q)
    np.testing.assert_array_equal(T2, T)
    with pytest.raises(InvalidInputError, match="--corr: no such file"):
        read_correspondence_file(tmp_path / "missing.txt", gt)
    (tmp_path / "short.txt").write_text("1 2 3 4 5\n1 2 3 4 5 6\n1 2 3 4 5 6\n")
    with pytest.raises(InvalidInputError, match="row 1 .* 5 values"):
        read_correspondence_file(tmp_path / "short.txt", gt)
    (tmp_path / "nan.txt").write_text("1 2 3 4 5 nan\n" * 3)
    with pytest.raises(InvalidInputError, match="non-finite"):
        read_correspondence_file(tmp_path / "nan.txt", gt)
    (tmp_path / "bad_gt.txt").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(InvalidInputError, match="--gt: .* 6 numbers"):
        read_correspondence_file(corr, tmp_path / "bad_gt.txt")
    (tmp_path / "scaled_gt.txt").write_text("2 0 0 0\n0 2 0 0\n0 0 2 0\n0 0 0 1\n")
    with pytest.raises(InvalidInputError, match="not a rigid"):
        read_correspondence_file(corr, tmp_path / "scaled_gt.txt")
    (tmp_path / "mirror_gt.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 -1 0\n0 0 0 1\n")
    with pytest.raises(InvalidInputError, match="not a rigid"):
        read_correspondence_file(corr, tmp_path / "mirror_gt.txt")


def test_a_3dmatch_log_with_a_non_rigid_entry_is_refused(tmp_path):
    from rmbp_rs.formats import read_3dmatch_log

    for rows, message in (("1.05 0 0 0\n0 1.05 0 0\n0 0 1.05 0\n0 0 0 1", "rotation part is not a rotation"),
                          ("1 0 0 0\n0 1 0 0\n0 0 -1 0\n0 0 0 1", "rotation part is not a rotation"),
                          ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 2", "last row must be"),
                          ("1 0 0 0\n0 1 0 0\n0 0 1 nan\n0 0 0 1", "non-finite")):
        (tmp_path / "gt.log").write_text("0 4 5\n" + rows + "\n")
        with pytest.raises(InvalidInputError, match=f"log: entry 0 4 of .*{message}"):
            read_3dmatch_log(tmp_path / "gt.log")


def test_results_file_keeps_whole_rows_and_the_last_of_a_key(tmp_path):
    from rmbp_rs.bench.runner import _drop_torn_tail

    results = tmp_path / "results.jsonl"
    first = {"suite": "speed", "case": "a", "method": "m", "error": "failed"}
    second = {"suite": "speed", "case": "b", "method": "m", "error": None}
    results.write_text(json.dumps(first) + "\n" + json.dumps(second))  # a whole last row, no newline
    _drop_torn_tail(results)
    assert read_rows(results) == [first, second]
    # The failed row's rerun replaces it; a torn last line is ignored.
    rerun = {**first, "error": None}
    with results.open("a") as stream:
        stream.write(json.dumps(rerun) + "\n" + '{"suite": "spe')
    assert read_rows(results) == [second, rerun]
    results.write_text(json.dumps(first) + "\n{not json}\n" + json.dumps(second) + "\n")
    with pytest.raises(InvalidInputError, match="line 2 is not a result row"):
        read_rows(results)


def test_report_marks_rows_on_training_frames():
    from rmbp_rs.bench.report import _on_training_frames

    assert _on_training_frames("7scenes-redkitchen:0:100/50->0")
    assert _on_training_frames("/data/7scenes-redkitchen:550:650/600->550")
    assert not _on_training_frames("7scenes-redkitchen:600:1000/650->600")
    assert not _on_training_frames("3dmatch-redkitchen/4->0") and not _on_training_frames("file:corr.txt")


def test_report_names_rows_it_cannot_read(tmp_path, capsys):
    for row, message in (({"suite": "correspondences", "case": "x", "method": "m"}, "lacks the field 'num_kept'"),
                         ({"suite": "weird", "case": "x", "method": "m"}, "rows of no suite this harness has .weird")):
        (tmp_path / "results.jsonl").write_text(json.dumps(row) + "\n")
        assert main(["bench", "report", str(tmp_path)]) == 2
        assert re.search(message, capsys.readouterr().err), message


def test_bench_never_writes_into_its_inputs_and_names_bad_options(tmp_path, capsys):
    root = tmp_path / "data"
    (root / "seq").mkdir(parents=True)
    speed = ["bench", "speed", "--quick", "--methods", "putative_matches", "--quiet", "--workers", "1"]
    for argv, message in (
        ([*speed, "--data-root", str(root), "--out", str(root / "results")], "--out: .* lies inside the input folder .*--data-root"),
        ([*speed, "--out", ""], "--out: expected a folder path, got ''"),
        ([*speed, "--data-root", "", "--out", str(tmp_path / "o")], "--data-root: expected a folder, got ''"),
        (["bench", "outliers", "--data", str(root / "seq"), "--write-match-files", str(root / "seq" / "m"), "--out", str(tmp_path / "o")],
         "--write-match-files: .* lies inside the input folder"),
        (["bench", "correspondences", "--methods", "rmbp,bogus", "--out", str(tmp_path / "o")], "--methods: bogus is not a correspondences method"),
        (["bench", "all", "--methods", "rmbp", "--out", str(tmp_path / "o")], "--methods: names one suite's methods"),
    ):
        assert main(argv) == 2, argv
        assert re.search(message, capsys.readouterr().err), message
    (tmp_path / "file").write_text("mine")
    assert main([*speed, "--out", str(tmp_path / "file")]) == 2
    assert "--out: " in capsys.readouterr().err and (tmp_path / "file").read_text() == "mine"
    assert not (root / "results").exists() and not (tmp_path / "o").exists() and sorted(p.name for p in root.iterdir()) == ["seq"]
    # A rerun with settings its finished rows were not made with would keep them as its own:
    # refused; a setting the suite does not use (the outliers' seed, for speed) changes nothing.
    out = tmp_path / "speed"
    assert main([*speed, "--out", str(out)]) == 0
    assert main([*speed, "--out", str(out), "--seed", "1"]) == 0
    rng = np.random.default_rng(3)
    p, q, _, T = _synthetic_correspondences(rng, 200, 0.3)
    corr, gt = _write_corr(tmp_path, p, q, T)
    files = ["bench", "correspondences", "--methods", "mutual", "--corr", str(corr), "--gt", str(gt), "--out", str(out), "--quiet", "--workers", "1"]
    assert main(files) == 0
    capsys.readouterr()
    T2 = T.copy()
    T2[0, 3] += 0.5
    gt.write_text("\n".join(" ".join(repr(v) for v in row) for row in T2.tolist()) + "\n")
    assert main(files) == 2
    assert "holds a finished row of correspondences / file:" in (err := capsys.readouterr().err) and "--corr/--gt" in err, err


def test_bench_training_frame_guard_follows_links(tmp_path):
    from rmbp_rs.bench.cases import training_frames_used

    kitchen = require_data("7scenes-redkitchen")
    linked = tmp_path / "kitchen"
    linked.mkdir()
    for k in range(3):
        (linked / f"frame-{k:06d}.depth.png").symlink_to(kitchen / f"frame-{k + 10:06d}.depth.png")
    assert training_frames_used((f"{linked}:0:3",), data_root=tmp_path) == f"{linked}:0:3"
    assert training_frames_used((str(linked),), data_root=tmp_path) == str(linked)
    for k in range(3):
        (linked / f"frame-{k:06d}.depth.png").unlink()
        (linked / f"frame-{k:06d}.depth.png").symlink_to(kitchen / f"frame-{k + 700:06d}.depth.png")
    assert training_frames_used((str(linked),), data_root=tmp_path) is None


def test_bench_correspondence_file_runs_ours_and_every_peer(tmp_path, rng, capsys):
    p, q, _, T = _synthetic_correspondences(rng, 600, 0.2)
    corr, gt = _write_corr(tmp_path, p, q, T)
    out = tmp_path / "out"
    status = main(["bench", "correspondences", "--corr", str(corr), "--gt", str(gt), "--out", str(out), "--workers", "1", "--quiet"])
    assert status == 0
    rows = read_rows(out / "results.jsonl")
    from rmbp_rs.bench.peers import CORRESPONDENCE_METHODS

    assert {r["method"] for r in rows} == set(CORRESPONDENCE_METHODS)
    by_method = {r["method"]: r for r in rows}
    # The file has no descriptors, so the ratio test cannot run; TEASER++ does not install here.
    assert "without descriptors" in by_method["ratio"]["error"]
    assert by_method["teaser"]["error"].startswith("cannot run: TEASER++")
    for method in ("rmbp", "rmbp-paper", "engine-ransac", "sc2pcr", "open3d-ransac-1m", "kiss-matcher"):
        row = by_method[method]
        assert row["error"] is None, row
        assert row["num_input"] == 600 and 0.1 < row["input_inlier_ratio"] < 0.3
        assert row["success"] is True, row
    assert by_method["sc2pcr"]["inlier_precision"] > 0.9 and by_method["sc2pcr"]["inlier_recall"] > 0.9
    report = (out / "report.md").read_text()
    assert f"file:{corr}" in report and "cannot run: TEASER++" in report


def test_bench_bad_input_is_a_clear_error(tmp_path, capsys):
    assert main(["bench", "correspondences", "--corr", str(tmp_path / "none.txt"), "--gt", "x", "--out", str(tmp_path)]) == 2
    assert "--corr: no such file" in capsys.readouterr().err
    (tmp_path / "c.txt").write_text("0 0 0 0 0 0\n")
    assert main(["bench", "correspondences", "--corr", str(tmp_path / "c.txt"), "--out", str(tmp_path)]) == 2
    assert "one --gt per --corr" in capsys.readouterr().err
    assert main(["bench", "registration", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path)]) == 2
    assert "is not a folder" in capsys.readouterr().err
    assert main(["bench", "report", str(tmp_path / "empty")]) == 2
    assert "no results.jsonl rows" in capsys.readouterr().err


def test_bench_refuses_training_frames(tmp_path, capsys):
    require_data("7scenes-redkitchen")
    assert main(["bench", "registration", "--data", "7scenes-redkitchen:0:100", "--out", str(tmp_path)]) == 2
    assert "reserved as MVDesc training data" in capsys.readouterr().err


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """`rmbp bench all --quick` on the 3DMatch redkitchen pair (one real pair)."""
    data = require_data("3dmatch-redkitchen")
    out = tmp_path_factory.mktemp("bench")
    status = main(
        ["bench", "all", "--data", str(data), "--quick", "--out", str(out), "--workers", "2", "--quiet",
         "--write-match-files", str(out / "match-files")]
    )
    assert status == 0
    return out


def test_pairs_cut_apart_share_no_surface(quick_run):
    """The prepared keypoints of a pair cut apart lie farther from the target's points under the
    truth than the cut (less a voxel's reach: a voxel's centroid may sit nearer than its points)."""
    from rmbp_rs.bench.cases import APART_DISTANCE, NO_OVERLAP_SPLIT, fragment_points, load_prepared, source_rows
    from rmbp_rs.stress import transform_points

    paths = [p for p in (quick_run / "cache" / "pairs").glob("*.npz") if "_apart-" in p.name]
    assert len(paths) == 1, paths
    pair = load_prepared(paths[0])
    assert pair.spec.split == NO_OVERLAP_SPLIT and pair.spec.apart == APART_DISTANCE and len(pair.gt_source) == 0
    target = fragment_points(pair.spec.kind, pair.spec.folder, pair.spec.target)
    moved = transform_points(pair.T_truth, pair.keypoints_source)
    from rmbp_rs import putative_matches

    nearest = np.sqrt(putative_matches(moved, target, mutual=False).distances)
    assert len(moved) > 500 and nearest.min() > APART_DISTANCE - np.sqrt(3) * pair.voxel_size
    rows = source_rows(pair.spec)
    whole = fragment_points(pair.spec.kind, pair.spec.folder, pair.spec.source)
    assert rows is not None and 3000 <= rows.sum() < len(whole)


def test_quick_run_writes_every_suite_rows_report_and_plots(quick_run):
    rows = read_rows(quick_run / "results.jsonl")
    assert {r["suite"] for r in rows} == set(SUITES)
    for row in rows:
        assert set(ROW_FIELDS) <= set(row), row
    registration = {r["method"]: r for r in rows if r["suite"] == "registration" and not r["case"].endswith(" apart")}
    assert registration["ours"]["error"] is None and registration["ours"]["success"] is True
    assert registration["ours"]["split"] == "3DMatch" and 0.3 < registration["ours"]["overlap"] < 1
    assert registration["open3d-ransac-100k"]["error"] is None
    assert registration["kiss-matcher"]["error"] is None
    assert registration["teaser"]["error"].startswith("cannot run:")
    # The same pair cut apart (the source's points farther than 0.3 m from the target under the
    # truth): no pose is right, so converged is wrong and success impossible.
    apart = {r["method"]: r for r in rows if r["suite"] == "registration" and r["case"].endswith(" apart")}
    assert set(apart) == set(registration)
    assert apart["ours"]["error"] is None and apart["ours"]["split"] == "NoOverlap" and apart["ours"]["overlap"] == 0
    assert apart["ours"]["converged"] is False and apart["ours"]["reason"]
    assert not any(r.get("success") or r.get("success_re_te") for r in apart.values())
    # Only the registration suite uses it: the others have no true match to work on there.
    assert not any(r["case"].endswith(" apart") for r in rows if r["suite"] != "registration")
    outliers = [r for r in rows if r["suite"] == "outliers" and r["error"] is None]
    assert {(r["truth"], r["kind"]) for r in outliers} == {(t, k) for t in ("fpfh", "nearest") for k in ("uniform", "structured", "cloud")}
    # The "nearest" true matches lie within 1 cm of their partner and get the 2 cm inlier distance.
    assert {r["distance"] for r in outliers if r["truth"] == "nearest"} == {0.02}
    # 150 true matches (or all the pair has) at each ratio: the input ratio is the one asked for.
    for r in outliers:
        assert abs(r["input_inlier_ratio"] - r["ratio"]) < 0.01, r
    # Every outlier set was written in the authors' match-file format, with its labels and truth.
    from rmbp_rs.io import read_match_file

    files = sorted((quick_run / "match-files").glob("*_1-*.txt"))
    sets = [f for f in files if not f.name.endswith((".labels.txt", ".gt.txt"))]
    assert len(sets) == 12  # 2 kinds of true matches x 3 of outliers x 2 ratios of the one pair
    for path in sets:
        written = read_match_file(path)
        labels = np.loadtxt(path.with_name(path.name.replace(".txt", ".labels.txt")))
        assert len(written.values) == len(labels) and abs(labels.mean() - (0.25 if "1-4" in path.name else 1 / 64)) < 0.01
    speed = [r for r in rows if r["suite"] == "speed"]
    assert all(r["error"] is None and r["reference_seconds"] > 0 for r in speed), speed
    report = (quick_run / "report.md").read_text()
    for heading in ("## Registration", "### Pairs that share no surface, 1 pairs", "## Correspondences", "## Outliers", "## Speed", "## Descriptors", "## HPatches", "Machine:", "Versions:", "rmbp bench all"):
        assert heading in report
    # Descriptors: FPFH runs on the 3DMatch clouds, MVDesc says why it cannot (no RGB-D frames).
    descriptors = {r["method"]: r for r in rows if r["suite"] == "descriptors"}
    assert descriptors["fpfh"]["error"] is None and descriptors["fpfh"]["putative_precision"] > 0
    assert "RGB-D frames" in descriptors["mvdesc-32"]["error"]
    hpatches = {r["method"]: r for r in rows if r["suite"] == "hpatches"}
    assert set(hpatches) == {"mvdesc-32", "tfeat", "fpfh"}
    for method in ("mvdesc-32", "tfeat"):
        assert hpatches[method]["error"] is None
        assert 0.5 < hpatches[method]["verification_map"] <= 1 and 0 < hpatches[method]["matching_map"] <= 1
    assert "not applicable" in hpatches["fpfh"]["error"]
    for plot in ("registration_recall", "correspondences", "outliers_uniform", "outliers_structured", "outliers_cloud-nearest", "speed"):
        width, height = _png_size(quick_run / "plots" / f"{plot}.png")
        assert width > 200 and height > 100
        assert f"plots/{plot}.png" in report


def test_rerun_resumes_and_report_rebuilds_from_results(quick_run, capsys):
    results = quick_run / "results.jsonl"
    rows = read_rows(results)
    # Drop two finished rows and tear the last line, as an interrupted run would leave it.
    kept = [json.dumps(r) for r in rows if r["suite"] != "descriptors"]
    dropped = len(rows) - len(kept)
    results.write_text("\n".join(kept) + "\n" + '{"suite": "regis')
    (quick_run / "report.md").unlink()
    status = main(["bench", "descriptors", "--data", str(require_data("3dmatch-redkitchen")), "--quick", "--out", str(quick_run), "--workers", "1", "--quiet"])
    assert status == 0
    assert f"{dropped} new rows" in capsys.readouterr().out
    again = read_rows(results)
    assert len(again) == len(kept) + dropped
    (quick_run / "report.md").unlink()
    assert main(["bench", "report", str(quick_run)]) == 0
    assert "## Descriptors" in (quick_run / "report.md").read_text()


def test_ray_backend_equals_the_pool(tmp_path):
    data = require_data("3dmatch-redkitchen")
    common = ["--data", str(data), "--quick", "--methods", "rmbp,rmbp-paper,mutual,engine-ransac", "--workers", "2", "--quiet"]
    assert main(["bench", "correspondences", "--out", str(tmp_path / "pool"), *common]) == 0
    assert main(["bench", "correspondences", "--out", str(tmp_path / "ray"), "--backend", "ray", *common]) == 0

    def comparable(folder: Path) -> list[dict]:
        rows = read_rows(folder / "results.jsonl")
        return sorted(({k: v for k, v in r.items() if k not in TIMING_FIELDS} for r in rows), key=lambda r: (r["case"], r["method"]))

    pool, ray = comparable(tmp_path / "pool"), comparable(tmp_path / "ray")
    assert len(pool) == 4 and pool == ray


def test_bench_refuses_a_malformed_correspondence_file_up_front(tmp_path, capsys):
    (tmp_path / "gt.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    (tmp_path / "empty.txt").write_text("")
    status = main(["bench", "correspondences", "--corr", str(tmp_path / "empty.txt"), "--gt", str(tmp_path / "gt.txt"), "--out", str(tmp_path / "o")])
    assert status == 2
    assert "holds 0 correspondences" in capsys.readouterr().err
    assert not (tmp_path / "o" / "results.jsonl").exists()
