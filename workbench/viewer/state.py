"""What one browser tab is looking at (each viser client has its own)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass
class ViewState:
    """Selection of one client. ``patch`` is the query RGB patch (row, col) on the primary policy's
    grid; ``box`` the support target (u0, v0, u1, v1) in image pixels (edges); ``pending_corner``
    the first click of a box being drawn; ``attn_block`` / ``attn_head`` select which attention the
    3-D highlight shows (head None = mean over heads), ``attn_cloud`` whether it colours the point
    cloud. ``pixel`` is the reference-image pixel the patch
was picked at (or its centre): a switch to another grid over the same image size keeps the pixel
and picks that grid's cell; anything else resets the selection and says so in ``selection_note``."""

    policy: str | None = None
    compare: str | None = None
    episode: str | None = None
    frame: int = 0
    patch: tuple[int, int] | None = None
    pixel: tuple[float, float] | None = None
    selection_note: str = ""  # why the selection is what it is (carried over, reset) after a switch
    attn_block: int = 0
    attn_head: int | None = None
    attn_cloud: bool = False  # the highlighted attention coloured onto the 3-D point cloud (Attention tab; off: RGB)
    scale: str = "shared: heads, blocks, policies"  # colour scale of attention maps (attention.SCALES)
    box: tuple[float, float, float, float] | None = None
    pending_corner: tuple[float, float] | None = None
    click_mode: str = "attention"  # "attention" | "support"
    playing: bool = False
    fps: float = 10.0
    donor_episode: str | None = None
    donor_frame: int = 0
    extras: dict[str, Any] = field(default_factory=dict)
