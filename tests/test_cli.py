"""The `rmbp` command: filter reads and writes the authors' match-file format; demo runs."""

from __future__ import annotations

import decimal
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import rmbp_rs
from rmbp_rs import RMBPConfig
from rmbp_rs.cli import main
from rmbp_rs.io import format_match_file, read_match_file, write_match_file
from test_rmbp import room_matches


@pytest.fixture
def match_file(tmp_path):
    matches = room_matches(1 / 8, seed=5)
    path = tmp_path / "matches.txt"
    prior = np.full(len(matches.is_inlier), 0.5)
    write_match_file(path, matches.points_source, matches.points_target, prior)
    return path, matches


def test_filter_writes_kept_matches_with_beliefs(match_file, tmp_path, capsys):
    path, matches = match_file
    before = path.read_bytes()
    out = tmp_path / "kept.txt"
    assert main(["filter", str(path), "-o", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    kept = read_match_file(out)
    assert summary["num_kept"] == len(kept.values) > 0
    assert summary["num_matches"] == len(matches.is_inlier)
    assert {"iterations", "converged", "seconds", "num_compatible", "num_incompatible"} <= summary.keys()
    # Same as the library call, beliefs in the last column.
    result = rmbp_rs.rmbp(matches.points_source, matches.points_target, np.full(len(matches.is_inlier), 0.5))
    np.testing.assert_array_equal(kept.points_source, matches.points_source[result.inliers])
    np.testing.assert_array_equal(kept.values, result.belief[result.inliers])
    assert path.read_bytes() == before  # the input is untouched


def test_filter_belief_threshold(match_file, tmp_path):
    path, _ = match_file
    loose, strict = tmp_path / "loose.txt", tmp_path / "strict.txt"
    assert main(["filter", str(path), "-o", str(loose), "--belief-threshold", "0.1"]) == 0
    assert main(["filter", str(path), "-o", str(strict), "--belief-threshold", "0.9"]) == 0
    assert len(read_match_file(loose).values) >= len(read_match_file(strict).values)
    assert (read_match_file(strict).values >= 0.9).all()


def test_filter_default_output_and_refuses_to_overwrite_input(match_file, capsys):
    path, _ = match_file
    assert main(["filter", str(path)]) == 0
    assert Path(f"{path}.rmbp.txt").exists()
    before = path.read_bytes()
    assert main(["filter", str(path), "-o", str(path)]) == 2
    assert "input" in capsys.readouterr().err
    assert path.read_bytes() == before


@pytest.mark.parametrize(
    "content,match",
    [
        ("", "empty"),
        ("3\n0 0 0 1 1 1 0.5\n", "N = 3 but 1"),
        ("2\n0 0 0 1 1 1 0.5\n0 0 0 1 1 1\n", "line 3 has 6 fields, expected 7 as the first match line"),
        ("1\n0 0 0 1 1 1\n", "line 2 has 6 fields, expected 7 .* or 8"),
        ("2\n0 0 0 1 1 1 0.5 0.9\n0 0 0 1 1 1 0.5\n", "line 3 has 7 fields, expected 8"),
        ("1\n0 0 0 1 1 x 0.5\n", "not numeric"),
        ("abc\n", "first line"),
        ("2\n0 0 0 1 1 1 0.5\n0 0 nan 1 1 1 0.5\n", "non-finite"),
        ("2\n0 0 0 1 1 1 1.5\n1 0 0 1 1 1 0.5\n", "prior.*1.5"),
        ("2\n0 0 0 1 1 1 0.5\n1 0 0 1 1 1e200 0.5\n", "points_target: 1e200 .*at most 1e150"),
    ],
)
def test_filter_bad_files(tmp_path, capsys, content, match):
    path = tmp_path / "bad.txt"
    path.write_text(content)
    assert main(["filter", str(path), "-o", str(tmp_path / "out.txt")]) == 2
    err = capsys.readouterr().err
    assert "error" in err
    import re

    assert re.search(match, err), err
    assert not (tmp_path / "out.txt").exists()


def test_filter_missing_file(tmp_path, capsys):
    assert main(["filter", str(tmp_path / "nope.txt")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_stress_demo_runs():
    completed = subprocess.run([sys.executable, "-m", "rmbp_rs", "demo", "--stress", "--json"], capture_output=True, text=True, timeout=120)
    assert completed.returncode == 0, completed.stderr
    report = json.loads(completed.stdout)
    # A smoke test of the command (the acceptance bar is tests/test_stress.py): measured 118 of 150.
    assert report["num_kept_true"] > 0.7 * report["num_true"]
    assert report["rotation_error_deg"] < 2.0 and report["translation_error"] < 0.05


@pytest.mark.parametrize("command", ["demo", "filter", "register", "fragments", "bench", "train-mvdesc"])
def test_every_command_loads_first_in_a_fresh_process(command):
    # `main` imports only the command asked for; each must load on its own (no import cycle).
    completed = subprocess.run([sys.executable, "-m", "rmbp_rs", command, "--help"], capture_output=True, text=True, timeout=120)
    assert completed.returncode == 0, completed.stderr
    assert "usage: rmbp " + command in completed.stdout


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=7, max_size=7))
def test_match_file_floats_are_python_repr_and_round_trip(row):
    # The engine writes match files; each float must read back to the same double, spelled as
    # Python's repr spells it (what the Python writer did before): the same shortest digits,
    # except where two spellings are equally short and equally near the double (562949953421312.25
    # is 562949953421312.2 to Python, which rounds the tie to even, and .3 to Rust's formatter).
    values = np.array(row, dtype=np.float64)
    text = format_match_file(values[None, 0:3], values[None, 3:6], values[None, 6:7])
    head, body = text.split("\n", 1)
    tokens = body.split()
    assert head == "1" and len(tokens) == 7 and body.count("\t") == 2 and body.endswith("\n")
    for token, value in zip(tokens, row):
        assert float(token) == value and len(token) == len(repr(value)), (token, repr(value))
        if token != repr(value):
            # Only the mantissa's last digit may differ, by one, and only in such a tie.
            (mine, _, power), (python, _, python_power) = token.partition("e"), repr(value).partition("e")
            assert power == python_power and mine[:-1] == python[:-1] and abs(int(mine[-1]) - int(python[-1])) == 1, (token, repr(value))
            low, high = sorted((decimal.Decimal(token), decimal.Decimal(repr(value))))
            with decimal.localcontext(decimal.Context(prec=1000)):
                assert decimal.Decimal(value) - low == high - decimal.Decimal(value), (token, repr(value))


def test_match_file_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(3)
    p, q = rng.normal(size=(50, 3)) * 10.0 ** rng.integers(-8, 8, size=(50, 1)), rng.normal(size=(50, 3))
    values = rng.uniform(0, 1, 50)
    write_match_file(tmp_path / "m.txt", p, q, values)
    back = read_match_file(tmp_path / "m.txt")
    assert np.array_equal(back.points_source, p) and np.array_equal(back.points_target, q) and np.array_equal(back.values, values)
    # A mask as the values is 0/1 priors.
    write_match_file(tmp_path / "mask.txt", p[:3], q[:3], np.array([True, False, True]))
    assert read_match_file(tmp_path / "mask.txt").values.tolist() == [1.0, 0.0, 1.0]


@pytest.mark.parametrize(
    "points_source,points_target,values,match",
    [
        # 12 numbers read as 4 points of 3 would have been written without a word.
        (np.arange(12.0).reshape(6, 2), np.arange(12.0).reshape(6, 2), np.full(4, 0.5), r"points_source: expected shape \(N, 3\)"),
        (np.full((4, 3), np.nan), np.zeros((4, 3)), np.full(4, 0.5), "points_source: non-finite value .*nan"),
        (np.zeros((4, 3)), np.zeros((5, 3)), np.full(4, 0.5), r"points_target: expected shape \(4, 3\)"),
        (np.zeros((2, 3)), np.zeros((2, 3)), np.array([7.0, -3.0]), r"values: value .*7.0.* outside \[0.0, 1.0\]"),
        (np.zeros((2, 3)), np.zeros((2, 3)), np.full(3, 0.5), r"values: expected shape \(2,\)"),
    ],
)
def test_match_file_writer_refuses_what_the_reader_or_filter_would(tmp_path, points_source, points_target, values, match):
    with pytest.raises(rmbp_rs.InvalidInputError, match=match):
        write_match_file(tmp_path / "m.txt", points_source, points_target, values)
    assert not (tmp_path / "m.txt").exists()


def test_match_file_errors_give_the_line_in_the_file(tmp_path):
    path = tmp_path / "gaps.txt"
    path.write_text("2\n\n0 0 0 1 1 1 0.5\n\n0 0 0 1 1\n")
    with pytest.raises(rmbp_rs.InvalidInputError, match=r"gaps.txt.*line 5 has 5 fields"):
        read_match_file(path)


def test_filter_of_a_single_match_says_why(tmp_path, capsys):
    path = tmp_path / "one.txt"
    path.write_text("1\n0 0 0 1 1 1 0.5\n")
    assert main(["filter", str(path), "-o", str(tmp_path / "out.txt")]) == 2
    assert "at least 2" in capsys.readouterr().err


def test_filter_matches_the_in_process_call(match_file, tmp_path):
    # The command's own parse-filter-format path must keep what `rmbp_rs.rmbp` keeps on the same rows.
    path, _ = match_file
    for preset in ("rmbp_rs", "authors"):
        out = tmp_path / f"{preset}.txt"
        assert main(["filter", str(path), "-o", str(out), "--preset", preset]) == 0
        rows = read_match_file(path)
        config = RMBPConfig.authors() if preset == "authors" else RMBPConfig()
        expected = rmbp_rs.rmbp(rows.points_source, rows.points_target, rows.values, config=config)
        kept = read_match_file(out)
        assert np.array_equal(kept.points_source, rows.points_source[expected.inliers])
        assert np.array_equal(kept.values, expected.belief[expected.inliers])


def test_filter_command_never_imports_numpy_or_dataclasses(match_file, tmp_path):
    # Each of these was a measured part of the command's start-up (benches/RESULTS.md): NumPy
    # ~0.1 s, dataclasses with inspect ~25 ms, typing, pathlib and shutil a few ms each.
    path, _ = match_file
    heavy = ("numpy", "dataclasses", "inspect", "typing", "pathlib", "shutil", "json")
    for flags in ([], ["--belief-threshold", "0.6", "--rigid-tolerance", "0.1", "--consensus", "0.2"]):
        code = (
            "import sys; from rmbp_rs.cli import main; "
            f"status = main(['filter', {str(path)!r}, '-o', {str(tmp_path / 'o.txt')!r}, *{flags!r}]); "
            f"loaded = sorted(set({heavy!r}) & set(sys.modules)); "
            "assert not loaded, f'imported {loaded}'; sys.exit(status)"
        )
        completed = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
        assert completed.returncode == 0, completed.stderr


def test_filter_command_defaults_are_the_config_defaults():
    # `rmbp filter` starts from the engine's defaults (no config dataclass); they must be
    # RMBPConfig()'s, key by key, or the command and the Python call would filter differently.
    from rmbp_rs import _core

    assert _core.default_rmbp_options() == RMBPConfig()._engine_options()


def test_filter_command_checks_its_values_by_field(match_file, capsys):
    path, _ = match_file
    for flag, value, field in [
        ("--belief-threshold", "1.5", "belief_threshold"),
        ("--belief-threshold", "nan", "belief_threshold"),
        ("--rigid-tolerance", "0", "rigid_distance"),
        ("--consensus", "-0.1", "consensus_distance"),
        ("--consensus", "inf", "consensus_distance"),
    ]:
        assert main(["filter", str(path), flag, value]) == 2
        assert f"RMBPConfig.{field}" in capsys.readouterr().err
    assert main(["filter", str(path), "--preset", "authors", "--belief-threshold", "-1"]) == 2
    assert "RMBPConfig.belief_threshold" in capsys.readouterr().err


# `rmbp filter` reads plain command lines without argparse (`fast_arguments`); it must read them as
# argparse does, and leave everything else to argparse.
FAST_COMMAND_LINES = [
    ["m.txt"],
    ["m.txt", "-o", "out.txt"],
    ["-o", "-", "m.txt"],
    ["m.txt", "--output=o.txt", "--json"],
    ["m.txt", "--belief-threshold", "0.6", "--belief-threshold=0.7"],
    ["--rigid-tolerance", "0.1", "m.txt", "--consensus", "2e-2"],
    ["m.txt", "--scale-free"],
    ["m.txt", "--ranks-only", "--preset", "authors"],
    ["m.txt", "--preset=rmbp_rs", "--json", "--json"],
    ["m.txt", "--belief-threshold", "nan"],
    ["a=b.txt"],
    ["-"],
    ["m.txt", "--output="],
]
ARGPARSE_COMMAND_LINES = [
    [],
    ["m.txt", "x.txt"],
    ["-h"],
    ["m.txt", "--help"],
    ["m.txt", "--bel", "0.6"],
    ["m.txt", "--rigid-tolerance", "-1"],
    ["m.txt", "--belief-threshold", "abc"],
    ["m.txt", "--preset", "other"],
    ["m.txt", "-o"],
    ["m.txt", "--json=1"],
    ["--", "m.txt"],
    ["m.txt", "-oout.txt"],
    ["m.txt", "-o=out.txt"],
    ["m.txt", "--unknown"],
    ["m.txt", "-o", "--json"],
]


def _argparse_filter_arguments(argv):
    from rmbp_rs.cli._parser import parser

    namespace = vars(parser("filter").parse_args(["filter", *argv]))
    return {key: value for key, value in namespace.items() if key != "handler"}


@pytest.mark.parametrize("argv", FAST_COMMAND_LINES, ids=" ".join)
def test_filter_fast_arguments_read_as_argparse(argv):
    from rmbp_rs.cli.filter import fast_arguments

    fast = vars(fast_arguments(argv))
    assert fast.pop("handler") is not None
    expected = _argparse_filter_arguments(argv)
    # NaN != NaN: compare its text.
    assert {k: repr(v) for k, v in fast.items()} == {k: repr(v) for k, v in expected.items()}


@pytest.mark.parametrize("argv", ARGPARSE_COMMAND_LINES, ids=lambda argv: " ".join(argv) or "(none)")
def test_filter_fast_arguments_leave_the_rest_to_argparse(argv):
    from rmbp_rs.cli.filter import fast_arguments

    assert fast_arguments(argv) is None


def test_filter_fast_arguments_know_every_option_of_the_parser():
    from rmbp_rs.cli import filter as command
    from rmbp_rs.cli._parser import parser

    subparsers = next(a for a in parser("filter")._actions if a.dest == "command")
    actions = [a for a in subparsers.choices["filter"]._actions if a.option_strings and a.dest != "help"]
    assert {s for a in actions for s in a.option_strings} == set(command._VALUED) | set(command._FLAGS)
    assert {a.dest: a.default for a in actions} == command._DEFAULTS
    for action in actions:
        for option in action.option_strings:
            if option in command._FLAGS:
                assert action.nargs == 0 and command._FLAGS[option] == action.dest
            else:
                assert command._VALUED[option][0] == action.dest and (action.type or str) is command._VALUED[option][1]


def test_filter_command_line_does_not_import_argparse(match_file, tmp_path):
    path, _ = match_file
    code = (
        "import sys; from rmbp_rs.cli import main; "
        f"status = main(['filter', {str(path)!r}, '-o', {str(tmp_path / 'o.txt')!r}, '--scale-free']); "
        "assert 'argparse' not in sys.modules and 're' not in sys.modules, sorted(sys.modules); sys.exit(status)"
    )
    completed = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert completed.returncode == 0, completed.stderr
