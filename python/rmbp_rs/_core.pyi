# Hand-written stub of the Rust extension (rust/src/python.rs); kept honest by mypy.stubtest in
# the test command. The public API is the facade in _engine.py, not these functions.
import numpy as np
from numpy.typing import NDArray

__version__: str

class InvalidInputError(ValueError):
    """An argument has the wrong shape, dtype or value; `argument` names it."""

    argument: str

class EngineFailure(RuntimeError):
    """The engine hit an internal error (a bug: please report it with the input that caused it)."""

def putative_matches(
    desc_source: NDArray[np.float32],
    desc_target: NDArray[np.float32],
    *,
    mutual: bool,
    ratio: float | None,
) -> tuple[NDArray[np.int64], NDArray[np.float32]]: ...
def rmbp(
    points_source: NDArray[np.float64],
    points_target: NDArray[np.float64],
    prior: NDArray[np.float64] | None,
    options: dict[str, object],
) -> tuple[NDArray[np.float64], NDArray[np.bool_], int, bool, int, int, float, list[list[float]] | None]: ...
def default_rmbp_options() -> dict[str, object]: ...
def filter_match_file(path: str, label: str, options: dict[str, object]) -> tuple[str, int, int, int, bool, int, int, float, list[list[float]] | None]: ...
def parse_match_text(text: str, label: str) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64] | None]: ...
def format_match_text(points_source: NDArray[np.float64], points_target: NDArray[np.float64], values: NDArray[np.float64]) -> str: ...
def ransac(
    points_source: NDArray[np.float64],
    points_target: NDArray[np.float64],
    *,
    max_correspondence_distance: float,
    sampling_weights: NDArray[np.float64] | None,
    max_iterations: int,
    confidence: float,
    seed: int,
    refit: bool,
    edge_length_ratio: float | None,
    num_hypotheses: int,
) -> tuple[NDArray[np.float64], NDArray[np.bool_], int, float, float, NDArray[np.float64], NDArray[np.int64]]: ...
def num_threads() -> int: ...
