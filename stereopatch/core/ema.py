"""Exponential moving average of a module's trainable weights (Diffusion Policy's inference weights).

``EMA(module, share=...)`` keeps a frozen deep copy of ``module`` (the shadow) and moves its
parameters towards the live module's trainable ones with ``update(live)``. The live module is passed
to each call (an owner may rebuild its container of parts; names must stay the same). It is a plain object, not an
``nn.Module``: an owner that keeps one as an attribute does not register the shadow, so the shadow
never appears in the owner's ``state_dict``, ``parameters()`` or optimiser; the owner saves it
through ``state_dict()`` / ``load_state_dict()`` under the live parameters' names.

Decay schedule (the warm-up of Diffusion Policy's EMA): ``min(max_decay, 1 - (1 + step)^-0.75)``,
so the first update is a plain copy. ``step`` counts the updates. Modules listed in ``share``
(frozen encoders) are not copied: the shadow uses the very same objects.

Placement: the shadow follows the module's device and dtype. ``shadow()`` moves it where the
module's first parameter is (``policy.to("cuda")`` or ``.double()`` need no hook on the owner).
"""

from __future__ import annotations

import copy
from collections.abc import Iterable

import torch
from torch import nn


class EMA:
    """Shadow weights of ``module`` (see the module docstring)."""

    def __init__(self, module: nn.Module, *, max_decay: float, share: Iterable[nn.Module] = ()):
        if not 0.0 <= max_decay <= 1.0:
            raise ValueError(f"EMA max_decay must be in [0, 1], got {max_decay}")
        self.max_decay = float(max_decay)
        share = list(share)
        memo = {id(m): m for m in share}  # deepcopy returns these objects themselves
        self._shadow = copy.deepcopy(module, memo)
        kept = {id(p) for m in share for p in m.parameters()}
        for p in self._shadow.parameters():
            if id(p) not in kept:  # the shared modules' own flags are their owner's business
                p.requires_grad_(False)
        self._shadow.eval()
        self.step = 0
        # the name of one parameter the shadow owns (not a shared one): where placement is compared
        self._probe = next((n for n, q in module.named_parameters() if id(q) not in kept), None)

    # -- names -----------------------------------------------------------------------------------
    @staticmethod
    def _trainable(live: nn.Module) -> list[tuple[str, nn.Parameter]]:
        return [(n, p) for n, p in live.named_parameters() if p.requires_grad]

    def _placed(self, live: nn.Module) -> nn.Module:
        # compared on a parameter the shadow owns (a shared module's are the live ones themselves)
        if self._probe is not None:
            own, ref = self._shadow.get_parameter(self._probe), live.get_parameter(self._probe)
            if own.device != ref.device or own.dtype != ref.dtype:
                self._shadow.to(device=ref.device, dtype=ref.dtype)
        return self._shadow

    def shadow(self, live: nn.Module) -> nn.Module:
        """The shadow module (eval mode, frozen), on the live module's device and dtype."""
        return self._placed(live)

    def decay(self) -> float:
        """The decay the next ``update()`` uses by default."""
        return min(self.max_decay, 1.0 - (1.0 + self.step) ** -0.75)

    @torch.no_grad()
    def update(self, live: nn.Module, decay: float | None = None) -> float:
        """``shadow <- decay * shadow + (1 - decay) * live`` for every trainable parameter; returns
        the decay used and counts the step."""
        d = self.decay() if decay is None else float(decay)
        shadow = dict(self._placed(live).named_parameters())
        pairs = self._trainable(live)
        torch._foreach_lerp_([shadow[n] for n, _ in pairs], [p.detach() for _, p in pairs], 1.0 - d)
        self.step += 1
        return d

    def state_dict(self, live: nn.Module) -> dict[str, torch.Tensor]:
        """The shadow copies of the trainable parameters, under the live parameters' names."""
        shadow = dict(self._shadow.named_parameters())
        return {n: shadow[n].detach() for n, _ in self._trainable(live)}

    @torch.no_grad()
    def load_state_dict(self, live: nn.Module, sd: dict[str, torch.Tensor] | None, *,
                        step: int | None = None) -> None:
        """Load shadow weights (names as in ``state_dict``); ``None`` resets them to the live weights.
        A missing name is an error that names it."""
        shadow = dict(self._placed(live).named_parameters())
        for n, p in self._trainable(live):
            if sd is not None and n not in sd:
                raise KeyError(f"EMA weights lack {n!r}")
            shadow[n].copy_(p if sd is None else sd[n])
        if step is not None:
            self.step = int(step)
