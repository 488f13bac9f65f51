"""What every Python benchmark shares: the machine and library versions it prints first, and its
timer."""

from __future__ import annotations

import os
import platform
import time
from importlib import metadata


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as stream:
            for line in stream:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def describe(packages: tuple[str, ...] = ("numpy", "rmbp_rs")) -> str:
    versions = []
    for package in packages:
        try:
            versions.append(f"{package} {metadata.version(package)}")
        except metadata.PackageNotFoundError:
            versions.append(f"{package} (not installed)")
    threads = {name: os.environ[name] for name in ("OMP_NUM_THREADS", "RAYON_NUM_THREADS", "OPENBLAS_NUM_THREADS") if name in os.environ}
    return (
        f"machine: {cpu_model()}, {os.cpu_count()} logical cores, {platform.system()} {platform.release()}\n"
        f"python {platform.python_version()}; {', '.join(versions)}\n"
        f"thread settings: {threads or 'defaults'}; date {time.strftime('%Y-%m-%d %H:%M')}"
    )


def timed(function, repeats: int):
    """(median wall seconds over `repeats` calls, the last call's result)."""
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    times.sort()
    middle = len(times) // 2
    return (times[middle] if len(times) % 2 else 0.5 * (times[middle - 1] + times[middle])), result
