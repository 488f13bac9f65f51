"""Point-cloud registration end to end: `register(source, target)` runs the paper's pipeline.

    downsample -> keypoints -> descriptors -> putative matches -> filter -> solve -> refine

Every step is a public function configured by its own frozen dataclass; `RegistrationConfig`
nests one per stage. Where each part lives:

    config.py       every stage's config, with every default and unit (DownsampleConfig ...
                    RegistrationConfig, DEFAULT_MIN_MARGIN,
                    DEFAULT_MIN_THICKNESS_FACTOR, DEFAULT_MAX_FREE_SPACE)
    clouds.py       load_cloud, downsample, detect_keypoints
    descriptors.py  the DescriptorExtractor protocol, FPFH, the registry of descriptor kinds
                    (register_descriptor), compute_descriptors / compute_descriptor_sets
    multiview.py    MVDesc from a Fragment's RGB-D frames (torch, imported when used)
    matching.py     match (putative matches), unite_matches (several descriptors), descriptor_prior,
                    filter_matches (RMBP or a baseline)
    solver.py       solve (RANSAC or FGR), keypoint_fitness, the runner-up behind the verdict
    refinement.py   refine (point-to-plane ICP)
    visibility.py   free_space_violation, the verdict's free-space test (RGB-D views)
    results.py      each stage's result and RegistrationResult, inlier_mask
    registration.py register: the steps above, one after another

The 3DMatch log reader and the belief match-file writer are in `rmbp_rs.formats`, the `rmbp
register` command in `rmbp_rs.cli.register`; both are re-exported here, as before the split.
Open3D is imported where it is used (inside the functions), so `import rmbp_rs` stays light.
"""

from typing import Any

from rmbp_rs.formats import format_belief_match_file, read_3dmatch_log
from rmbp_rs.pipeline.clouds import POINT_CLOUD_SUFFIXES, CloudLike, detect_keypoints, downsample, load_cloud
from rmbp_rs.pipeline.config import (
    DEFAULT_MAX_FREE_SPACE,
    DEFAULT_MIN_MARGIN,
    DEFAULT_MIN_THICKNESS_FACTOR,
    DescriptorConfig,
    DownsampleConfig,
    FilterConfig,
    KeypointConfig,
    MatchConfig,
    RefineConfig,
    RegistrationConfig,
    SolveConfig,
)
from rmbp_rs.pipeline.descriptors import (
    DescriptorContext,
    DescriptorExtractor,
    FPFHExtractor,
    compute_descriptor_sets,
    compute_descriptors,
    descriptor_extractor,
    register_descriptor,
)
from rmbp_rs.pipeline.matching import descriptor_prior, filter_matches, match, unite_matches
from rmbp_rs.pipeline.refinement import refine
from rmbp_rs.pipeline.registration import register
from rmbp_rs.pipeline.results import FilterResult, RefineResult, RegistrationResult, SolveResult, inlier_mask
from rmbp_rs.pipeline.solver import _other_basins, _runner_up, keypoint_fitness, solve



def __getattr__(name: str) -> Any:
    # The `rmbp register` command's functions, re-exported lazily: rmbp_rs.cli.register imports
    # this package, so an eager import here would be circular when the command loads first.
    if name in ("add_register_command", "run_register"):
        from rmbp_rs.cli import register as command

        return getattr(command, name)
    raise AttributeError(f"module 'rmbp_rs.pipeline' has no attribute {name!r}")


__all__ = [
    "CloudLike",
    "DescriptorConfig",
    "DescriptorContext",
    "DescriptorExtractor",
    "DownsampleConfig",
    "FilterConfig",
    "FilterResult",
    "FPFHExtractor",
    "KeypointConfig",
    "MatchConfig",
    "RefineConfig",
    "RefineResult",
    "RegistrationConfig",
    "RegistrationResult",
    "SolveConfig",
    "DEFAULT_MAX_FREE_SPACE",
    "DEFAULT_MIN_MARGIN",
    "DEFAULT_MIN_THICKNESS_FACTOR",
    "SolveResult",
    "add_register_command",
    "compute_descriptor_sets",
    "compute_descriptors",
    "descriptor_extractor",
    "descriptor_prior",
    "detect_keypoints",
    "downsample",
    "filter_matches",
    "format_belief_match_file",
    "keypoint_fitness",
    "load_cloud",
    "match",
    "read_3dmatch_log",
    "refine",
    "register",
    "register_descriptor",
    "run_register",
    "solve",
    "unite_matches",
]
