"""Configuration of every engine stage: frozen dataclasses, every default and unit in this file.

Defaults of `RMBPConfig` follow the authors' implementation (zlthinker/RMBP) where the paper is
silent; `None` means "derived from the number of matches N" as documented per field.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from rmbp_rs._checks import check_bool as _check_bool
from rmbp_rs._checks import check_float as _check_float
from rmbp_rs._checks import check_int as _check_int
from rmbp_rs._checks import plain_numbers as _plain_numbers
from rmbp_rs._core import InvalidInputError

__all__ = ["RMBPConfig", "RansacConfig"]


@dataclass(frozen=True)
class RMBPConfig:
    """Robust matching by belief propagation (Zhou et al. 2018, section 4).

    Defaults were chosen on the stress protocol (150 true matches on the 3DMatch demo pair plus
    uniform outliers, tests/test_stress.py); where they differ from the paper or the authors'
    code the field says why.

    Attributes:
        k: neighbourhood size by rank for compatible edges (rank < k). `None`: 5, below N (the
            authors use min(5, 1% of N); that only differs below 500 matches, where it weakened
            the deciding round). Must be < N when given.
        l: rank beyond which two points count as far apart (min rank > l) for incompatible
            edges. `None`: clamp(2% of N, 100, 500) as the authors, but at most N / 4 and at
            least k, below N.
        max_compatible: cap on compatible edges per match.
        max_incompatible: cap on incompatible edges per match.
        lambda_: the compatibility bias λ > 1 of F+ and F-. `None`: from Simon's condition,
            exp(2 / largest degree), which guarantees convergence.
        max_iterations: most message-passing sweeps per round.
        tolerance: a round has converged when no belief moves by more than this in a sweep.
        belief_threshold: a match is kept when its inlier belief is >= this. 0.52 (the paper:
            0.5): with λ from Simon's condition beliefs stay close to 0.5, and 0.5 kept isolated
            outlier groups (precision 0.8-0.9 at inlier ratios 1/64..1/128).
        mutual_neighbors: `True`: the paper's mutual k-NN (max of both ranks < k);
            `False`: the authors' code (j among i's k nearest in both clouds).
        cascade: re-run the filter on the upper half of the beliefs, round after round, until at
            most `cascade_min_matches` remain; the last round decides. `False`: one round, as in
            the paper.
        cascade_min_matches: where the cascade stops halving.
        cascade_k: k of the cascade's halving rounds (`None`: as `k`). 16: at high outlier
            density an inlier's 5 nearest points are nearly all outliers; a wider net in the
            rounds whose only job is ranking raised recall at 1/128 from ~0.77 to ~0.9.
        cascade_max_incompatible: cap on incompatible edges per match in the halving rounds
            (`None`: as `max_incompatible`). 2: there nearly every match has many incompatible
            edges to outliers, which only adds noise to the ranking.
        refine_rounds: after the deciding round, while at least 0.5% of its matches fall below
            the threshold, drop them and re-run the round on the rest, at most this many times.
        rigid_tolerance: beyond the paper, two matches are compatible only when their point
            distances in the two clouds agree within this fraction (rigid, same-scale
            registration, the paper's setting). `None` turns it off.
        rigid_distance: the same test with an absolute tolerance in the clouds' unit: two matches
            are compatible only when their point distances in the two clouds differ by at most
            this; when set, `rigid_tolerance` is not used. Real localisation noise is a few
            millimetres whatever the distance, so a relative bound drops close true pairs (whose
            residual is a large fraction of their distance). `None` (default: the engine knows
            no unit); the pipeline sets it to `FilterConfig.rigid_distance_factor` x voxel size.
            With both `None` the filter is scale-free (ranks only, the paper).
        consensus_distance: beyond the paper, a consensus step: the kept matches become those
            within this distance (clouds' unit) of the rigid pose RANSAC finds when it samples
            mostly from RMBP's kept matches (the others weigh 0.02 each, together at most as
            much as the kept ones) and counts support over all.
            RMBP ranks; rigid geometry with a metric tolerance decides. `inliers` is then that
            consensus set (beliefs unchanged). `None` (default): RMBP's threshold decides.
        similarity_consensus: beyond the paper, the consensus step without a unit (so scale-free
            mode can have one): least median of squares finds the similarity (rotation,
            translation, scale) that RMBP's kept matches agree on, its median residual gives the
            noise scale, and the kept matches become every match within 2.19 times that (the
            99% / 50% quantiles of 3-D Gaussian residual norms) of it. RMBP's kept set stands when
            fewer than 8 are kept or the tolerance would exceed 15% of the kept points' spread
            (they do not agree on a pose). Invariant, as the beliefs, to a rigid motion or a
            uniform scale of either cloud, to swapping them and to a permutation of the matches.
            Not with `consensus_distance`. Default `False`; `RMBPConfig.scale_free()` turns it on.
        far_sample_rank: the far test's r_l (distance to the l-th nearest point) is estimated
            from a seeded subsample of fraction far_sample_rank / (l + 1), as the distance to the
            far_sample_rank-th nearest sampled point (relative rank error ~ 1/sqrt of it); a
            point with a sampled point among its k-NN lists borrows the estimate of the nearest
            such (r_l is 1-Lipschitz, and that neighbour is far closer than r_l), which saves
            the query for most points (94% of them up to 5k matches); where more than 10,000 of
            the rest would query, a few chosen in a canonical order query and their k-NN
            neighbours borrow from them (at 500k matches 11% of the points query, not about 60%). The subsample is drawn over
            a canonical order of each cloud's points (by the distances to their two nearest), not
            the row order: a permutation of the matches, a rigid motion and (scale-free mode) a
            uniform scale leave the beliefs unchanged (tests/test_rmbp_properties.py); drawn by
            row index, a permutation of 2,000 matches had moved beliefs by up to 0.29.
        far_exact_below: clouds with at most this many distinct points get the exact r_l.
        algorithm: `"rmbp_rs"` (this library's filter, the fields above) or `"authors"` (the
            authors' program, see `RMBPConfig.authors()`).
    """

    k: int | None = None
    l: int | None = None  # noqa: E741 (the paper's name)
    max_compatible: int = 10
    max_incompatible: int = 50
    lambda_: float | None = None
    max_iterations: int = 100
    tolerance: float = 1e-3
    belief_threshold: float = 0.52
    mutual_neighbors: bool = False
    cascade: bool = True
    cascade_min_matches: int = 300
    cascade_k: int | None = 16
    cascade_max_incompatible: int | None = 2
    refine_rounds: int = 5
    rigid_tolerance: float | None = 0.2
    rigid_distance: float | None = None
    consensus_distance: float | None = None
    similarity_consensus: bool = False
    far_sample_rank: int = 16
    far_exact_below: int = 0
    algorithm: str = "rmbp_rs"

    @classmethod
    def authors(cls) -> "RMBPConfig":
        """The authors' published RMBP (zlthinker/RMBP's command line; the graph and BP steps of
        `rust/src/authors.rs`): one round, one-directional k-NN lists, k = min(5, 1% of N),
        l = clamp(2% of N, 100, 500), caps 10 / 50, lambda from Simon's condition, 20 sweeps,
        belief >= 0.45. It refuses 100 matches or fewer; matches that repeat a point stay nodes
        (each other's nearest), which is how it keeps the authors' program's 149 matches on their
        published 1/4 stress file. Only `k`, `l`, the caps, `max_iterations` and `belief_threshold` apply to it."""
        return cls(k=None, l=None, max_compatible=10, max_incompatible=50, max_iterations=20, belief_threshold=0.45,
                   cascade=False, refine_rounds=0, rigid_tolerance=None, algorithm="authors")

    @classmethod
    def scale_free(cls) -> "RMBPConfig":
        """Scale-free mode: no unit anywhere, so clouds of any (and different) scales, as SfM/MVS
        reconstructions (the paper's section 5.3.2). The graph on ranks only (no rigidity test, the
        paper's evidence) and the similarity consensus step (`similarity_consensus`), which
        measures its tolerance in the data's own noise. `RMBPConfig(rigid_tolerance=None)` is the
        same filter without the consensus step: ranks only."""
        return cls(rigid_tolerance=None, rigid_distance=None, similarity_consensus=True)

    def _engine_options(self) -> dict[str, object]:
        """Every field by name: what the engine's `rmbp` and `filter_match_file` read (the
        binding's `RmbpOptions` takes the same names)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def __post_init__(self) -> None:
        owner = "RMBPConfig"
        if self.algorithm not in ("rmbp_rs", "authors"):
            raise InvalidInputError(f"{owner}.algorithm: expected 'rmbp_rs' or 'authors', got {self.algorithm!r}")
        _check_int(owner, "k", self.k, 1, optional=True)
        _check_int(owner, "l", self.l, 1, optional=True)
        _check_int(owner, "max_compatible", self.max_compatible, 0)
        _check_int(owner, "max_incompatible", self.max_incompatible, 0)
        _check_float(owner, "lambda_", self.lambda_, low=1.0, low_open=True, optional=True)
        _check_int(owner, "max_iterations", self.max_iterations, 1)
        _check_float(owner, "tolerance", self.tolerance, low=0.0, low_open=True)
        _check_float(owner, "belief_threshold", self.belief_threshold, low=0.0, high=1.0)
        _check_bool(owner, "mutual_neighbors", self.mutual_neighbors)
        _check_bool(owner, "cascade", self.cascade)
        _check_int(owner, "cascade_min_matches", self.cascade_min_matches, 2)
        _check_int(owner, "cascade_k", self.cascade_k, 1, optional=True)
        _check_int(owner, "cascade_max_incompatible", self.cascade_max_incompatible, 0, optional=True)
        _check_int(owner, "refine_rounds", self.refine_rounds, 0)
        _check_float(owner, "rigid_tolerance", self.rigid_tolerance, low=0.0, low_open=True, optional=True)
        _check_float(owner, "rigid_distance", self.rigid_distance, low=0.0, low_open=True, optional=True)
        _check_float(owner, "consensus_distance", self.consensus_distance, low=0.0, low_open=True, optional=True)
        _check_bool(owner, "similarity_consensus", self.similarity_consensus)
        if self.similarity_consensus and self.consensus_distance is not None:
            raise InvalidInputError(
                f"RMBPConfig.consensus_distance: expected None when similarity_consensus is on (one consensus step at a time), got {self.consensus_distance!r}"
            )
        if self.algorithm == "authors" and self.similarity_consensus:
            raise InvalidInputError("RMBPConfig.similarity_consensus: expected False with algorithm='authors' (the authors' algorithm has no consensus step), got True")
        # The authors' engine reads none of these; accepting them would run a filter other than
        # the one the config says (the CLI's --preset authors refuses the same flags).
        for name in ("rigid_tolerance", "rigid_distance", "consensus_distance"):
            if self.algorithm == "authors" and getattr(self, name) is not None:
                raise InvalidInputError(
                    f"RMBPConfig.{name}: expected None with algorithm='authors' (the authors' algorithm has no rigidity "
                    f"test and no consensus step; RMBPConfig.authors() sets them so), got {getattr(self, name)!r}"
                )
        _check_int(owner, "far_sample_rank", self.far_sample_rank, 1)
        _check_int(owner, "far_exact_below", self.far_exact_below, 0)
        if self.k is not None and self.l is not None and self.l < self.k:
            raise InvalidInputError(f"RMBPConfig.l: expected l >= k = {self.k}, got {self.l!r}")
        _plain_numbers(self)


@dataclass(frozen=True)
class RansacConfig:
    """RANSAC for a rigid transform from 3-point samples (Open3D's `RANSACConvergenceCriteria`).

    Attributes:
        max_iterations: most 3-point hypotheses drawn.
        confidence: stop early once the chance of having missed an all-inlier sample is below
            1 - confidence, given the best inlier ratio so far. 1.0 never stops early.
        seed: seed of the sampler; the same seed gives the same result for any thread count.
        refit: refit the best hypothesis by least squares on all its inliers, until the inlier
            set stops changing.
        edge_length_ratio: Open3D's edge-length pre-check: a sample is discarded unless, for each
            of its three edges, the shorter of the source and target lengths is at least this
            fraction of the longer. `None` turns it off.
        num_hypotheses: how many distinct hypotheses to report (`RansacResult.hypotheses`), best
            first, each refitted. Two are the same when they move no point of the source's
            bounding sphere apart by more than `max_correspondence_distance`. For callers that
            verify candidates by another criterion (the pipeline's geometric fitness); more than 1
            weakens the scoring cut-off, so RANSAC gets slower.
    """

    max_iterations: int = 100_000
    confidence: float = 0.999
    seed: int = 0
    refit: bool = True
    edge_length_ratio: float | None = 0.9
    num_hypotheses: int = 1

    def __post_init__(self) -> None:
        owner = "RansacConfig"
        _check_int(owner, "max_iterations", self.max_iterations, 1)
        _check_float(owner, "confidence", self.confidence, low=0.0, high=1.0, low_open=True)
        _check_int(owner, "seed", self.seed, 0, maximum=2**64 - 1)
        _check_bool(owner, "refit", self.refit)
        _check_float(owner, "edge_length_ratio", self.edge_length_ratio, low=0.0, high=1.0, low_open=True, optional=True)
        _check_int(owner, "num_hypotheses", self.num_hypotheses, 1)
        _plain_numbers(self)
