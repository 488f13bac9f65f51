"""The descriptor registry: kind -> factory(config) -> extractor.

A registry (not a callable in the config) keeps `DescriptorConfig` a plain, comparable, JSON-able
value. It is a module of its own because both sides need it while they load: `config.py` checks
`DescriptorConfig.kind` against it (the default `RegistrationConfig()` is built as config.py is
imported), and `descriptors.py`, whose functions take configs, reads and extends it
(`register_descriptor`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable

if TYPE_CHECKING:
    from rmbp_rs.pipeline.config import DescriptorConfig
    from rmbp_rs.pipeline.descriptors import DescriptorExtractor


def _fpfh(config: DescriptorConfig) -> DescriptorExtractor:
    # Imported when called: descriptors.py imports config.py, which imports this module.
    from rmbp_rs.pipeline.descriptors import FPFHExtractor

    return FPFHExtractor()


def _mvdesc(config: DescriptorConfig) -> DescriptorExtractor:
    # torch is imported only when an MVDesc descriptor is computed (rmbp_rs.pipeline.multiview).
    from rmbp_rs.pipeline.multiview import MVDescExtractor

    return MVDescExtractor(config.mvdesc_weights)


_DESCRIPTORS: dict[str, Callable[[DescriptorConfig], DescriptorExtractor]] = {
    "fpfh": _fpfh,
    "mvdesc": _mvdesc,
}
