"""rmbp_rs: point-cloud registration with RMBP (robust matching by belief propagation).

The engine (putative matching, RMBP, RANSAC) runs in Rust with the GIL released; `register` runs
the whole pipeline (downsample, keypoints, descriptors, matches, filter, solve, refine). `import
rmbp_rs` loads the extension alone; NumPy (or the config dataclasses) comes with the first name
that needs it, Open3D and torch where they are used.
"""

from __future__ import annotations

# Not `typing.TYPE_CHECKING`: importing typing took about 7 ms of `rmbp filter`'s start-up, and
# type checkers treat any name TYPE_CHECKING as true.
TYPE_CHECKING = False

from rmbp_rs._core import EngineFailure, InvalidInputError, __version__

if TYPE_CHECKING:
    from typing import Any

    from rmbp_rs._engine import PutativeMatches, RansacResult, RMBPResult, putative_matches, ransac, rmbp
    from rmbp_rs.config import RansacConfig, RMBPConfig
    from rmbp_rs.fragments import Fragment, build_fragment, build_fragments, load_fragment, save_fragment
    from rmbp_rs.io import read_match_file, write_match_file
    from rmbp_rs.pipeline import (
        DescriptorConfig,
        DownsampleConfig,
        FilterConfig,
        KeypointConfig,
        MatchConfig,
        RefineConfig,
        RegistrationConfig,
        RegistrationResult,
        SolveConfig,
        register,
    )
    from rmbp_rs.sequence import RGBDSequence

# Everything that needs NumPy or more loads on first use (PEP 562): `rmbp filter` runs on the
# extension alone, and NumPy's import (~0.1 s) was a third of that command's time. The config
# classes too: `dataclasses` (with `inspect`) took about 25 ms of that command's start-up.
_LAZY = {
    **dict.fromkeys(("RansacConfig", "RMBPConfig"), "rmbp_rs.config"),
    **dict.fromkeys(("PutativeMatches", "RansacResult", "RMBPResult", "putative_matches", "ransac", "rmbp"), "rmbp_rs._engine"),
    **dict.fromkeys(("read_match_file", "write_match_file"), "rmbp_rs.io"),
    **dict.fromkeys(("Fragment", "build_fragment", "build_fragments", "load_fragment", "save_fragment"), "rmbp_rs.fragments"),
    **dict.fromkeys(
        ("DescriptorConfig", "DownsampleConfig", "FilterConfig", "KeypointConfig", "MatchConfig", "RefineConfig",
         "RegistrationConfig", "RegistrationResult", "SolveConfig", "register"),
        "rmbp_rs.pipeline",
    ),  # fmt: skip
    "RGBDSequence": "rmbp_rs.sequence",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        from importlib import import_module

        value = getattr(import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'rmbp_rs' has no attribute {name!r}")


__all__ = [
    "DescriptorConfig",
    "DownsampleConfig",
    "EngineFailure",
    "FilterConfig",
    "Fragment",
    "KeypointConfig",
    "MatchConfig",
    "RGBDSequence",
    "RefineConfig",
    "RegistrationConfig",
    "RegistrationResult",
    "SolveConfig",
    "build_fragment",
    "build_fragments",
    "load_fragment",
    "register",
    "save_fragment",
    "InvalidInputError",
    "PutativeMatches",
    "RMBPConfig",
    "RMBPResult",
    "RansacConfig",
    "RansacResult",
    "__version__",
    "putative_matches",
    "ransac",
    "read_match_file",
    "rmbp",
    "write_match_file",
]
