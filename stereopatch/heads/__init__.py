"""Action heads over the observation sequence ``O_t``: ACT (``act.py``) and Diffusion Policy
(``diffusion.py``); ``observation.py`` builds ``O_t`` for both."""

from .act import ACTHead
from .diffusion import DiffusionHead
from .observation import ObservationSequence, ObsLayout, pool_token_groups, pooled_grid

__all__ = ["ACTHead", "DiffusionHead", "ObservationSequence", "ObsLayout", "pool_token_groups", "pooled_grid"]
