"""mvdesc: the MVDesc multi-view descriptor (Zhou et al. 2018, section 3) in torch.

Not yet implemented: the model, patch extraction and training arrive with the MVDesc issue.
This package deliberately exports nothing so that nothing can mistake it for a working model.
`mvdesc` never imports `rmbp_rs`; the registration pipeline calls `mvdesc`, not the reverse.
"""

__all__: list[str] = []
