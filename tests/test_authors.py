"""`RMBPConfig.authors()`: the authors' RMBP in the Rust engine, against a brute-force Python
oracle written from `../shared/DESIGN.md`'s step-by-step description (same kept set on the stress
generator), and its input rules."""

from __future__ import annotations

import numpy as np
import pytest

import rmbp_rs
from rmbp_rs import InvalidInputError, RMBPConfig
from rmbp_rs.cli import main
from rmbp_rs.io import read_match_file, write_match_file
from rmbp_rs.stress import match_quality
from test_rmbp import room_matches


def oracle(ps: np.ndarray, pt: np.ndarray, prior: np.ndarray | None = None, iterations: int = 20, threshold: float = 0.45):
    """The authors' graph and BP as DESIGN.md lists the steps, by brute force (repeated points
    are other points at distance 0, ties by index)."""
    n = len(ps)
    k = min(5, max(1, n // 100))
    l = int(np.clip(n // 50, 100, 500))

    def lists(points):
        d2 = ((points[:, None, :] - points[None, :, :]) ** 2).sum(-1)
        out = []
        for i in range(n):
            order = np.lexsort((np.arange(n), d2[i]))  # distance, then index
            out.append([int(j) for j in order if j != i][: l - 1])
        return out

    ls, lt = lists(ps), lists(pt)
    compatible, incompatible = [], []
    for i in range(n):
        fs, ft = set(ls[i][:k]), set(lt[i][:k])
        both = sorted(fs & ft)[:10]
        compatible += [(i, j) for j in both]
        contradicted = [j for j in sorted(fs | ft) if (j in fs and j not in lt[i]) or (j in ft and j not in ls[i])][:50]
        incompatible += [(i, j) for j in contradicted]
    edges: dict[tuple[int, int], bool] = {}
    for pairs, kind in ((compatible, True), (incompatible, False)):
        for i, j in pairs:
            edges.setdefault((min(i, j), max(i, j)), kind)
    neighbours: list[list[tuple[int, bool]]] = [[] for _ in range(n)]
    for (i, j), kind in edges.items():
        neighbours[i].append((j, kind))
        neighbours[j].append((i, kind))
    lam = np.exp(2.0 / max(1, max(len(a) for a in neighbours)))
    F = {True: np.array([[1.0, 1.0], [1.0, lam]]), False: np.array([[lam, lam], [lam, 1.0]])}
    p = np.full(n, 0.5) if prior is None else prior
    unary = np.stack([1 - p, p], axis=1)
    # messages[(i, j)] = m_ij, the message from i to j, synchronous updates.
    messages = {(i, j): np.array([0.5, 0.5]) for i in range(n) for j, _ in neighbours[i]}
    for _ in range(iterations):
        new = {}
        for i in range(n):
            incoming = {j: messages[(j, i)] for j, _ in neighbours[i]}
            for j, kind in neighbours[i]:
                h = unary[i].copy()
                for m, msg in incoming.items():
                    if m != j:
                        h = h * msg
                out = h @ F[kind]
                new[(i, j)] = out / out.sum()
        messages = new
    belief = unary.copy()
    for i in range(n):
        for j, _ in neighbours[i]:
            belief[i] = belief[i] * messages[(j, i)]
        belief[i] /= belief[i].sum()
    return belief[:, 1], belief[:, 1] >= threshold, len([e for e in edges.values() if e]), len([e for e in edges.values() if not e])


@pytest.mark.parametrize("ratio", [1 / 4, 1 / 8])
def test_authors_preset_equals_the_oracle(ratio):
    m = room_matches(ratio, seed=1)
    ps, pt = m.points_source[:1200], m.points_target[:1200]
    result = rmbp_rs.rmbp(ps, pt, config=RMBPConfig.authors())
    belief, kept, n_compatible, n_incompatible = oracle(ps, pt)
    assert (result.num_compatible, result.num_incompatible) == (n_compatible, n_incompatible)
    np.testing.assert_allclose(result.belief, belief, atol=1e-5)
    np.testing.assert_array_equal(result.inliers, kept)
    assert result.iterations == 20


def test_authors_preset_equals_the_oracle_with_repeated_points(rng):
    # Repeated rows, as the authors' published stress files have (82 of 750 rows at 1/4, the
    # first 150 true matches among them): every row stays a node, ties broken by index.
    m = room_matches(1 / 4, seed=3)
    ps, pt = m.points_source[:600].copy(), m.points_target[:600].copy()
    copies = rng.choice(600, 60, replace=False)
    ps[copies[:30]], pt[copies[:30]] = ps[copies[30:]], pt[copies[30:]]  # whole rows repeated
    ps[copies[40:50]] = ps[copies[50:]]  # a source point repeated with another target
    result = rmbp_rs.rmbp(ps, pt, config=RMBPConfig.authors())
    belief, kept, n_compatible, n_incompatible = oracle(ps, pt)
    assert (result.num_compatible, result.num_incompatible) == (n_compatible, n_incompatible)
    np.testing.assert_allclose(result.belief, belief, atol=1e-5)
    np.testing.assert_array_equal(result.inliers, kept)


def test_authors_preset_with_priors_equals_the_oracle(rng):
    m = room_matches(1 / 4, seed=2)
    ps, pt = m.points_source[:400], m.points_target[:400]
    prior = rng.uniform(0.3, 0.7, len(ps))
    result = rmbp_rs.rmbp(ps, pt, prior, config=RMBPConfig.authors())
    belief, kept, _, _ = oracle(ps, pt, prior)
    np.testing.assert_allclose(result.belief, belief, atol=1e-5)
    np.testing.assert_array_equal(result.inliers, kept)


def test_authors_preset_keeps_true_matches(demo_pair):
    from rmbp_rs.stress import stress_matches

    src, ref, T = demo_pair
    m = stress_matches(src, ref, T, inlier_ratio=1 / 4, seed=0)
    result = rmbp_rs.rmbp(m.points_source, m.points_target, config=RMBPConfig.authors())
    quality = match_quality(result.inliers, m.is_inlier)
    # Measured: IP 0.986, IR 0.96 (seed 0); the authors report 0.97 recall at 1/4 on their files.
    assert quality.inlier_precision >= 0.95 and quality.inlier_recall >= 0.9, quality


def test_authors_preset_input_rules(rng):
    with pytest.raises(InvalidInputError, match="authors' program refuses fewer"):
        rmbp_rs.rmbp(rng.random((100, 3)), rng.random((100, 3)), config=RMBPConfig.authors())
    with pytest.raises(InvalidInputError, match="algorithm"):
        RMBPConfig(algorithm="paper")
    # Fields the authors' algorithm does not read are refused, not ignored.
    import dataclasses

    for field, value in (("rigid_distance", 0.05), ("consensus_distance", 0.1), ("rigid_tolerance", 0.2)):
        with pytest.raises(InvalidInputError, match=f"RMBPConfig.{field}: expected None with algorithm='authors'"):
            dataclasses.replace(RMBPConfig.authors(), **{field: value})
    with pytest.raises(InvalidInputError, match="rigid_tolerance: expected None with algorithm='authors'"):
        RMBPConfig(algorithm="authors")  # the default's relative test is on


def test_filter_preset_authors(tmp_path):
    m = room_matches(1 / 8, seed=4)
    path = tmp_path / "m.txt"
    write_match_file(path, m.points_source, m.points_target, np.full(len(m.is_inlier), 0.5))
    assert main(["filter", str(path), "-o", str(tmp_path / "out.txt"), "--preset", "authors"]) == 0
    expected = rmbp_rs.rmbp(m.points_source, m.points_target, np.full(len(m.is_inlier), 0.5), config=RMBPConfig.authors())
    written = read_match_file(tmp_path / "out.txt")
    np.testing.assert_array_equal(written.points_source, m.points_source[expected.inliers])
