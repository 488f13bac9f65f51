"""`rmbp bench SUITE ...` and `rmbp bench report DIR`: parsing and printing only; the work is in
`rmbp_rs.bench.runner` and `rmbp_rs.bench.report`."""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Any

from rmbp_rs._core import InvalidInputError

__all__ = ["add_bench_command", "run_bench"]


def _methods(text: str) -> list[str]:
    names = [name.strip() for name in text.split(",") if name.strip()]
    if not names:
        raise argparse.ArgumentTypeError(f"expected method names separated by commas, got {text!r}")
    return names


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an int >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an int >= 1, got {text!r}")
    return value


def add_bench_command(subparsers: Any) -> argparse.ArgumentParser:
    from rmbp_rs.bench.cases import DEFAULT_DATA
    from rmbp_rs.bench.runner import default_workers
    from rmbp_rs.bench.suites import SUITES

    parser: argparse.ArgumentParser = subparsers.add_parser(
        "bench",
        help="the evaluation harness: registration, correspondences, outliers, speed, descriptors, hpatches",
        description="Runs a benchmark suite ('all' for every suite) on real data and writes OUT/results.jsonl "
        "(one row per case and method, appended as each finishes; a rerun skips finished rows), OUT/report.md and "
        "OUT/plots/. `rmbp bench report DIR` rebuilds the report from DIR's results alone; `rmbp bench hpatches [DIR]` "
        "runs the paper's table 1 on an HPatches sequence folder (default: hpatches-v_churchill under the data root).",
    )
    parser.add_argument("suite", choices=(*SUITES, "all", "report"), help="the suite to run, or 'report'")
    parser.add_argument("report_dir", nargs="?", default=None, help="with 'report': the results folder; with 'hpatches': the sequence folder")
    parser.add_argument(
        "--data",
        action="append",
        default=None,
        metavar="DIR[:A:B]",
        help="an RGB-D sequence folder with frames A..B-1 (cut into 50-frame fragments), or a 3DMatch folder "
        f"(cloud_bin_*.ply + gt.log); repeatable (default: {' and '.join(DEFAULT_DATA)} under the data root)",
    )
    parser.add_argument("--data-root", default=None, help="where bare --data names are looked up (default $RMBP_DATA, else ../shared/data)")
    parser.add_argument("--out", default="bench-results", help="results folder (default bench-results)")
    parser.add_argument("--methods", type=_methods, default=None, help="comma-separated methods of the suite (default all)")
    parser.add_argument("--workers", type=_positive_int, default=default_workers(), help="parallel cases (default: the core count)")
    parser.add_argument("--backend", choices=("pool", "ray"), default="pool", help="process pool (default) or Ray tasks")
    parser.add_argument("--address", default=None, help="with --backend ray: the cluster address (default: a local Ray instance)")
    parser.add_argument("--quick", action="store_true", help="each suite on a small subset (a few minutes)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the outlier sets (default 0)")
    parser.add_argument("--voxel-size", type=float, default=0.05, help="downsampling voxel in metres (default 0.05)")
    parser.add_argument("--corr", action="append", default=[], metavar="FILE", help="correspondences suite: rows x1 y1 z1 x2 y2 z2 (repeatable)")
    parser.add_argument("--gt", action="append", default=[], metavar="FILE", help="the 4x4 T mapping the first cloud into the second, one per --corr")
    parser.add_argument("--write-match-files", default=None, metavar="DIR", help="outliers suite: write every set in the authors' match-file format")
    parser.add_argument("--allow-training-frames", action="store_true", help="allow 7-Scenes redkitchen frames 0-599 (MVDesc training data)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.set_defaults(handler=run_bench)
    return parser


def _data_root(given: str | None) -> Path:
    if given is not None:
        if not given:
            raise InvalidInputError("--data-root: expected a folder, got ''")
        return Path(given)
    if os.environ.get("RMBP_DATA"):
        return Path(os.environ["RMBP_DATA"])
    for candidate in (Path.cwd() / ".." / "shared" / "data", Path(__file__).resolve().parents[3] / ".." / "shared" / "data"):
        if candidate.is_dir():
            return candidate.resolve()
    return Path("../shared/data")


def _check_outputs(args: argparse.Namespace, root: Path) -> Path:
    """--out (and --write-match-files) as paths that lie outside every input: the data root, each
    --data folder and the HPatches folder; checked before any work or folder is made."""
    from rmbp_rs.cli._outputs import is_inside

    root_named = "--data-root" if args.data_root is not None else ("$RMBP_DATA" if os.environ.get("RMBP_DATA") else "the default data root")
    inputs = [(root_named, str(root))] + [("--data", spec.split(":")[0]) for spec in (args.data or [])]
    if args.report_dir is not None:
        inputs.append(("DIR", args.report_dir))
    for option, given in (("--out", args.out), ("--write-match-files", args.write_match_files)):
        if given is None:
            continue
        if not given:
            raise InvalidInputError(f"{option}: expected a folder path, got ''")
        for name, folder in inputs:
            candidates = [Path(folder), root / folder] if name == "--data" else [Path(folder)]
            for candidate in candidates:
                if candidate.is_dir() and is_inside(given, str(candidate)):
                    raise InvalidInputError(f"{option}: {given!r} lies inside the input folder {str(candidate)!r} ({name}); the harness never writes into its data")
        if Path(given).exists() and not Path(given).is_dir():
            raise InvalidInputError(f"{option}: {given!r} is a file, not a folder")
    return Path(args.out)


def _task_settings(task: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    """What a task's figures depend on beyond its (suite, case, method) key, by the option that
    sets it: a finished row made with other values is not this run's row."""
    import hashlib

    settings: dict[str, Any] = {}
    spec = task.get("input", {})
    if spec.get("kind") == "file":
        settings["--corr/--gt"] = [hashlib.sha1(Path(path).read_bytes()).hexdigest()[:12] for path in (spec["corr"], spec["gt"])]
    elif task["suite"] not in ("speed", "hpatches"):
        settings["--voxel-size"] = args.voxel_size
    if task["suite"] == "outliers":
        settings["--seed"] = args.seed
    return settings


def run_bench(args: argparse.Namespace) -> int:
    from rmbp_rs.bench.cases import DEFAULT_DATA, NO_OVERLAP_SPLIT, discover_pairs, load_prepared, prepare_pair, training_frames_used
    from rmbp_rs.bench.report import build_report
    from rmbp_rs.bench.runner import execute, machine, plan
    from rmbp_rs.bench.suites import SUITES

    if args.suite == "report":
        if args.report_dir is None:
            raise InvalidInputError("DIR: `rmbp bench report DIR` needs the results folder")
        print(f"report: {build_report(args.report_dir)}")
        return 0
    if args.report_dir is not None and args.suite != "hpatches":
        raise InvalidInputError(f"{args.report_dir!r}: only `rmbp bench report` and `rmbp bench hpatches` take a folder argument; use --out")
    if args.suite == "hpatches" and args.report_dir is not None and not Path(args.report_dir).is_dir():
        raise InvalidInputError(f"DIR: no such HPatches sequence folder {args.report_dir!r}")
    if len(args.corr) != len(args.gt):
        raise InvalidInputError(f"--gt: expected one --gt per --corr, got {len(args.corr)} --corr and {len(args.gt)} --gt")
    for flag, paths in (("--corr", args.corr), ("--gt", args.gt)):
        for path in paths:
            if not Path(path).is_file():
                raise InvalidInputError(f"{flag}: no such file {path!r}")
    from rmbp_rs.bench.suites import read_correspondence_file

    for corr, gt in zip(args.corr, args.gt):
        read_correspondence_file(corr, gt)  # a malformed file is a clear error now, not a row per method
    if not (args.voxel_size > 0):
        raise InvalidInputError(f"--voxel-size: expected a positive number, got {args.voxel_size!r}")
    if args.suite == "all" and args.methods is not None:
        raise InvalidInputError("--methods: names one suite's methods; with 'all' every suite runs all of its own")
    suites = list(SUITES) if args.suite == "all" else [args.suite]
    if args.methods is not None:
        plan(args.suite, [], methods=args.methods, quick=args.quick)  # unknown names fail here, before any folder is made
    root = _data_root(args.data_root)
    out = _check_outputs(args, root)
    out.mkdir(parents=True, exist_ok=True)
    # Only the correspondence files were asked for: no pairs to prepare.
    files_only = args.data is None and bool(args.corr) and suites == ["correspondences"]
    needs_pairs = any(s not in ("speed", "hpatches") for s in suites) and not files_only
    prepared: list[tuple[Any, Path]] = []
    true_counts: dict[str, int] = {}
    if needs_pairs:
        specs = tuple(args.data) if args.data else DEFAULT_DATA
        training = training_frames_used(specs, data_root=root)
        if training is not None and not args.allow_training_frames:
            raise InvalidInputError(
                f"--data: {training!r} reads 7-Scenes redkitchen frames 0-599, reserved as MVDesc training data; "
                "evaluate on frames 600-999 (or pass --allow-training-frames for a figure that is not a result)"
            )
        # Only the registration suite registers pairs cut apart (the verdict's test).
        pairs = discover_pairs(specs, data_root=root, cut_apart="registration" in suites)
        if not any(pair.split != NO_OVERLAP_SPLIT for pair in pairs):
            raise InvalidInputError(f"--data: {list(specs)} hold no pair with ground-truth overlap above 10%")
        if args.quick:
            # Only the pairs the quick subset will use are prepared (one pair can take a minute);
            # `plan` picks the same ones again from them.
            from rmbp_rs.bench.runner import _quick_pairs

            pairs = [spec for spec, _ in _quick_pairs([(spec, None) for spec in pairs])]  # type: ignore[misc]
        for number, pair in enumerate(pairs, start=1):
            if not args.quiet:
                print(f"[prepare {number}/{len(pairs)}] {pair.name} ({pair.split}, overlap {pair.overlap:.2f})", file=sys.stderr, flush=True)
            path = prepare_pair(pair, out, voxel_size=args.voxel_size)
            prepared.append((pair, path))
            if "outliers" in suites:
                true_counts[pair.name] = int(load_prepared(path).is_true.sum())
    tasks = []
    for suite in suites:
        tasks += plan(
            suite,
            prepared,
            methods=args.methods if args.suite != "all" else None,
            quick=args.quick,
            corr_files=list(zip(args.corr, args.gt)),
            seed=args.seed,
            match_files=args.write_match_files,
            true_counts=true_counts,
            out_dir=out,
            data_root=root,
            hpatches_dir=args.report_dir if args.suite == "hpatches" else None,
        )
    run = {
        "started": time.strftime("%Y-%m-%d %H:%M:%S"),
        "command": "rmbp " + " ".join(shlex.quote(a) for a in getattr(args, "argv", ["bench", args.suite])),
        "suites": suites,
        "workers": args.workers,
        "backend": args.backend,
        "quick": args.quick,
        "machine": machine(),
    }
    with (out / "runs.jsonl").open("a", encoding="utf-8") as stream:
        stream.write(json.dumps(run) + "\n")
    # A method named twice, or the same --data twice, is one case: one row each.
    tasks = list({(t["suite"], t["case"], t["method"]): t for t in reversed(tasks)}.values())[::-1]
    for task in tasks:
        task["settings"] = _task_settings(task, args)
    try:
        rows = execute(tasks, out, workers=args.workers, backend=args.backend, address=args.address, progress=not args.quiet)
    except KeyboardInterrupt:
        from rmbp_rs.bench.runner import read_rows

        print(f"\ninterrupted: {len(read_rows(out / 'results.jsonl'))} rows kept in {str(out)!r}; rerun the same command to continue", file=sys.stderr)
        return 130
    report = build_report(out)
    failed = sum(1 for row in rows if row.get("error"))
    print(f"rmbp bench: {len(rows)} new rows ({failed} with an error), {len(tasks) - len(rows)} already done; report: {report}")
    return 0
