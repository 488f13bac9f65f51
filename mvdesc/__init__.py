"""mvdesc: the MVDesc multi-view descriptor (Zhou et al. 2018, section 3) in torch.

- `MVDesc` (`mvdesc.model`): towers with shared weights, Fuseption-ResNet or view-pooling fusion,
  Conv7, L2 normalisation.
- `mvdesc.patches`: which frames see a 3-D point (occlusion test), views spread in direction,
  patches of a fixed metric support, turned to their intensity centroid or upright.
- `mvdesc.training` / `python -m mvdesc` (also `rmbp train-mvdesc`): tracks from a posed RGB-D
  sequence, pairs made on the fly, the double-margin contrastive loss.
- `Describer` (`mvdesc.inference`): shipped weights (`available_weights()`), descriptors of points.

`mvdesc` never imports `rmbp_rs`; the registration pipeline calls `mvdesc`, not the reverse.
"""

from importlib import import_module
from typing import Any

# Names are loaded on first use (PEP 562), so `mvdesc.cli` and `mvdesc.settings` (argument parsing)
# do not pull in torch.
_WHERE = {
    "Describer": "mvdesc.inference",
    "TFeat": "mvdesc.inference",
    "available_weights": "mvdesc.inference",
    "default_weights": "mvdesc.inference",
    "load_tfeat": "mvdesc.inference",
    "weights_path": "mvdesc.inference",
    "MVDesc": "mvdesc.model",
    "ModelSpec": "mvdesc.model",
    "normalise": "mvdesc.model",
    "PatchSettings": "mvdesc.patches",
    "ViewSelection": "mvdesc.patches",
    "multiview_patches": "mvdesc.patches",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'mvdesc' has no attribute {name!r}")


__all__ = [
    "Describer",
    "MVDesc",
    "ModelSpec",
    "PatchSettings",
    "TFeat",
    "ViewSelection",
    "available_weights",
    "default_weights",
    "load_tfeat",
    "multiview_patches",
    "normalise",
    "weights_path",
]
