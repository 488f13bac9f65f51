"""rmbp_rs.putative_matches against NumPy's matrix product, faiss and Open3D, side by side.

    .venv/bin/python benches/bench_matching.py [--shapes 5000x128 20000x32] [--repeats 5]
        [--open3d-repeats 1] [--open3d-budget 120] [--seed 0]

Inputs: for each shape N x D, two sets of N random unit float32 descriptors (standard normal
entries, rows L2-normalised; seeded), the source and the target.

Methods timed (median wall time of --repeats runs; all use every core by their defaults):
  * numpy matmul: `desc_source @ desc_target.T`, the bare float32 product of the same shapes: the
    floor that any exact all-pairs method pays (rmbp_rs's target: at most 1.25x of it);
  * rmbp_rs: `putative_matches(desc_source, desc_target, mutual=True)`: exact nearest neighbour
    both ways (ties by the lower index) plus the mutual filter;
  * faiss L2: `IndexFlatL2`, k=2 searches source->target and target->source, then the mutual check
    (index building included);
  * faiss IP: the same with `IndexFlatIP` on the (already normalised) vectors, the cosine variant;
  * Open3D: `registration.correspondences_from_features(f_source, f_target, mutual_filter=True)`
    on `registration.Feature` objects of data shape (D, N) float64 (conversion not timed). Runs
    predicted to exceed --open3d-budget seconds (from a run on a 1/4 subset) are skipped.
rmbp_rs's targets: <= 1.25x numpy matmul and <= 0.7x faiss (both variants).

Agreement: the fraction of rmbp_rs's mutual pairs that each other method also returns (float32
rounding can reorder near-ties in faiss and Open3D; rmbp_rs is exact on the raw vectors).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _machine import describe, timed  # noqa: E402

TARGET_VS_MATMUL = 1.25
TARGET_VS_FAISS = 0.7


def unit_descriptors(rng: np.random.Generator, n: int, dim: int) -> np.ndarray:
    x = rng.standard_normal((n, dim), dtype=np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return np.ascontiguousarray(x)



def mutual_pairs(nn_st: np.ndarray, nn_ts: np.ndarray) -> np.ndarray:
    """(M, 2) pairs (i, j) with j = nn_st[i] and i = nn_ts[j], sorted by i."""
    i = np.arange(len(nn_st))
    keep = nn_ts[nn_st] == i
    return np.stack([i[keep], nn_st[keep]], axis=1).astype(np.int64)


def faiss_mutual(faiss, index_class, source: np.ndarray, target: np.ndarray) -> np.ndarray:
    dim = source.shape[1]
    to_target = index_class(dim)
    to_target.add(target)
    to_source = index_class(dim)
    to_source.add(source)
    _, nn_st = to_target.search(source, 2)
    _, nn_ts = to_source.search(target, 2)
    return mutual_pairs(nn_st[:, 0], nn_ts[:, 0])


def agreement(reference: np.ndarray, other: np.ndarray) -> float:
    if len(reference) == 0:
        return float("nan")
    ref = {tuple(p) for p in reference.tolist()}
    return len(ref & {tuple(p) for p in np.asarray(other).tolist()}) / len(ref)


def verdict(ok: bool) -> str:
    return "met" if ok else "NOT met"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shapes", nargs="+", default=["5000x128", "20000x32"], help="N x D per shape")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--open3d-repeats", type=int, default=1)
    parser.add_argument("--open3d-budget", type=float, default=120.0, help="seconds per Open3D run, at most")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    import rmbp_rs

    try:
        import faiss
    except ImportError:
        faiss = None
    try:
        import open3d as o3d
    except ImportError:
        o3d = None

    print(describe(("numpy", "rmbp_rs", "faiss-cpu", "open3d-cpu", "open3d")))
    omp = faiss.omp_get_max_threads() if faiss is not None else "n/a"
    print(f"cores: os.cpu_count() = {os.cpu_count()}, sched_getaffinity = {len(os.sched_getaffinity(0))}; faiss OpenMP threads = {omp}")
    print(f"inputs: random unit float32 descriptors (normal entries, rows normalised), seed {args.seed}; "
          f"median of {args.repeats} runs (Open3D: {args.open3d_repeats})")
    print()

    rng = np.random.default_rng(args.seed)
    for spec in args.shapes:
        n, dim = (int(v) for v in spec.lower().split("x"))
        source, target = unit_descriptors(rng, n, dim), unit_descriptors(rng, n, dim)
        print(f"== {n} x {n} descriptors, dimension {dim} ==")
        results: dict[str, float] = {}

        # Warm-up runs (thread pools, page cache of the code) are not timed.
        _ = source[:64] @ target[:64].T
        rmbp_rs.putative_matches(source[:64], target[:64], mutual=True)

        results["numpy matmul"], _ = timed(lambda: source @ target.T, args.repeats)
        results["rmbp_rs"], ours = timed(lambda: rmbp_rs.putative_matches(source, target, mutual=True), args.repeats)
        pairs = np.asarray(ours.pairs)
        print(f"  rmbp_rs: {len(pairs)} mutual matches")
        agree: dict[str, float] = {}
        if faiss is not None:
            faiss_mutual(faiss, faiss.IndexFlatL2, source[:64], target[:64])
            results["faiss L2"], fl2 = timed(lambda: faiss_mutual(faiss, faiss.IndexFlatL2, source, target), args.repeats)
            results["faiss IP"], fip = timed(lambda: faiss_mutual(faiss, faiss.IndexFlatIP, source, target), args.repeats)
            agree["faiss L2"], agree["faiss IP"] = agreement(pairs, fl2), agreement(pairs, fip)
        if o3d is not None:
            reg = o3d.pipelines.registration

            def feature(x: np.ndarray):
                f = reg.Feature()
                f.data = np.ascontiguousarray(x.T, dtype=np.float64)
                return f

            f_source, f_target = feature(source), feature(target)
            quarter = max(1, n // 4)
            fq_s, fq_t = feature(source[:quarter]), feature(target[:quarter])
            start = time.perf_counter()
            reg.correspondences_from_features(fq_s, fq_t, mutual_filter=True)
            # KD-tree queries in high dimension are close to brute force: ~quadratic in N.
            predicted = (time.perf_counter() - start) * (n / quarter) ** 2
            if predicted <= args.open3d_budget:
                results["Open3D"], o3 = timed(
                    lambda: reg.correspondences_from_features(f_source, f_target, mutual_filter=True), args.open3d_repeats
                )
                agree["Open3D"] = agreement(pairs, np.asarray(o3))
            else:
                print(f"  Open3D: skipped, predicted {predicted:.0f} s > budget {args.open3d_budget:.0f} s")

        ours_s = results["rmbp_rs"]
        for name, seconds in results.items():
            ratio = "" if name == "rmbp_rs" else f"   rmbp_rs / {name} = {ours_s / seconds:.2f}"
            extra = f"   agreement {agree[name]:.4f}" if name in agree else ""
            print(f"  {name:14s} {seconds * 1e3:10.1f} ms{ratio}{extra}")
        checks = [(f"rmbp_rs <= {TARGET_VS_MATMUL}x numpy matmul", ours_s <= TARGET_VS_MATMUL * results["numpy matmul"])]
        for name in ("faiss L2", "faiss IP"):
            if name in results:
                checks.append((f"rmbp_rs <= {TARGET_VS_FAISS}x {name}", ours_s <= TARGET_VS_FAISS * results[name]))
        if "Open3D" in results:
            checks.append(("rmbp_rs faster than Open3D", ours_s < results["Open3D"]))
        for text, ok in checks:
            print(f"  target {text}: {verdict(ok)}")
        print()


if __name__ == "__main__":
    main()
