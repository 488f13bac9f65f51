"""Plans a suite's tasks and runs them: a process pool or Ray, results appended to
`OUT/results.jsonl` one row as each finishes, finished (suite, case, method) rows skipped on a
rerun, a progress bar with each case's status on stderr.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import platform
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any, Iterable, Sequence

from rmbp_rs._core import InvalidInputError
from rmbp_rs.bench.cases import NO_OVERLAP_SPLIT, PairSpec
from rmbp_rs.bench.peers import CORRESPONDENCE_METHODS, REGISTRATION_METHODS, peer_versions
from rmbp_rs.bench.suites import OUTLIER_KINDS, OUTLIER_METHODS, OUTLIER_RATIOS, OUTLIER_TRUTHS, SUITES, run_task

__all__ = ["execute", "machine", "plan", "read_rows"]

SPEED_SIZES = {
    "putative_matches": (1000, 5000, 20000),
    "ransac": (1000, 10000),
    "rmbp": (5000, 50000, 500000),
    # The issue's match file: 38,550 rows, the size of the authors' largest stress file.
    "rmbp-filter-cli": (38550,),
}
SPEED_SIZES_QUICK = {"putative_matches": (1000,), "ransac": (1000,), "rmbp": (5000,), "rmbp-filter-cli": (5000,)}
OUTLIER_PAIRS, OUTLIER_PAIRS_QUICK = 3, 1
QUICK_PAIRS = 3
QUICK_RATIOS = (1 / 4, 1 / 64)


def _pick(methods: Sequence[str] | None, known: Iterable[str], suite: str) -> list[str]:
    known = list(known)
    if methods is None:
        return known
    unknown = [m for m in methods if m not in known]
    if unknown:
        raise InvalidInputError(f"--methods: {', '.join(unknown)} {'is not a' if len(unknown) == 1 else 'are not'} {suite} method{'' if len(unknown) == 1 else 's'}; choose from {', '.join(known)}")
    return list(dict.fromkeys(methods))


def _quick_pairs(pairs: list[tuple[PairSpec, Path]]) -> list[tuple[PairSpec, Path]]:
    """A few pairs, both overlap splits where the data has them, and one pair that shares no
    surface (the registration suite's only)."""
    overlapping = [p for p in pairs if p[0].split != NO_OVERLAP_SPLIT]
    chosen = [next(p for p in overlapping if p[0].split == split) for split in ("3DMatch", "3DLoMatch") if any(q[0].split == split for q in overlapping)]
    for pair in overlapping:
        if len(chosen) >= QUICK_PAIRS:
            break
        if pair not in chosen:
            chosen.append(pair)
    return chosen + [p for p in pairs if p[0].split == NO_OVERLAP_SPLIT][:1]


def plan(
    suite: str,
    pairs: list[tuple[PairSpec, Path]],
    *,
    methods: Sequence[str] | None = None,
    quick: bool = False,
    corr_files: Sequence[tuple[str, str]] = (),
    seed: int = 0,
    match_files: str | None = None,
    true_counts: dict[str, int] | None = None,
    out_dir: Path | None = None,
    data_root: Path | None = None,
    hpatches_dir: str | None = None,
) -> list[dict[str, Any]]:
    """The (case, method) tasks of `suite` over the prepared pairs (and correspondence files).

    `out_dir` holds the descriptors suite's cache; `data_root` is where TFeat's weights
    (`tfeat/tfeat-liberty.params`) and the default HPatches sequence (`hpatches-v_churchill`) are.
    """
    from rmbp_rs.bench.descriptors import DESCRIPTOR_METHODS
    from rmbp_rs.bench.hpatches import HPATCHES_METHODS

    if suite not in SUITES:
        raise InvalidInputError(f"SUITE: expected one of {', '.join(SUITES)}, got {suite!r}")
    if quick:
        pairs = _quick_pairs(pairs)
    if suite != "registration":
        # Pairs that share no surface test a verdict; they have no true match to filter or describe.
        pairs = [p for p in pairs if p[0].split != NO_OVERLAP_SPLIT]
    tasks: list[dict[str, Any]] = []

    def add(case: str, method: str, requires: str | None, payload: dict[str, Any]) -> None:
        tasks.append({"suite": suite, "case": case, "method": method, "requires": requires, "input": payload})

    if suite == "registration":
        for method in _pick(methods, REGISTRATION_METHODS, suite):
            for spec, path in pairs:
                add(spec.name, method, REGISTRATION_METHODS[method][1], {"path": str(path)})
    elif suite == "correspondences":
        for method in _pick(methods, CORRESPONDENCE_METHODS, suite):
            requires = CORRESPONDENCE_METHODS[method][1]
            for spec, path in pairs:
                add(spec.name, method, requires, {"kind": "pair", "path": str(path)})
            for corr, gt in corr_files:
                add(f"file:{corr}", method, requires, {"kind": "file", "corr": corr, "gt": gt})
    elif suite == "outliers":
        # The pairs with the most true matches carry the paper's 150 true matches best.
        counts = true_counts or {}
        ranked = sorted(pairs, key=lambda item: -counts.get(item[0].name, 0))[: OUTLIER_PAIRS_QUICK if quick else OUTLIER_PAIRS]
        for method in _pick(methods, OUTLIER_METHODS, suite):
            for spec, path in ranked:
                for truth in OUTLIER_TRUTHS:
                    for kind in OUTLIER_KINDS:
                        for ratio in QUICK_RATIOS if quick else OUTLIER_RATIOS:
                            payload = {"path": str(path), "pair": spec.name, "ratio": ratio, "kind": kind, "truth": truth, "seed": seed, "match_files": match_files}
                            # The "fpfh" cases keep their names, so an earlier results file resumes.
                            label = kind if truth == "fpfh" else f"{kind}-{truth}"
                            add(f"{spec.name}/{label}/1:{round(1 / ratio)}", method, None, payload)
    elif suite == "speed":
        sizes = SPEED_SIZES_QUICK if quick else SPEED_SIZES
        for stage in _pick(methods, sizes, suite):
            requires = None if stage in ("putative_matches", "rmbp-filter-cli") else "open3d"
            for size in sizes[stage]:
                # Under 0.1 s a call at 5k: 21 interleaved pairs cost 2 s, and this machine's speed
                # scatters (the 5k ratio read 2.13 to 2.50 within an hour at 5 pairs). At 500k one
                # call's time scattered by 20-40% between runs (8.1 to 11.9 us per match), which
                # went straight into the per-match ratio, so three pairs there too (about 30 s).
                repeats = 21 if size <= 5000 else (5 if size <= 50000 else 3)
                if stage == "rmbp-filter-cli":
                    # Under a second a pair, and a start-up's timing scatters more than a call's.
                    repeats = 7
                add(f"{stage}/{size}", stage, requires, {"size": size, "repeats": repeats})
    elif suite == "descriptors":
        tfeat = str((data_root or Path(".")) / "tfeat" / "tfeat-liberty.params")
        for method in _pick(methods, DESCRIPTOR_METHODS, suite):
            requires = None if method == "fpfh" else "torch"
            for spec, path in pairs:
                add(spec.name, method, requires, {"path": str(path), "out": str(out_dir or Path(".")), "tfeat": tfeat})
    else:  # hpatches
        folder = hpatches_dir or str((data_root or Path(".")) / "hpatches-v_churchill")
        tfeat = str((data_root or Path(".")) / "tfeat" / "tfeat-liberty.params")
        known = ("mvdesc-32", "tfeat", "fpfh") if quick and methods is None else HPATCHES_METHODS
        for method in _pick(methods, known, suite):
            payload = {"folder": folder, "tfeat": tfeat, "keypoints": 300 if quick else 1000}
            add(f"hpatches/{Path(folder).name}", method, "torch" if HPATCHES_METHODS[method] else None, payload)
    return tasks


def read_rows(path: Path) -> list[dict[str, Any]]:
    """The rows of a results file, one per (suite, case, method): where a key appears twice (a
    failed row, then its rerun) the later row stands. A torn last line (an interrupted write) is
    ignored; a damaged line elsewhere is an error naming it."""
    by_key: dict[tuple[str, str, str], dict[str, Any]] = {}
    if path.is_file():
        lines = path.read_text(encoding="utf-8").splitlines()
        for number, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
                key = _key(row)
            except (json.JSONDecodeError, KeyError, TypeError):
                if number == len(lines):
                    continue
                raise InvalidInputError(f"{str(path)}: line {number} is not a result row (JSON with suite, case and method): {line[:120]!r}") from None
            by_key.pop(key, None)
            by_key[key] = row
    return list(by_key.values())


def _drop_torn_tail(path: Path) -> None:
    """Cuts a last line without its newline (a run killed mid-write), so that appended rows
    start on a line of their own; every complete row is kept."""
    if not path.is_file():
        return
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        last = data[data.rfind(b"\n") + 1 :]
        try:
            json.loads(last)
        except (json.JSONDecodeError, UnicodeDecodeError):
            with path.open("r+b") as stream:
                stream.truncate(data.rfind(b"\n") + 1)
        else:
            # A whole row that only lacks its newline (a file edited by hand) is kept.
            with path.open("ab") as stream:
                stream.write(b"\n")


def _key(row: dict[str, Any]) -> tuple[str, str, str]:
    return row["suite"], row["case"], row["method"]


def machine() -> dict[str, Any]:
    """The machine a run measured on."""
    model = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as stream:
            model = next((line.split(":", 1)[1].strip() for line in stream if line.startswith("model name")), model)
    except OSError:
        pass
    memory = None
    try:
        memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError, AttributeError):
        pass
    return {
        "cpu": model,
        "cores": os.cpu_count(),
        "memory_gib": round(memory, 1) if memory else None,
        "system": f"{platform.system()} {platform.release()}",
        "python": platform.python_version(),
        "versions": peer_versions(),
    }


def _limit_threads(threads: int) -> None:
    # Each worker gets its share of the cores, so that parallel cases do not oversubscribe them
    # (rayon and OpenMP read these before their first parallel region).
    for name in ("RAYON_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[name] = str(threads)


class _Progress:
    """`[#####-----] 12/40  suite case method: ok 0.41 s` lines on stderr."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.total, self.done, self.enabled, self.start = total, 0, enabled, time.perf_counter()

    def update(self, row: dict[str, Any]) -> None:
        self.done += 1
        if not self.enabled:
            return
        width = 24
        filled = int(width * self.done / max(1, self.total))
        status = "ok" if row.get("error") is None else "ERROR " + str(row["error"]).splitlines()[0][:100]
        seconds = row.get("seconds")
        timing = f" {seconds:.2f} s" if isinstance(seconds, (int, float)) and status == "ok" else ""
        elapsed = time.perf_counter() - self.start
        print(
            f"[{'#' * filled}{'-' * (width - filled)}] {self.done}/{self.total} {elapsed:6.0f}s  "
            f"{row['suite']} {row['case']} {row['method']}: {status}{timing}",
            file=sys.stderr,
            flush=True,
        )


def execute(
    tasks: list[dict[str, Any]],
    out_dir: Path,
    *,
    workers: int,
    backend: str = "pool",
    address: str | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Runs the tasks not yet in `OUT/results.jsonl`, appending each row as it finishes; returns
    the new rows. Speed tasks run one at a time in this process, after the others, so their
    timings are not shared with other cases."""
    out_dir.mkdir(parents=True, exist_ok=True)
    results = out_dir / "results.jsonl"
    _drop_torn_tail(results)
    # A failed row is not done: a rerun (say, after the missing data was added) tries it again.
    done = {_key(row): row for row in read_rows(results) if not row.get("error")}
    for task in tasks:
        before = done.get(_key(task), {}).get("settings")
        if before is not None and "settings" in task and before != task["settings"]:
            changed = sorted(k for k in set(before) | set(task["settings"]) if before.get(k) != task["settings"].get(k))
            raise InvalidInputError(
                f"--out: {str(out_dir)!r} holds a finished row of {' / '.join(_key(task))} made with "
                + ", ".join(f"{k} {before.get(k)!r}" for k in changed)
                + "; this run asks for "
                + ", ".join(f"{k} {task['settings'].get(k)!r}" for k in changed)
                + ". A rerun keeps finished rows, so use another --out (or the same settings)"
            )
    todo = [task for task in tasks if _key(task) not in done]
    settings_of = {_key(task): task.get("settings") for task in tasks}
    timed_alone = [task for task in todo if task["suite"] == "speed"]
    shared = [task for task in todo if task["suite"] != "speed"]
    bar = _Progress(len(todo), progress)
    rows: list[dict[str, Any]] = []

    with results.open("a", encoding="utf-8") as stream:

        def record(row: dict[str, Any]) -> None:
            if settings_of.get(_key(row)) is not None:
                row["settings"] = settings_of[_key(row)]
            stream.write(json.dumps(row, default=_jsonable) + "\n")
            stream.flush()
            rows.append(row)
            bar.update(row)

        if shared:
            if backend == "ray":
                _run_ray(shared, workers, address, record)
            elif workers <= 1:
                for task in shared:
                    record(run_task(task))
            else:
                _run_pool(shared, workers, record)
        for task in timed_alone:
            record(run_task(task))
    return rows


def _jsonable(value: Any) -> Any:
    if hasattr(value, "item"):
        return value.item()
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"cannot write {type(value).__name__} to results.jsonl")


def _run_pool(tasks: list[dict[str, Any]], workers: int, record: Any) -> None:
    threads = max(1, (os.cpu_count() or 1) // workers)
    # spawn, not fork: a forked child would inherit rayon's and OpenMP's thread pools half-made.
    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_limit_threads, initargs=(threads,))
    try:
        pending = {pool.submit(run_task, task): task for task in tasks}
        while pending:
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in finished:
                task = pending.pop(future)
                try:
                    row = future.result()
                except Exception as exc:  # noqa: BLE001 - a worker that died still gives a row
                    from rmbp_rs.bench.suites import empty_row

                    row = empty_row(task)
                    row["error"] = f"worker failed: {type(exc).__name__}: {exc}"
                record(row)
    except BaseException:
        # Ctrl-C (or any failure here): the queued cases are dropped and the running workers
        # stopped at once, instead of the pool finishing every case first and then discarding it;
        # the rows already written stay, and a rerun continues from them.
        for process in list(getattr(pool, "_processes", {}).values()):
            process.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def _run_ray(tasks: list[dict[str, Any]], workers: int, address: str | None, record: Any) -> None:
    try:
        import ray
    except ImportError:
        raise InvalidInputError("--backend: 'ray' needs Ray (pip install 'rmbp_rs[ray]' or pip install ray)") from None
    threads = max(1, (os.cpu_count() or 1) // max(1, workers))
    env = {name: str(threads) for name in ("RAYON_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    started_here = not ray.is_initialized()
    if started_here:
        if address:
            ray.init(address=address, runtime_env={"env_vars": env}, log_to_driver=False)
        else:
            ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False, runtime_env={"env_vars": env})
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(run_task)
        pending = {remote.remote(task): task for task in tasks}
        while pending:
            finished, _ = ray.wait(list(pending), num_returns=1)
            for ref in finished:
                task = pending.pop(ref)
                try:
                    row = ray.get(ref)
                except Exception as exc:  # noqa: BLE001 - a lost task still gives a row
                    from rmbp_rs.bench.suites import empty_row

                    row = empty_row(task)
                    row["error"] = f"ray task failed: {type(exc).__name__}: {exc}"
                record(row)
    finally:
        if started_here:
            ray.shutdown()


def default_workers() -> int:
    return max(1, os.cpu_count() or 1)
