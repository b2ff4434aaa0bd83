"""Deep links to a view of the viewer: the query keys, building a link, and checking one against what
the server has (pure functions: the API and the viewer both use them; the browser side is
``workbench/viewer/links.py``).

    policy=NAME  episode=ID  frame=T  patch=R,C  tab=NAME  compare=NAME

Any other key of a URL (viser's ``websocket``) is kept as it is. The command-line tools' JSON
outputs carry a link built by :func:`cli_link` (the ids ``workbench serve`` gives their episodes).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable
from urllib.parse import parse_qsl, quote, urlencode, urlsplit, urlunsplit

KEYS = ("policy", "episode", "frame", "patch", "tab", "compare")


def query(policy: str | None = None, episode: str | None = None, frame: int | None = None,
          patch: tuple[int, int] | None = None, tab: str | None = None, compare: str | None = None) -> str:
    """The query string (no ``?``) of a view; unset parts are left out."""
    items: list[tuple[str, str]] = []
    for k, v in (("policy", policy), ("episode", episode), ("frame", frame), ("patch", patch), ("tab", tab),
                 ("compare", compare)):
        if v is None or v == "":
            continue
        items.append((k, f"{int(v[0])},{int(v[1])}" if k == "patch" else str(v)))
    return urlencode(items, quote_via=quote, safe=":,/")


def link(base: str, **view: Any) -> str:
    """``base`` (the viewer's URL, which may carry its own query) with the view's keys set (replacing
    any it had), e.g. ``link(url, policy="sp", episode="stack_extract:ep3", frame=12, patch=(4, 7))``."""
    u = urlsplit(base)
    kept = [(k, v) for k, v in parse_qsl(u.query, keep_blank_values=True) if k not in KEYS]
    q = "&".join(x for x in (urlencode(kept, quote_via=quote, safe=":,/"), query(**view)) if x)
    return urlunsplit((u.scheme, u.netloc, u.path or "/", q, ""))


@dataclass
class Restore:
    """What a link asks for, checked: the values that can be applied, and one note per ignored key."""

    policy: str | None = None
    episode: str | None = None
    frame: int | None = None
    patch: tuple[int, int] | None = None
    tab: str | None = None
    compare: str | None = None
    ignored: list[str] = field(default_factory=list)
    asked: bool = False  # the query named at least one view key

    def note(self) -> str:
        return ("link: ignored " + "; ".join(self.ignored) + " (the view opened at the defaults for those)"
                if self.ignored else "")


def parse(q: str, *, policies: list[str], episodes: list[str], frames: Callable[[str], int],
          grid: Callable[[str | None], tuple[int, int] | None], tabs: list[str],
          current_policy: str | None, current_episode: str | None) -> Restore:
    """Check the view keys of query ``q`` (or of a whole URL) against what the server has. ``frames(eid)`` is the episode's
    frame count, ``grid(policy)`` its patch grid. A key that names nothing known, or a value out of
    range, is left out and named in ``ignored``; the rest is applied."""
    r = Restore()
    pairs = parse_qsl(urlsplit(q).query if "?" in q else q, keep_blank_values=True)
    got: dict[str, str] = {}
    for k, v in pairs:
        if k in KEYS:
            got[k] = v
    r.asked = bool(got)

    def ignore(k: str, why: str) -> None:
        r.ignored.append(f"{k}={got[k]!r} ({why})")

    if "policy" in got:
        if got["policy"] in policies:
            r.policy = got["policy"]
        else:
            ignore("policy", "no such policy")
    if "episode" in got:
        if got["episode"] in episodes:
            r.episode = got["episode"]
        else:
            ignore("episode", "no such episode")
    eid = r.episode or current_episode
    if "frame" in got:
        try:
            t = int(got["frame"])
        except ValueError:
            ignore("frame", "not an integer")
        else:
            n = frames(eid) if eid else 0
            if 0 <= t < n:
                r.frame = t
            else:
                ignore("frame", f"out of range 0..{n - 1}" if n else "no episode")
    if "patch" in got:
        g = grid(r.policy or current_policy)
        try:
            rc = tuple(int(x) for x in got["patch"].split(","))
        except ValueError:
            rc = ()
        if len(rc) != 2:
            ignore("patch", "not R,C")
        elif g is None:
            ignore("patch", "no patch grid")
        elif not (0 <= rc[0] < g[0] and 0 <= rc[1] < g[1]):
            ignore("patch", f"outside the {g[0]}x{g[1]} grid")
        else:
            r.patch = (rc[0], rc[1])
    if "tab" in got:
        if got["tab"] in tabs:
            r.tab = got["tab"]
        else:
            ignore("tab", "no such tab")
    if "compare" in got:
        if got["compare"] in policies:
            r.compare = got["compare"]
        else:
            ignore("compare", "no such policy")
    return r




DEFAULT_VIEWER = "http://127.0.0.1:8080/"  # ``workbench serve``'s default viewer address


def episode_id(root: str | os.PathLike, path: str | os.PathLike) -> str:
    """The id ``workbench serve --episodes ROOT`` gives the episode folder ``path`` under ``root``
    (``<root name>:<path relative to root>``; an episode folder given itself: ``<parent>:<name>``)."""
    r, p = Path(root).resolve(), Path(path).resolve()
    if p == r:
        return f"{r.parent.name}:{r.name}"
    try:
        return f"{r.name}:{p.relative_to(r).as_posix()}"
    except ValueError:
        return f"{p.parent.name}:{p.name}"


def cli_link(*, policy: str | None = None, episodes: str | os.PathLike | None = None,
             episode_path: str | os.PathLike | None = None, frame: int | None = None,
             patch: tuple[int, int] | None = None, tab: str | None = None, compare: str | None = None,
             base: str | None = None) -> str:
    """The deep link a command's ``--json`` output carries (``link``): the view of ``workbench serve
    --policy POLICY --episodes EPISODES`` on this policy, episode, frame, patch and tab. ``base``:
    the viewer's URL (default: ``$WORKBENCH_VIEWER_URL``, else serve's default address). A policy
    is named by its folder (a ``ws://`` policy by its address); the episode as the server names it."""
    url = base or os.environ.get("WORKBENCH_VIEWER_URL") or DEFAULT_VIEWER

    def name(p: str | None) -> str | None:
        if not p:
            return None
        return p if "://" in p else Path(p).resolve().name

    eid = episode_id(episodes, episode_path) if episodes is not None and episode_path is not None else None
    return link(url, policy=name(policy), episode=eid, frame=frame, patch=patch, tab=tab, compare=name(compare))
