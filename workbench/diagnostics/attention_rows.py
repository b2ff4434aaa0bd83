"""Cross-attention computed when it is read: the frame forward that keeps each fusion block's
retrieval queries and keys, and an :class:`~.attention.AttentionBundle` whose rows come from them.

The capture path of the fusion (``perception_tokens(capture=True)``) evaluates every block's
retrieval with an explicit softmax over all ``N_p x N_p`` pairs and keeps the weights
(``(L, heads, N_p, N_p)``: 20 MB at the paper preset's 20x40 grid), which costs more than the fused
``scaled_dot_product_attention`` of plain inference; a frame change in the viewer then reads the
rows of one patch. :func:`tokens_with_queries` runs the plain forward (the fused attention, as
``Policy.infer`` does) and keeps ``q`` and ``k`` per block (``(heads, N_p, d)`` each); a
:class:`RowAttention` computes what is read with the capture path's own formula,
``alpha = softmax(q k^T / sqrt(d) + B)``: one patch's rows (``L x heads x N_p``) on :meth:`rows`, the
whole ``alpha`` once on its first read (head statistics of every patch). The tokens and the weights
equal the capture path's up to float rounding (the fused kernel sums in another order; tested at
1e-5, ``tests/diagnostics/test_attention_rows.py``).

The forward is the StereoPatch fusion's own sequence of public block pieces (``sa_r``,
``depth_stream``, ``query``, ``retrieve``, as ``StereoPatchFusion.forward_indexed`` uses them), on the
nets ``Policy.perception_tokens`` would use (EMA weights where the policy keeps them); for any other
perception (a control variant, a fusion subclass) :func:`tokens_with_queries` answers None and the
caller takes the capture path.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from stereopatch.core.types import CameraModel

from .attention import AttentionBundle

if TYPE_CHECKING:
    from stereopatch.model.policy import Policy

__all__ = ["RowAttention", "tokens_with_queries"]


def _plain_fusion(perception: Any) -> bool:
    """Whether ``perception`` is StereoPatch fusion exactly as this module replays it."""
    from stereopatch.model.fusion import FusionBlock, StereoPatchFusion
    from stereopatch.model.perception import Perception

    fus = getattr(perception, "fusion", None)
    return (type(perception).tokens is Perception.tokens and type(fus) is StereoPatchFusion
            and perception.proj_rgb is not None and perception.proj_depth is not None
            and all(type(b) is FusionBlock for b in fus.blocks))


def tokens_with_queries(policy: "Policy", feats: dict[str, torch.Tensor]
                        ) -> tuple[torch.Tensor, dict[str, Any]] | None:
    """``policy.perception_tokens(feats)`` (the fused attention, no capture) and what a
    :class:`RowAttention` is built from: per fusion block the retrieval queries ``q`` and keys ``k`` of
    batch item 0's last observation step (``(heads, N_p, d)`` each, float32), the bias tables ``b_row``
    ``(L, 2 H_p - 1)`` and ``b_col`` and the ``grid``. None when the policy's perception is not plain
    StereoPatch fusion (module docstring). ``feats``: ``(B, N_p, C_f)`` per name (one step), or with a
    step axis ``(B, steps, N_p, C_f)`` (any number of steps: a static history's one frame may come
    alone); runs under the caller's grad mode."""
    nets = policy._nets(None)  # the nets perception_tokens runs (the EMA shadow where there is one)
    P = nets.perception
    if not _plain_fusion(P):
        return None
    squeeze = next(iter(feats.values())).ndim == 3
    f = {k: (v if v.ndim == 4 else v[:, None]).float() for k, v in feats.items()}  # (B, steps, N_p, C_f)
    B, T_o = next(iter(f.values())).shape[:2]
    fus = P.fusion
    N = fus.grid[0] * fus.grid[1]
    qs: list[torch.Tensor] = []
    ks: list[torch.Tensor] = []
    with policy._eval(nets):
        # the perception's own projections (on its linear backend, as perception_tokens runs them)
        R, D = P._project({k: f[k].flatten(0, 1) for k in ("rgb", "depth")})
        if R.shape[1] != N or D.shape[1] != N:  # the fusion's own message
            fus(R, D)
        for blk in fus.blocks:  # StereoPatchFusion.forward, keeping q and k
            Rbar = blk.sa_r(R, fus.P)
            Dbar, k, v = blk.depth_stream(D, fus.P)
            q = blk.query(Rbar, fus.P)
            R, _ = blk.retrieve(Rbar, q, k, v)
            D = Dbar
            last = T_o - 1  # batch item 0, the current (last) step
            qs.append(q[last].detach().float().cpu())
            ks.append(k[last].detach().float().cpu())
    T = R.view(B, T_o, *R.shape[1:])
    tables = {f"b_{n}": np.stack([getattr(b, f"b_{n}").detach().float().cpu().numpy() for b in fus.blocks])
              for n in ("row", "col")}
    return (T[:, 0] if squeeze else T), {"q": qs, "k": ks, **tables, "grid": tuple(int(g) for g in fus.grid)}


class RowAttention(AttentionBundle):
    """An :class:`AttentionBundle` of one frame whose weights are computed from each block's
    retrieval queries and keys when read (module docstring): :meth:`rows` of a patch at once (the
    last few kept), ``alpha`` ``(L, heads, N_p, N_p)`` on its first read and then kept. Everything
    else (maps, statistics, points, bias maps) is the bundle's own, on those rows."""

    ROWS_KEPT = 8  # patches whose rows are kept (a frame's panels read the selected patch's several times)

    def __init__(self, q: list[torch.Tensor], k: list[torch.Tensor], b_row: np.ndarray, b_col: np.ndarray,
                 grid: tuple[int, int], depth: np.ndarray | None = None, camera: CameraModel | None = None):
        self._q = torch.stack(q)  # (L, heads, N_p, d)
        self._k = torch.stack(k)
        self._full: np.ndarray | None = None
        self._rows: dict[int, np.ndarray] = {}
        self._scale = math.sqrt(self._q.shape[-1])
        super().__init__(alpha=None, b_row=b_row, b_col=b_col, grid=grid, depth=depth, camera=camera)

    @property
    def alpha(self) -> np.ndarray:
        if self._full is None:
            from stereopatch.model.fusion import offset_index

            H_p, W_p = self.grid
            br, bc = torch.from_numpy(self.b_row), torch.from_numpy(self.b_col)
            out = []
            with torch.inference_mode():
                for l in range(self.blocks):  # FusionBlock.bias and the capture path's scores, block by block
                    rows, cols = br[l][offset_index(H_p)], bc[l][offset_index(W_p)]
                    bias = (rows[:, None, :, None] + cols[None, :, None, :]).reshape(H_p * W_p, H_p * W_p)
                    scores = self._q[l] @ self._k[l].transpose(-2, -1) / self._scale + bias
                    out.append(scores.softmax(dim=-1).numpy())
            self._full = np.stack(out)
        return self._full

    @alpha.setter
    def alpha(self, value: np.ndarray | None) -> None:  # the dataclass's __init__ sets it (to None here)
        if value is not None:
            self._full = np.asarray(value, dtype=np.float32)

    @property
    def blocks(self) -> int:
        return int(self._q.shape[0])

    @property
    def heads(self) -> int:
        return int(self._q.shape[1])

    @property
    def computed(self) -> bool:
        """Whether the whole ``alpha`` was computed (else only rows of some patches)."""
        return self._full is not None

    def rows(self, p: int) -> np.ndarray:
        p = int(p)
        if self._full is not None:
            return self._full[:, :, p, :]
        got = self._rows.get(p)
        if got is None:
            bias = torch.from_numpy(self.bias_map(*divmod(p, self.grid[1])).reshape(self.blocks, 1, 1, -1))
            with torch.inference_mode():
                scores = self._q[:, :, p:p + 1] @ self._k.transpose(-2, -1) / self._scale + bias
                got = scores.softmax(dim=-1)[:, :, 0].numpy()
            if len(self._rows) >= self.ROWS_KEPT:
                self._rows.pop(next(iter(self._rows)))
            self._rows[p] = got
        return got
