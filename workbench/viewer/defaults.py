"""What the viewer opens on: the main StereoPatch policy, a ``stack_extract`` episode at a frame just
before the grasp decision, and the patch of the stack the gripper is about to grasp.

Pure rules over the Session's registries and the episode's recorded arrays (no drawing):

- policy: the first loadable policy with StereoPatch fusion and an ACT head, else with StereoPatch
  fusion, else the first loadable one (an alphabetical control would open on "no attention");
- episode: the first ``stack_extract`` episode whose demonstration closes the gripper, else the first
  ``stack_extract`` episode, else the first episode;
- frame: :data:`LEAD` frames before the first frame whose gripper command closes (> 0.5), else 0;
- patch: the cell of the grid that holds the gripper's recorded position at that closing frame,
  projected through the reference camera (what the episode's task grasps: the top of the stack for
  stack_extract, the object for pick_place; :func:`grasp_note` names it), else the grid centre.

And what a switch of policy or episode does to the selection (:func:`carry_selection`): a default
selection belongs to its episode, so a switch to another episode takes that episode's default.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

LEAD = 3  # frames before the gripper closes: the policy is deciding where to grasp
DEFAULT = "default: "  # how the note of a default selection begins
GRASPED = {"stack_extract": "the stack", "pick_place": "the object"}  # what each task's gripper closes on
MAX_SCAN = 32  # episodes looked at for the default (each opening reads a manifest only)


def pick_policy(session: Any) -> str | None:
    good = session.loadable_policy_names()
    if not good:
        return None

    def info(n: str) -> dict:
        return session.policy_entry(n).info or {}

    sp = [n for n in good if (info(n).get("perception") or {}).get("variant") == "stereopatch"]
    act = [n for n in sp if info(n).get("head") == "act"]
    return (act or sp or good)[0]


def grasp_frame(actions: np.ndarray | None, names: list[str] | None) -> int | None:
    """The first frame whose gripper command closes (> 0.5), or None (no gripper dimension, never closes)."""
    low = [str(n).lower() for n in (names or [])]
    if actions is None or "gripper" not in low or not len(actions):
        return None
    g = np.asarray(actions, np.float64)[:, low.index("gripper")]
    hits = np.nonzero(g > 0.5)[0]
    return int(hits[0]) if hits.size else None


def _task(session: Any, eid: str) -> str | None:
    try:
        return (session.episode(eid).manifest or {}).get("task")
    except Exception:  # noqa: BLE001 - a damaged episode is simply not the default
        return None


def grasp_note(session: Any, eid: str | None) -> str:
    """The note of a default selection on the grasp pixel of episode ``eid``: what its task grasps."""
    task = (str(_task(session, eid) or "").split() or [""])[0] if eid else ""
    thing = GRASPED.get(task)
    return f"{DEFAULT}{thing} grasped in this episode" if thing else f"{DEFAULT}where the gripper first closes"


def _closing(session: Any, eid: str) -> int | None:
    try:
        ep = session.episode(eid)
        if "action" not in ep.keys:
            return None
        return grasp_frame(ep.array("action"), list(ep.manifest.get("action_names") or []))
    except Exception:  # noqa: BLE001
        return None


def pick_episode(session: Any) -> tuple[str | None, int]:
    """``(episode id, frame)`` to open on."""
    eids = session.episode_ids()
    if not eids:
        return None, 0
    stack = [e for e in eids[:MAX_SCAN] if _task(session, e) == "stack_extract"]
    for e in stack:
        g = _closing(session, e)
        if g is not None:
            return e, max(0, g - LEAD)
    return (stack[0] if stack else eids[0]), 0


def grasp_pixel(session: Any, eid: str) -> tuple[float, float] | None:
    """The reference-image pixel of the gripper's recorded position where it first closes, or None."""
    g = _closing(session, eid)
    if g is None:
        return None
    try:
        ep = session.episode(eid)
        obs = session.observation(eid, g)
        cam = obs.camera
        if cam is None or "state" not in ep.keys:
            return None
        p = np.asarray(ep.array("state", g, g + 1)[0][:3], np.float64)
    except Exception:  # noqa: BLE001
        return None
    T = cam.T_cam_from_world
    q = T[:3, :3] @ p + T[:3, 3]
    if q[2] <= 1e-6:
        return None
    u = cam.K[0, 0] * q[0] / q[2] + cam.K[0, 1] * q[1] / q[2] + cam.K[0, 2]
    v = cam.K[1, 1] * q[1] / q[2] + cam.K[1, 2]
    if not (-0.5 <= u <= cam.width - 0.5 and -0.5 <= v <= cam.height - 0.5):
        return None
    return float(u), float(v)


def cell_centre(cell: tuple[int, int], grid: tuple[int, int], hw: tuple[int, int]) -> tuple[float, float]:
    """The pixel at the centre of patch ``cell`` (pixel centres are integers)."""
    (r, c), (H_p, W_p), (H, W) = cell, grid, hw
    return (c + 0.5) * W / W_p - 0.5, (r + 0.5) * H / H_p - 0.5


Grid = tuple[int, int]
Pixel = tuple[float, float]


def carry_selection(pixel: Pixel | None, patch: Grid | None, note: str, old_grid: Grid | None,
                    new_grid: Grid | None, old_hw: Grid | None, new_hw: Grid | None,
                    default_pixel: Callable[[], Pixel | None], policy: str = "", *,
                    new_episode: bool = False, default_note: Callable[[], str] | None = None,
                    ) -> tuple[Grid | None, Pixel | None, str]:
    """``(patch, pixel, note)`` after a switch from (``old_grid``, image ``old_hw``) to (``new_grid``,
    ``new_hw``): the same pixel's cell on the new grid when the image size is the same (the note says
    it was carried over when the grid changed), else the new episode's default patch (``default_pixel()``
    or the grid's centre) with a note saying why the selection was reset; no grid, no selection.
    A default selection (its note begins with :data:`DEFAULT`) is not carried to another episode
    (``new_episode``): that episode's default is taken, with ``default_note()`` as its note."""
    if new_grid is None or new_hw is None:
        return None, None, f"selection cleared: {policy or 'this policy'} has no patch grid"
    redefault = new_episode and note.startswith(DEFAULT)
    if pixel is not None and patch is not None and old_hw == new_hw and not redefault:
        from stereopatch.core.geometry import pixel_to_cell

        r, c = pixel_to_cell(pixel[0], pixel[1], new_hw, new_grid)
        if old_grid != new_grid and old_grid is not None:
            note = f"carried over from the {old_grid[0]}x{old_grid[1]} grid (same pixel)"
        return (int(r), int(c)), pixel, note
    dpx = default_pixel()
    if dpx is not None:
        from stereopatch.core.geometry import pixel_to_cell

        r, c = pixel_to_cell(dpx[0], dpx[1], new_hw, new_grid)
        cell = (int(r), int(c))
    else:
        cell = (new_grid[0] // 2, new_grid[1] // 2)
    if redefault:
        why = default_note() if dpx is not None and default_note else f"{DEFAULT}the grid's centre"
        return cell, dpx or cell_centre(cell, new_grid, new_hw), why
    why = (f"image size {new_hw[1]}x{new_hw[0]} differs from {old_hw[1]}x{old_hw[0]}"
           if old_hw is not None and old_hw != new_hw else "nothing was selected")
    return cell, dpx or cell_centre(cell, new_grid, new_hw), f"selection reset ({why})"
