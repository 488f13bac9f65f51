"""Shared fixtures. Real data is read from ../shared/data (or $RMBP_DATA); a test that needs it
fails under RMBP_REQUIRE_DATA=1 (CI) and skips with the reason elsewhere."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def data_root() -> Path:
    return Path(os.environ.get("RMBP_DATA", REPO.parent / "shared" / "data"))


def require_data(relative: str) -> Path:
    """The path of `relative` under the data root, or fail/skip when it is absent."""
    path = data_root() / relative
    if not path.exists():
        message = f"real data {path} is missing (set RMBP_DATA or put shared/data beside the repo)"
        if os.environ.get("RMBP_REQUIRE_DATA") == "1":
            pytest.fail(message + "; RMBP_REQUIRE_DATA=1 forbids skipping")
        pytest.skip(message)
    return path


@pytest.fixture(scope="session")
def demo_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """3DMatch demo pair: (src (N, 3), ref (M, 3), T_ref_src (4, 4))."""
    folder = require_data("3dmatch-demo-pair")
    return (
        np.load(folder / "src.npy").astype(np.float64),
        np.load(folder / "ref.npy").astype(np.float64),
        np.load(folder / "gt.npy").astype(np.float64),
    )


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
