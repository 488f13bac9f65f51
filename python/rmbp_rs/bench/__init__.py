"""The evaluation harness behind `rmbp bench`: the field's registration benchmarks on real data,
every peer on the same inputs, one results file and one report.

    cases    the inputs: fragment pairs, ground truth, overlap splits, shared features (cached)
    peers    ours and every peer behind two signatures (registration, correspondences)
    sc2pcr   a NumPy reading of SC2-PCR (Chen et al. 2022), a peer no package provides
    suites   the six suites' tasks, one row per (case, method)
    runner   planning, the process pool or Ray, results.jsonl and resuming
    report   report.md and the plots, from the results alone
    cli      `rmbp bench`
"""

from rmbp_rs.bench.report import build_report
from rmbp_rs.bench.runner import execute, plan, read_rows
from rmbp_rs.bench.suites import SUITES, run_task

__all__ = ["SUITES", "build_report", "execute", "plan", "read_rows", "run_task"]
