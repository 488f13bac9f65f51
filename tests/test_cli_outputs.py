"""The `rmbp` commands' outputs and options are checked before any work: no output replaces or
lands among the user's inputs, two outputs never share a path, a bad path or an option that
cannot have an effect is exit status 2 with a message naming it, and a closed standard output
is exit status 141, never a traceback or a verdict."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from rmbp_rs.cli import EXIT_BROKEN_PIPE, main


def _boom(*args, **kwargs):
    raise AssertionError("the command started its work before refusing its arguments")


@pytest.fixture
def no_work(monkeypatch):
    """Every command's work, replaced by a failure: a check that runs after it fails the test."""
    monkeypatch.setattr("rmbp_rs.cli.register.register", _boom)
    monkeypatch.setattr("rmbp_rs.cli.register._cli_input", _boom)
    monkeypatch.setattr("rmbp_rs._core.filter_match_file", _boom)
    monkeypatch.setattr("rmbp_rs.demo.run_demo", _boom)
    monkeypatch.setattr("rmbp_rs.demo.run_registration_demo", _boom)
    monkeypatch.setattr("rmbp_rs.fragments.build_fragments", _boom)


@pytest.fixture
def sequence(tmp_path):
    """A folder in the 7-Scenes layout (names only: the checks run before any frame is read)."""
    folder = tmp_path / "seq"
    folder.mkdir()
    for name in ("camera-intrinsics.txt", "frame-000600.color.png", "frame-000600.depth.png", "frame-000601.pose.txt"):
        (folder / name).write_bytes(name.encode())
    return folder


def _digest(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


@pytest.fixture
def clouds(tmp_path):
    """Two small .xyz clouds of the generated room, the second moved (a register run takes ~1 s)."""
    from rmbp_rs.demo import rotation_about, synthetic_room

    room = synthetic_room(0, density=150.0)
    T_target_source = np.eye(4)
    T_target_source[:3, :3] = rotation_about(np.array([0.0, 0.0, 1.0]), 20.0)
    T_target_source[:3, 3] = [0.3, 0.1, 0.0]
    source, target = tmp_path / "source.xyz", tmp_path / "target.xyz"
    np.savetxt(source, room)
    np.savetxt(target, room @ T_target_source[:3, :3].T + T_target_source[:3, 3])
    return str(source), str(target)


@pytest.fixture
def match_file(tmp_path):
    path = tmp_path / "m.txt"
    rng = np.random.default_rng(0)
    rows = np.hstack([rng.uniform(size=(300, 6)), np.full((300, 1), 0.5)])
    path.write_text(f"{len(rows)}\n" + "".join(" ".join(repr(v) for v in row) + "\n" for row in rows.tolist()))
    return path


# --- 1. outputs never replace or land among the inputs -------------------------------------------


@pytest.mark.parametrize(
    "option,relative",
    [
        ("--png", "seq/frame-000600.color.png"),
        ("--json", "seq/frame-000601.pose.txt"),
        ("--matches", "seq/camera-intrinsics.txt"),
        ("--ply", "seq/new.ply"),
        ("--json", "seq/../seq/new.json"),
        ("--json", "link/new.json"),
    ],
)
def test_register_refuses_outputs_inside_a_sequence_folder(sequence, tmp_path, monkeypatch, capsys, no_work, option, relative):
    monkeypatch.chdir(tmp_path)
    os.symlink(sequence, tmp_path / "link")
    before = _digest(sequence)
    assert main(["register", "seq", "seq", "--frames", "600:601", "601:602", option, relative]) == 2
    err = capsys.readouterr().err
    assert f"{option}: " in err and "inside the input folder" in err, err
    assert _digest(sequence) == before


def test_register_refuses_outputs_that_are_input_files(clouds, tmp_path, capsys, no_work):
    source, target = clouds
    os.symlink(target, tmp_path / "to-target.json")
    for option, path in (("--json", source), ("--matches", str(tmp_path / "to-target.json"))):
        assert main(["register", source, target, option, path]) == 2
        assert f"{option}: " in (err := capsys.readouterr().err) and "is an input file" in err, err
    weights = tmp_path / "weights.pt"
    weights.write_bytes(b"model")
    assert main(["register", source, target, "--descriptor", "mvdesc", "--mvdesc-weights", str(weights), "--json", str(weights)]) == 2
    assert "is an input file (--mvdesc-weights)" in capsys.readouterr().err
    assert weights.read_bytes() == b"model"


def test_fragments_refuses_an_out_dir_inside_the_sequence_or_a_file(sequence, tmp_path, capsys, no_work):
    before = _digest(sequence)
    assert main(["fragments", str(sequence), str(sequence / "fragments")]) == 2
    assert "out_dir: " in (err := capsys.readouterr().err) and "inside the input folder" in err, err
    assert main(["fragments", str(sequence), str(sequence)]) == 2
    (tmp_path / "file.txt").write_text("mine")
    for out_dir in (tmp_path / "file.txt", tmp_path / "file.txt" / "sub"):
        assert main(["fragments", str(sequence), str(out_dir)]) == 2
        assert "not a folder" in capsys.readouterr().err
    # '' is no folder (argparse would have read it as '.', the current one).
    assert main(["fragments", str(sequence), ""]) == 2
    assert "out_dir: expected a folder path, got ''" in capsys.readouterr().err
    assert _digest(sequence) == before and (tmp_path / "file.txt").read_text() == "mine"


# --- 2. two outputs on one path; '-' only where documented -------------------------------------


def test_register_refuses_two_outputs_on_one_path(clouds, tmp_path, capsys, no_work):
    source, target = clouds
    out = str(tmp_path / "o.json")
    for first, second in (("--json", "--matches"), ("--matches", "--json")):
        assert main(["register", source, target, first, out, second, out]) == 2, (first, second)
        # Named in the command's order of options (--json, --matches, --png, --ply), whatever the line's.
        assert "--matches: " in (err := capsys.readouterr().err) and "also the --json output" in err, err
    os.symlink(out, tmp_path / "same.png")
    assert main(["register", source, target, "--json", out, "--png", str(tmp_path / "same.png")]) == 2
    assert "also the --json output" in capsys.readouterr().err
    assert main(["register", source, target, "--json", "-", "--matches", "-"]) == 2
    assert "--json already writes to standard output" in capsys.readouterr().err
    assert not (tmp_path / "o.json").exists()


@pytest.mark.parametrize("option", ["--png", "--ply"])
def test_register_refuses_stdout_for_binary_outputs(clouds, tmp_path, monkeypatch, capsys, no_work, option):
    monkeypatch.chdir(tmp_path)
    assert main(["register", *clouds, option, "-"]) == 2
    assert f"{option}: '-' (standard output) is not supported" in capsys.readouterr().err
    assert not (tmp_path / "-").exists()


def test_register_writes_matches_to_stdout(clouds, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["register", *clouds, "--matches", "-"]) in (0, 1)
    lines = capsys.readouterr().out.splitlines()
    # Only the match file: N, then N rows of 8 numbers (no summary mixed in).
    assert int(lines[0]) == len(lines) - 1 > 0
    assert all(len(line.split()) == 8 for line in lines[1:])
    assert not (tmp_path / "-").exists()


def test_register_help_documents_stdout_and_formats():
    completed = subprocess.run(
        [sys.executable, "-m", "rmbp_rs", "register", "--help"], capture_output=True, text=True, timeout=120, env={**os.environ, "COLUMNS": "500"}
    )
    lines = {line.split()[0]: line for line in completed.stdout.splitlines() if line.strip().startswith("--")}
    assert "'-' for stdout" in lines["--json"] and "'-' for stdout" in lines["--matches"]
    assert "must end in .png" in lines["--png"] and "must end in .ply" in lines["--ply"]


# --- 3. folders and missing folders as outputs, before any work --------------------------------


def test_outputs_that_are_folders_are_refused_before_any_work(clouds, match_file, tmp_path, capsys, no_work):
    folder = tmp_path / "out"
    folder.mkdir()
    for argv, option in (
        (["filter", str(match_file), "-o", str(folder)], "-o/--output"),
        (["register", *clouds, "--json", str(folder)], "--json"),
        (["register", *clouds, "--ply", str(folder)], "--ply"),
        (["register", *clouds, "--matches", str(tmp_path / "new") + os.sep], "--matches"),
        (["demo", "--png", str(folder)], "--png"),
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert f"{option}: " in err and "is a folder" in err, (argv, err)
    assert list(folder.iterdir()) == []


def test_outputs_in_missing_folders_are_refused_before_any_work(clouds, match_file, tmp_path, capsys, no_work):
    missing = tmp_path / "missing"
    for argv, option in (
        (["filter", str(match_file), "-o", str(missing / "kept.txt")], "-o/--output"),
        (["register", *clouds, "--json", str(missing / "r.json")], "--json"),
        (["register", *clouds, "--png", str(missing / "r.png")], "--png"),
        (["demo", "--png", str(missing / "demo.png")], "--png"),
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert f"{option}: directory " in err and "does not exist" in err, (argv, err)
    assert not missing.exists()


def test_filter_still_reports_a_missing_input_first(tmp_path, capsys):
    assert main(["filter", str(tmp_path / "missing" / "m.txt")]) == 2
    assert "match_file: no such file" in capsys.readouterr().err


# --- 4. demo arguments -------------------------------------------------------------------------


def test_demo_refuses_bad_arguments_before_any_work(tmp_path, monkeypatch, capsys, no_work):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "garbage.txt").write_text("mine")
    foreign = tmp_path / "work" / "sequence"
    foreign.mkdir(parents=True)
    (foreign / "notes.txt").write_text("mine")
    for argv, expected in (
        (["demo", "--workdir", "garbage.txt"], "--workdir: 'garbage.txt' is a file, not a folder"),
        (["demo", "--workdir", "garbage.txt/sub"], "--workdir: 'garbage.txt/sub' is inside"),
        (["demo", "--workdir", "work"], "--workdir: "),
        (["demo", "--workdir", "work", "--png", "work/sequence/p.png"], "--workdir: "),
        (["demo", "--seed", "-1"], "--seed: expected an integer >= 0, got -1"),
        (["demo", "--stress", "--seed", "-1"], "--seed: expected an integer >= 0, got -1"),
        (["demo", "--stress", "--inlier-ratio", "1e-12"], "--inlier-ratio: expected a number in [1/10000, 1]"),
        (["demo", "--stress", "--inlier-ratio", "1/100000"], "at most 1,500,000 matches"),
        (["demo", "--stress", "--inlier-ratio", "nan"], "--inlier-ratio: "),
        (["demo", "--stress", "--inlier-ratio", "2"], "--inlier-ratio: "),
    ):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert expected in err, (argv, err)
    assert (tmp_path / "garbage.txt").read_text() == "mine" and (foreign / "notes.txt").read_text() == "mine"


def test_demo_refuses_a_picture_among_its_own_files(tmp_path, capsys, no_work):
    workdir = tmp_path / "work"
    for written in ("sequence", "cache"):
        (workdir / written).mkdir(parents=True, exist_ok=True)
        assert main(["demo", "--workdir", str(workdir), "--png", str(workdir / written / "p.png")]) == 2
        assert "which the demo writes" in capsys.readouterr().err


def test_demo_accepts_the_stress_bounds_and_a_picture_in_a_new_workdir(tmp_path, monkeypatch):
    seen = []

    class Ran(Exception):
        pass

    def record(*args, **kwargs):
        seen.append(kwargs)
        raise Ran

    monkeypatch.setattr("rmbp_rs.demo.run_demo", record)
    monkeypatch.setattr("rmbp_rs.demo.run_registration_demo", record)
    for ratio in ("1/10000", "1"):
        with pytest.raises(Ran):
            main(["demo", "--stress", "--inlier-ratio", ratio])
    # The work folder is created by the demo before the picture is written.
    with pytest.raises(Ran):
        main(["demo", "--workdir", str(tmp_path / "new"), "--png", str(tmp_path / "new" / "demo.png")])
    assert [s.get("inlier_ratio") for s in seen[:2]] == [1 / 10000, 1.0]


def test_demo_stress_bound_matches_the_stress_set():
    from rmbp_rs.cli.demo import MIN_INLIER_RATIO, STRESS_TRUE_MATCHES
    from rmbp_rs.stress import stress_matches

    assert stress_matches.__kwdefaults__["num_inliers"] == STRESS_TRUE_MATCHES
    assert round(STRESS_TRUE_MATCHES / MIN_INLIER_RATIO) == 1_500_000


# --- 5. a closed standard output ---------------------------------------------------------------


def _run_into_closed_pipe(argv, cwd):
    """Runs `rmbp ARGV` with standard output a pipe whose reader has already gone."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        completed = subprocess.run(
            [sys.executable, "-m", "rmbp_rs", *argv], stdout=write_end, stderr=subprocess.PIPE, text=True, timeout=120, cwd=cwd
        )
    finally:
        os.close(write_end)
    return completed


def test_filter_into_a_closed_pipe_is_status_141_without_traceback(match_file, tmp_path):
    completed = _run_into_closed_pipe(["filter", str(match_file), "-o", "-"], tmp_path)
    assert completed.returncode == EXIT_BROKEN_PIPE == 141, completed.stderr
    assert "Traceback" not in completed.stderr and "BrokenPipe" not in completed.stderr, completed.stderr


def test_register_into_a_closed_pipe_is_not_a_verdict(clouds, tmp_path):
    completed = _run_into_closed_pipe(["register", *clouds, "--voxel-size", "0.1"], tmp_path)
    assert completed.returncode == EXIT_BROKEN_PIPE, completed.stderr
    assert "Traceback" not in completed.stderr and "BrokenPipe" not in completed.stderr, completed.stderr


def test_main_maps_a_broken_pipe_to_141(match_file, monkeypatch):
    class ClosedPipe:
        def write(self, text):
            raise BrokenPipeError(32, "Broken pipe")

        def flush(self):
            raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(sys, "stdout", ClosedPipe())
    assert main(["filter", str(match_file), "-o", "-"]) == 141


# --- 6. output formats -------------------------------------------------------------------------


@pytest.mark.parametrize("option,name", [("--ply", "o.xyz"), ("--ply", "o.pcd"), ("--png", "o.jpg"), ("--png", "o.png.txt")])
def test_register_refuses_a_name_of_another_format(clouds, tmp_path, capsys, no_work, option, name):
    assert main(["register", *clouds, option, str(tmp_path / name)]) == 2
    assert f"{option}: " in (err := capsys.readouterr().err) and "does not end in" in err, err


def test_demo_refuses_a_picture_name_of_another_format(tmp_path, capsys, no_work):
    assert main(["demo", "--png", str(tmp_path / "demo.jpg")]) == 2
    assert "--png: " in (err := capsys.readouterr().err) and "does not end in .png" in err, err


def test_register_accepts_upper_case_suffixes(clouds, tmp_path, monkeypatch):
    class Ran(Exception):
        pass

    def ran(*args, **kwargs):
        raise Ran

    monkeypatch.setattr("rmbp_rs.cli.register.register", ran)
    with pytest.raises(Ran):
        main(["register", *clouds, "--png", str(tmp_path / "O.PNG"), "--ply", str(tmp_path / "O.Ply")])


# --- 7. options that cannot have an effect -----------------------------------------------------


@pytest.mark.parametrize(
    "argv,expected",
    [
        (["demo", "--inlier-ratio", "1/8"], "--inlier-ratio: applies to --stress only"),
        (["demo", "--stress", "--descriptor", "mvdesc"], "--descriptor: applies to the registration demo"),
        (["demo", "--stress", "--inverse"], "--inverse: applies to the registration demo"),
        (["demo", "--stress", "--workdir", "w"], "--workdir: applies to the registration demo"),
        (["demo", "--stress", "--png", "p.png"], "--png: applies to the registration demo"),
    ],
)
def test_demo_refuses_options_of_the_other_mode(tmp_path, monkeypatch, capsys, no_work, argv, expected):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert expected in capsys.readouterr().err


def test_register_refuses_frames_that_would_be_ignored(sequence, clouds, tmp_path, monkeypatch, capsys, no_work):
    monkeypatch.chdir(tmp_path)
    source, target = clouds
    for argv, expected in (
        (["seq", "seq", "--frames", "650:700", "--source-frames", "600:650"], "--frames: contradicts --source-frames 600:650"),
        (["seq", "seq", "--frames", "650:700", "--target-frames", "600:650"], "--frames: contradicts --target-frames 600:650"),
        ([source, target, "--frames", "1:5"], "--frames: neither source"),
        (["seq", target, "--frames", "1:5", "6:9"], "but target"),
        ([source, "seq", "--frames", "1:5", "6:9"], "but source"),
    ):
        assert main(["register", *argv]) == 2, argv
        assert expected in (err := capsys.readouterr().err), (argv, err)


def test_register_refuses_options_the_inputs_cannot_use(sequence, clouds, tmp_path, monkeypatch, capsys, no_work):
    monkeypatch.chdir(tmp_path)
    source, target = clouds
    for argv, expected in (
        ([source, target, "--mvdesc-weights", "X"], "--mvdesc-weights: only an MVDesc descriptor"),
        ([source, target, "--mvdesc-weights", "mvdesc-32", "--descriptor", "fpfh"], "--mvdesc-weights: "),
        ([source, target, "--max-free-space", "0.1"], "--max-free-space: the free-space test reads the depth frames"),
        (["seq", target, "--source-frames", "1:5", "--max-free-space", "0.1"], f"and target {target!r} is not one"),
    ):
        assert main(["register", *argv]) == 2, argv
        assert expected in (err := capsys.readouterr().err), (argv, err)


def test_register_keeps_the_documented_uses(sequence, clouds, tmp_path, monkeypatch):
    # Two sequence folders with one range each (README), a range for the one folder input,
    # --max-free-space with two folders or 'none' with files, weights with an MVDesc kind.
    seen = []

    def record(spec, frames, name):
        seen.append((name, frames))
        return spec

    class Ran(Exception):
        pass

    def ran(*args, **kwargs):
        raise Ran

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr("rmbp_rs.cli.register._cli_input", record)
    monkeypatch.setattr("rmbp_rs.cli.register.register", ran)
    source, target = clouds
    for argv in (
        ["seq", "seq", "--frames", "650:700", "600:650", "--max-free-space", "0.2"],
        ["seq", target, "--frames", "650:700"],
        [source, target, "--max-free-space", "none"],
        [source, target, "--descriptor", "mvdesc+fpfh", "--mvdesc-weights", "mvdesc-32"],
    ):
        with pytest.raises(Ran):
            main(["register", *argv])
    assert seen[:4] == [("source", (650, 700)), ("target", (600, 650)), ("source", (650, 700)), ("target", None)]


def test_register_json_to_stdout_still_parses(clouds, capsys):
    assert main(["register", *clouds, "--json", "-", "--voxel-size", "0.1"]) in (0, 1)
    assert "T_target_source" in json.loads(capsys.readouterr().out)


# --- 7. what a failure says ----------------------------------------------------------------------


def test_register_quiet_still_says_why_it_failed(clouds, capsys):
    # A planarity bound no support meets: a failure, whose reason --quiet used to drop.
    assert main(["register", *clouds, "--quiet", "--min-thickness", "1000"]) == 1
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.startswith("rmbp register: FAILED: ") and "lie on one plane" in captured.err


def test_demo_stress_json_is_strict_and_its_status_says_whether_it_registered(monkeypatch, capsys):
    from rmbp_rs.demo import DemoReport

    # RMBP kept fewer than 3 matches: RANSAC did not run, its errors are NaN.
    report = DemoReport(10000, 1, 1, 0, 0.0, 0.0, float("nan"), float("nan"), 0.1, 0.0, 5)
    monkeypatch.setattr("rmbp_rs.demo.run_demo", lambda **kwargs: report)
    assert main(["demo", "--stress", "--json"]) == 1
    printed = json.loads(capsys.readouterr().out, parse_constant=lambda name: pytest.fail(f"{name} is not JSON"))
    assert printed["rotation_error_deg"] is None and printed["registered"] is False
    assert main(["demo", "--stress"]) == 1
    assert "not run" in capsys.readouterr().out


@pytest.mark.parametrize("module,extra", [("open3d", "registration"), ("torch", "mvdesc")])
def test_a_missing_extra_is_named(monkeypatch, capsys, module, extra):
    import importlib.util

    def missing(*args, **kwargs):
        raise ModuleNotFoundError(f"No module named '{module}'", name=module)

    monkeypatch.setattr("rmbp_rs.demo.run_demo", missing)
    # Installed here, so a missing module is a broken install, whose traceback stays.
    with pytest.raises(ModuleNotFoundError):
        main(["demo", "--stress"])
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == module else find_spec(name, *a))
    assert main(["demo", "--stress"]) == 2
    assert f"pip install 'rmbp_rs[{extra}]'" in capsys.readouterr().err
