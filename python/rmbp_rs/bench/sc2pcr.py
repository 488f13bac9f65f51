"""SC2-PCR (Chen et al., "SC^2-PCR: A Second Order Spatial Compatibility for Efficient and Robust
Point Cloud Registration", CVPR 2022), a plain NumPy reading of the paper, as a peer for the
harness: no package of it installs from PyPI.

The steps, as the paper's section 3 names them:
1. first-order spatial compatibility: C_ij = 1 when | ||p_i - p_j|| - ||q_i - q_j|| | < d_thr;
2. second-order compatibility: SC2 = C * (C @ C) (how many matches are compatible with both);
3. seeds: the leading eigenvector of SC2 scores the matches; non-maximum suppression within
   `nms_radius` of the source points; the best `seed_ratio` of the matches are seeds;
4. consensus expansion per seed: its `k1` highest SC2 neighbours, weighted by the leading
   eigenvector of their local SC2 matrix, give a pose (weighted Kabsch); the matches within
   `inlier_distance` of it form the expanded set, refitted;
5. the hypothesis with the most inliers over all matches wins, refitted on its inliers until the set
   stops changing; its inliers are the kept matches.

Dense: C is N x N float32, so inputs above `max_matches` are refused with a clear error rather
than exhausting memory (the authors' GPU code has the same quadratic matrix).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rmbp_rs._core import InvalidInputError

__all__ = ["SC2Result", "sc2pcr"]


@dataclass(frozen=True)
class SC2Result:
    """`T_target_source` (4, 4) and `inliers` (N,) bool of the winning hypothesis."""

    T_target_source: NDArray[np.float64]
    inliers: NDArray[np.bool_]
    num_seeds: int


def _kabsch(p: NDArray[np.float64], q: NDArray[np.float64], w: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """The rigid T minimising sum w_i ||T p_i - q_i||^2 (Umeyama without scale)."""
    if w is None:
        w = np.ones(len(p))
    w = w / max(float(w.sum()), 1e-12)
    cp, cq = w @ p, w @ q
    H = (p - cp).T @ ((q - cq) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, cq - R @ cp
    return T


def _leading_eigenvector(M: NDArray[np.float32], iterations: int = 20) -> NDArray[np.float64]:
    """Power iteration from the all-ones vector (M is symmetric and non-negative)."""
    v = np.ones(M.shape[0], dtype=np.float32)
    for _ in range(iterations):
        nv = M @ v
        norm = float(np.linalg.norm(nv))
        if norm == 0.0:
            return np.zeros(M.shape[0])
        v = nv / norm
    return v.astype(np.float64)


def sc2pcr(
    points_source: NDArray[np.float64],
    points_target: NDArray[np.float64],
    *,
    inlier_distance: float,
    compatibility_distance: float | None = None,
    nms_radius: float | None = None,
    seed_ratio: float = 0.1,
    max_seeds: int = 100,
    k1: int = 30,
    max_matches: int = 12_000,
) -> SC2Result:
    """Runs SC2-PCR on matches (row i of each (N, 3) array is one match).

    `inlier_distance`: a match agrees with a pose when its residual is below it;
    `compatibility_distance` (d_thr, default `inlier_distance`) and `nms_radius` (default
    `inlier_distance`) are the paper's 3DMatch settings in units of it.
    """
    p = np.asarray(points_source, dtype=np.float64)
    q = np.asarray(points_target, dtype=np.float64)
    n = len(p)
    if p.shape != q.shape or p.ndim != 2 or p.shape[1] != 3:
        raise InvalidInputError(f"points: expected two (N, 3) arrays of one shape, got {p.shape} and {q.shape}")
    if n < 3:
        raise InvalidInputError(f"points_source: SC2-PCR needs at least 3 matches, got {n}")
    if n > max_matches:
        raise InvalidInputError(
            f"points_source: {n} matches exceed max_matches = {max_matches} of this dense NumPy reading "
            f"(its N x N compatibility matrix would take {n * n * 4 / 2**30:.1f} GiB)"
        )
    d_thr = float(compatibility_distance if compatibility_distance is not None else inlier_distance)
    radius = float(nms_radius if nms_radius is not None else inlier_distance)
    ps, qs = p.astype(np.float32), q.astype(np.float32)

    def distances(x: NDArray[np.float32]) -> NDArray[np.float32]:
        sq = np.einsum("ij,ij->i", x, x)
        return np.sqrt(np.maximum(sq[:, None] + sq[None, :] - 2.0 * (x @ x.T), 0.0))

    dist_source = distances(ps)
    C = (np.abs(dist_source - distances(qs)) < d_thr).astype(np.float32)
    np.fill_diagonal(C, 0.0)
    SC2 = C * (C @ C)

    # Seeds: eigenvector scores, local maxima within nms_radius in the source, best first.
    scores = _leading_eigenvector(SC2)
    near = dist_source < radius
    local_max = ~np.any(near & (scores[None, :] > scores[:, None]), axis=1)
    del dist_source, near, C
    candidates = np.flatnonzero(local_max)
    num_seeds = int(min(max_seeds, max(1, int(np.ceil(seed_ratio * n))), len(candidates)))
    seeds = candidates[np.argsort(-scores[candidates], kind="stable")[:num_seeds]]

    best_T, best_count = np.eye(4), -1
    k = min(k1, n)
    for seed in seeds:
        row = SC2[seed].copy()
        row[seed] = np.inf
        members = np.argsort(-row, kind="stable")[:k]
        local = SC2[np.ix_(members, members)]
        weights = _leading_eigenvector(local)
        if not np.any(weights > 0):
            weights = np.ones(k)
        T = _kabsch(p[members], q[members], weights)
        inside = np.linalg.norm(p @ T[:3, :3].T + T[:3, 3] - q, axis=1) < inlier_distance
        if np.count_nonzero(inside) >= 3:
            T = _kabsch(p[inside], q[inside])
            inside = np.linalg.norm(p @ T[:3, :3].T + T[:3, 3] - q, axis=1) < inlier_distance
        count = int(np.count_nonzero(inside))
        if count > best_count:
            best_T, best_count = T, count

    inliers = np.linalg.norm(p @ best_T[:3, :3].T + best_T[:3, 3] - q, axis=1) < inlier_distance
    for _ in range(10):
        if np.count_nonzero(inliers) < 3:
            break
        T = _kabsch(p[inliers], q[inliers])
        updated = np.linalg.norm(p @ T[:3, :3].T + T[:3, 3] - q, axis=1) < inlier_distance
        best_T = T
        if np.array_equal(updated, inliers):
            break
        inliers = updated
    return SC2Result(T_target_source=best_T, inliers=inliers, num_seeds=len(seeds))
