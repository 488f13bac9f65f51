"""putative_matches against a NumPy brute-force oracle, through the Python API."""

from __future__ import annotations

import numpy as np
import pytest

import rmbp_rs


def oracle(source: np.ndarray, target: np.ndarray, *, mutual: bool, ratio: float | None):
    """Exact squared L2 in float64 on the raw float32 vectors; argmin breaks ties by lower index."""
    s = source.astype(np.float64)
    t = target.astype(np.float64)
    d = ((s[:, None, :] - t[None, :, :]) ** 2).sum(-1)
    nn = d.argmin(axis=1)
    d1 = d[np.arange(len(s)), nn]
    keep = np.ones(len(s), bool)
    if mutual:
        keep &= d.argmin(axis=0)[nn] == np.arange(len(s))
    if ratio is not None:
        masked = d.copy()
        masked[np.arange(len(s)), nn] = np.inf
        d2 = masked.min(axis=1)
        keep &= np.sqrt(d1) < ratio * np.sqrt(d2)
    idx = np.flatnonzero(keep)
    return np.column_stack([idx, nn[idx]]), d1[idx]


@pytest.mark.parametrize("n_source,n_target,dim", [(1, 1, 1), (7, 3, 3), (200, 150, 32), (333, 517, 128), (40, 60, 1000)])
@pytest.mark.parametrize("mutual", [True, False])
@pytest.mark.parametrize("ratio", [None, 0.9])
def test_matches_equal_brute_force(rng, n_source, n_target, dim, mutual, ratio):
    source = rng.standard_normal((n_source, dim)).astype(np.float32)
    target = rng.standard_normal((n_target, dim)).astype(np.float32)
    got = rmbp_rs.putative_matches(source, target, mutual=mutual, ratio=ratio)
    pairs, distances = oracle(source, target, mutual=mutual, ratio=ratio)
    assert got.pairs.dtype == np.int64 and got.pairs.shape == pairs.shape
    assert got.distances.dtype == np.float32
    np.testing.assert_array_equal(got.pairs, pairs)
    np.testing.assert_allclose(got.distances, distances, rtol=1e-6, atol=1e-6)


def test_ties_go_to_lower_index(rng):
    # Small integer vectors give many exact ties; duplicated targets tie exactly.
    source = rng.integers(0, 3, size=(300, 4)).astype(np.float32)
    target = np.concatenate([source[:100], source[:100], rng.integers(0, 3, size=(50, 4))]).astype(np.float32)
    got = rmbp_rs.putative_matches(source, target, mutual=False)
    pairs, _ = oracle(source, target, mutual=False, ratio=None)
    np.testing.assert_array_equal(got.pairs, pairs)


def test_float64_and_non_contiguous_input(rng):
    base = rng.standard_normal((120, 64))
    source = base[::2, ::2]  # float64, strided
    target = rng.standard_normal((90, 32)).T.copy().T  # Fortran order
    got = rmbp_rs.putative_matches(source, target)
    pairs, _ = oracle(source.astype(np.float32), target.astype(np.float32), mutual=True, ratio=None)
    np.testing.assert_array_equal(got.pairs, pairs)


@pytest.mark.parametrize(
    "source,target,kwargs,match",
    [
        (np.zeros((0, 8), np.float32), np.zeros((3, 8), np.float32), {}, "desc_source"),
        (np.zeros((3, 8), np.float32), np.zeros((3, 9), np.float32), {}, "desc_target"),
        (np.zeros((3, 8), np.int32), np.zeros((3, 8), np.float32), {}, "desc_source.*int32"),
        (np.array([[1.0, np.nan]], np.float32), np.zeros((3, 2), np.float32), {}, "desc_source.*nan"),
        (np.zeros((3, 2), np.float32), np.array([[np.inf, 0.0]]), {}, "desc_target.*inf"),
        (np.zeros((3, 2), np.float32), np.zeros((3, 2), np.float32), {"ratio": 0.0}, "ratio"),
        (np.zeros((3, 2), np.float32), np.zeros((3, 2), np.float32), {"ratio": 1.5}, "ratio"),
        (np.zeros((3, 1025), np.float32), np.zeros((3, 1025), np.float32), {}, "desc_source.*1024"),
        (np.zeros(5, np.float32), np.zeros((3, 2), np.float32), {}, "desc_source.*shape"),
        (np.zeros((3, 2), object), np.zeros((3, 2), np.float32), {}, "desc_source.*object"),
    ],
)
def test_bad_input_names_the_argument(source, target, kwargs, match):
    with pytest.raises(rmbp_rs.InvalidInputError, match=match):
        rmbp_rs.putative_matches(source, target, **kwargs)


def test_core_rejects_mismatched_dimensions_directly():
    # The private core checks too: a ValueError, never a panic.
    with pytest.raises(ValueError, match="desc_target"):
        rmbp_rs._core.putative_matches(np.zeros((2, 3), np.float32), np.zeros((2, 4), np.float32), mutual=True, ratio=None)
