"""Small facts about recorded episodes that several layers of the workbench need.

Pure helpers (no model, no UI), below the diagnostics engine, the recorder, the Session and the
command-line tools, so each of them uses the same rule and the same message:

- :func:`check_frame`: a frame index checked against an episode's length;
- :class:`NamedEpisode`: an episode seen under the name the caller knows it by;
- :func:`xyz_dims`: which action dimensions are end-effector positions.
"""

from __future__ import annotations

from typing import Any, Sequence


def check_frame(name: str, n: int, t: int, *, negative: bool = False, error: type[Exception] = ValueError) -> int:
    """Frame ``t`` of the ``n``-frame episode ``name`` as an index in ``0..n-1``; raises ``error``
    (a ValueError subclass of the caller's) saying what the range is. ``negative``: ``-1`` is the last
    frame, ``-n`` the first. An episode with no frames (a rollout stopped before its first step) has
    no frame in range: the same error, the same rule, as a frame past the end of any other episode."""
    t = int(t)
    if n == 0:
        raise error(f"frame {t} is out of range for episode {name!r} with 0 frames (it is empty: nothing was "
                    f"recorded before it ended)")
    lo = -n if negative else 0
    if not lo <= t < n:
        raise error(f"frame {t} is out of range for episode {name!r} with {n} frames (0..{n - 1})")
    return t + n if t < 0 else t


class NamedEpisode:
    """An episode under the name the caller knows it by (a Session id, a path relative to an episode
    root: nested folders may share a folder name). Everything else is the episode's own."""

    def __init__(self, episode: Any, name: str):
        self._episode, self.name = episode, name

    def __len__(self) -> int:
        return len(self._episode)

    def __getattr__(self, attr: str) -> Any:
        return getattr(self._episode, attr)


def xyz_dims(names: Sequence[str] | None) -> list[int] | None:
    """Indices of the x, y, z action dimensions (world metres) among the action ``names`` (any
    case), or None when the actions are not end-effector positions."""
    low = [str(n).lower() for n in (names or [])]
    if all(k in low for k in ("x", "y", "z")):
        return [low.index("x"), low.index("y"), low.index("z")]
    return None
