"""Links that save what a tab shows: a map as PNG or SVG with its colour bar, or as CSV (its values),
and a table as CSV, through the API's export routes (``workbench/api/exports.py``). The links name
the shown frame, policy, patch and highlight, so a file saved is the picture on screen. Plots save
through their own toolbar (``plots.CONFIG``: PNG and SVG).

The links go to the API's origin (the server's ``links()['api']``); on a token-protected server the
browser carries the token cookie the landing page or the viewer's proxy set. Without an API (a
viewer run alone) no link is shown.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any
from urllib.parse import urlencode

if TYPE_CHECKING:
    from .context import PanelContext

FORMATS = ("png", "svg", "csv")


def urls(v: "PanelContext", what: str, formats: tuple[str, ...] = FORMATS, **params: Any) -> dict[str, str]:
    """``{format: url}`` of ``GET /api/export/<what>.<format>?<params>`` (None values left out); empty
    when the viewer has no API to link to."""
    base = (v.app.links() or {}).get("api", "")
    if not base:
        return {}
    q = urlencode({k: val for k, val in params.items() if val is not None})
    return {f: f"{base}/api/export/{what}.{f}?{q}" for f in formats}


def markdown(v: "PanelContext", label: str, what: str, formats: tuple[str, ...] = FORMATS, **params: Any) -> str:
    """``Save <label>: [PNG](...) · [SVG](...) · [CSV](...)`` (empty without an API)."""
    u = urls(v, what, formats, **params)
    if not u:
        return ""
    return f"Save {label}: " + " · ".join(f"[{f.upper()}]({x})" for f, x in u.items())
