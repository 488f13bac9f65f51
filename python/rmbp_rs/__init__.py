"""rmbp_rs: point-cloud registration with RMBP (robust matching by belief propagation).

The engine (putative matching, RMBP, RANSAC) runs in Rust with the GIL released; this package is
its Python face. `import rmbp_rs` needs NumPy alone.
"""

from rmbp_rs._core import EngineFailure, InvalidInputError, __version__
from rmbp_rs._engine import (
    PutativeMatches,
    RansacResult,
    RMBPResult,
    putative_matches,
    ransac,
    rmbp,
)
from rmbp_rs.config import RansacConfig, RMBPConfig
from rmbp_rs.io import read_match_file, write_match_file

__all__ = [
    "EngineFailure",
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
