"""Tabletop tasks and the task registry (docs/simulator.md).

- ``stack_extract``: 1-4 identical stacked blocks at one of five locations right under the
  reference camera; lift exactly the top one. From the high, narrow top view every stack height
  looks nearly the same (block heights are random, and footprints are drawn so that the top face's
  *apparent* size has the same distribution whatever the stack height; flat lighting makes the
  sliver of side face seen off-axis hard to tell from the top), so only depth tells where to close
  the gripper. Success: the top block is lifted >= 5 cm and no other block is lifted; failures
  ``multi`` (more than one block lifted), ``empty`` (nothing lifted: the gripper closed on air, or
  the episode timed out with nothing lifted). Milestones ``reach``, ``grasp``, ``lift``.
- ``pick_place``: a block at one of the positions of a 3x3 anchor grid or at a held-out position;
  place it in the green target zone. Two splits (``SPLITS``): ``"seen"`` (an anchor) and
  ``"heldout"``, whose positions are of one of two kinds (``POSITION_KINDS``): ``"between"``
  anchors or up to 5 cm ``"beyond"`` the grid (``"heldout"`` draws either with equal chance;
  ``split="between"`` / ``"beyond"`` asks for one kind; the older spelling ``"held_out"`` is read
  as ``"heldout"``). ``task_state()`` and the step extras report ``split`` and ``position_kind``.
  Success: the block rests inside the zone, released. Failures ``dropped`` (released outside the
  zone), ``empty`` (timed out with nothing lifted), ``timeout``. Milestones ``reach``, ``grasp``,
  ``lift``, ``place``.

``make_env(task, **kw)`` builds a task by name; ``preset="paper"`` (or ``image_size=(320, 640)``)
selects the paper resolution.

Milestones (latched once reached): ``reach``: the target block overlaps the space between the two
finger pads, within 2 mm (``TabletopEnv.between_fingers``): closing now would catch it, and any
two-pad grasp has reached;
``grasp``: the gripper is closing with both pads on the target; ``lift``: the target is 2 cm
above where it started; ``place`` (pick_place): the lifted block rests, released, in the zone.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from .tabletop import PRESET_IMAGE_SIZES, TABLE_Z, TabletopConfig, TabletopEnv, mujoco, speckle_material

PARK_X = 0.65  # unused blocks rest here, outside every camera's view

# pick_place split vocabulary, shared by the env, evaluation campaigns and their reports
SPLITS = ("seen", "heldout")
POSITION_KINDS = ("seen", "between", "beyond")  # a held-out position is "between" or "beyond"
SPLIT_ALIASES = {"held_out": "heldout", "held-out": "heldout"}  # older spellings, still read


def canonical_split(name: str) -> str:
    """``name`` in the current vocabulary: a split (``seen``, ``heldout``) or one held-out kind
    (``between``, ``beyond``); older spellings map to ``heldout``. Raises ValueError otherwise."""
    name = SPLIT_ALIASES.get(name, name)
    if name not in SPLITS + POSITION_KINDS[1:]:
        raise ValueError(f"pick_place: split must be one of {SPLITS} (or a held-out kind {POSITION_KINDS[1:]}), "
                         f"got {name!r}")
    return name


def _is_number(v: Any) -> bool:
    """A real number that is not a bool (``True`` is no coordinate or index)."""
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def split_of(name: str | None) -> str | None:
    """The split a split name or position kind belongs to (``between``/``beyond`` -> ``heldout``)."""
    if name is None:
        return None
    name = SPLIT_ALIASES.get(name, name)
    return "heldout" if name in POSITION_KINDS[1:] else name


def _set_box_size(model: mujoco.MjModel, geom: int, half: np.ndarray, density: float) -> None:
    """Resize a box geom in place (size, bounding sphere and box, body mass and inertia)."""
    half = np.asarray(half, dtype=np.float64)
    model.geom_size[geom] = half
    model.geom_rbound[geom] = float(np.linalg.norm(half))
    model.geom_aabb[geom] = np.array([0.0, 0.0, 0.0, *half])
    body = model.geom_bodyid[geom]
    mass = density * 8.0 * half.prod()
    a, b, c = (2 * half) ** 2
    model.body_mass[body] = mass
    model.body_inertia[body] = mass / 12.0 * np.array([b + c, a + c, a + b])


def _set_free_pose(data: mujoco.MjData, qadr: int, pos: np.ndarray) -> None:
    data.qpos[qadr:qadr + 3] = pos
    data.qpos[qadr + 3:qadr + 7] = (1.0, 0.0, 0.0, 0.0)


class StackExtractEnv(TabletopEnv):
    """Lift exactly the top block of a 1-4 block stack (see the module docstring)."""

    task_name = "stack_extract"
    milestone_names = ("reach", "grasp", "lift")
    MAX_BLOCKS = 4
    DENSITY = 500.0
    # range of the *apparent* block half widths (x and y drawn independently): the half width the
    # top face has in the reference image, expressed at table distance. The physical footprint is
    # scaled by the top face's distance, so how large the stack top looks says nothing of its height.
    APPARENT_HALF = (0.018, 0.025)
    HEIGHT_HALF = (0.0175, 0.0225)  # range of block half heights
    LIFT_SUCCESS = 0.05  # m the top block must rise
    LIFTED = 0.02  # m above its start that counts as lifted

    def __init__(self, config: TabletopConfig | None = None, **overrides: Any) -> None:
        overrides.setdefault("max_steps", 100)
        super().__init__(config, **overrides)
        m = self.model
        self._blocks = [m.geom(f"block{i}").id for i in range(self.MAX_BLOCKS)]
        self._block_qadr = [m.jnt_qposadr[m.joint(f"block{i}").id] for i in range(self.MAX_BLOCKS)]
        self.locations = self.stack_locations(self.config)
        self._n = 1
        self._half = np.array([0.02, 0.02, 0.02])
        self._xy = np.zeros(2)
        self._loc = 0
        self._z0 = np.zeros(self.MAX_BLOCKS)

    @staticmethod
    def stack_locations(cfg: TabletopConfig) -> np.ndarray:
        """The five stack locations ``(5, 2)`` right under the reference camera (its optical axis
        meets the table at x = camera_x, y = 0)."""
        cx, r = cfg.camera_x, 0.035
        return np.array([[cx, 0.0], [cx - r, -r], [cx + r, -r], [cx - r, r], [cx + r, r]])

    def _task_xml(self) -> tuple[str, str]:
        assets = speckle_material("m_block", (0.85, 0.62, 0.32))
        bodies = "".join(
            f'<body name="block{i}" pos="{PARK_X + 0.08 * i} 0.45 0.02"><joint name="block{i}" type="free"/>'
            f'<geom name="block{i}" type="box" size=".02 .02 .02" material="m_block" density="{self.DENSITY}"/></body>'
            for i in range(self.MAX_BLOCKS))
        return assets, bodies

    def _task_reset(self, rng: np.random.Generator, options: dict[str, Any]) -> np.ndarray:
        n = int(options.get("n_blocks", rng.integers(1, self.MAX_BLOCKS + 1)))
        if not 1 <= n <= self.MAX_BLOCKS:
            raise ValueError(f"stack_extract: n_blocks must be in 1..{self.MAX_BLOCKS}, got {n}")
        loc = int(options.get("location", rng.integers(len(self.locations))))
        if not 0 <= loc < len(self.locations):
            raise ValueError(f"stack_extract: location must be in 0..{len(self.locations) - 1}, got {loc}")
        apparent = rng.uniform(*self.APPARENT_HALF, size=2)
        hz = rng.uniform(*self.HEIGHT_HALF)
        cam_h = self.config.camera_height
        hx, hy = apparent * (cam_h - 2 * n * hz) / cam_h
        xy = self.locations[loc] + rng.uniform(-0.005, 0.005, size=2)
        self._n, self._loc, self._xy = n, loc, xy
        self._half = np.array([hx, hy, hz])
        m, d = self.model, self.data
        for g in self._blocks:
            _set_box_size(m, g, self._half, self.DENSITY)
        mujoco.mj_setConst(m, d)  # uses d as scratch (resets qpos): place the blocks afterwards
        for i in range(self.MAX_BLOCKS):
            if i < n:
                pos = np.array([xy[0], xy[1], TABLE_Z + hz * (2 * i + 1)])
            else:
                pos = np.array([PARK_X + 0.08 * i, 0.45, TABLE_Z + hz])
            _set_free_pose(d, self._block_qadr[i], pos)
        home = np.array([rng.uniform(0.12, 0.18), rng.uniform(-0.06, 0.06), rng.uniform(0.18, 0.22)])
        return home

    def _after_reset(self) -> None:
        self._z0 = np.array([self.data.geom_xpos[g][2] for g in self._blocks])

    def _lifts(self) -> np.ndarray:
        z = np.array([self.data.geom_xpos[g][2] for g in self._blocks[:self._n]])
        return z - self._z0[:self._n]

    def _evaluate(self) -> tuple[bool, dict[str, bool], str | None, dict[str, Any]]:
        dz = self._lifts()
        top = self._blocks[self._n - 1]
        lifted = dz > self.LIFTED
        g = self.gripper_pos()
        reach = self.between_fingers(top)
        grasp = bool(self._grip_cmd > 0.5 and self.pads_touching(top) == 2)
        reached = {"reach": reach, "grasp": grasp, "lift": bool(lifted[-1])}
        extras = {"lift_m": [float(x) for x in dz], "n_blocks": self._n}
        if lifted.sum() >= 2:
            return False, reached, "multi", extras
        if lifted[-1] and dz[-1] >= self.LIFT_SUCCESS:
            return True, reached, None, extras
        stack_top = self._z0[self._n - 1] + self._half[2]
        if (not lifted.any() and self._grip_cmd > 0.5 and self.finger_opening() < 0.004
                and g[2] > stack_top + 0.03):
            return False, reached, "empty", extras  # closed on air and raised: nothing lifted
        return False, reached, None, extras

    def _timeout_failure(self) -> str:
        return "empty" if not (self._lifts() > self.LIFTED).any() else "timeout"

    def task_state(self) -> dict[str, Any]:
        st = super().task_state()
        top = self._blocks[self._n - 1]
        st.update(n_blocks=self._n, location=self._loc, stack_xy=self._xy.copy(), block_half=self._half.copy(),
                  top_pos=self.data.geom_xpos[top].copy(), top_z0=float(self._z0[self._n - 1]),
                  block_pos=[self.data.geom_xpos[g].copy() for g in self._blocks[:self._n]])
        return st

    def block_corners(self, index: int = -1) -> np.ndarray:
        """World coordinates ``(8, 3)`` of the corners of block ``index`` (default: the top one)."""
        g = self._blocks[:self._n][index]
        c = self.data.geom_xpos[g]
        R = self.data.geom_xmat[g].reshape(3, 3)
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
        return c + (signs * self.model.geom_size[g]) @ R.T

    def _make_spec(self):  # type: ignore[no-untyped-def]
        spec = super()._make_spec()
        spec.extras.update(stack_locations=self.stack_locations(self.config).tolist(), max_blocks=self.MAX_BLOCKS)
        return spec


class PickPlaceEnv(TabletopEnv):
    """Pick a block from an anchor (or held-out) position and place it in the target zone."""

    task_name = "pick_place"
    milestone_names = ("reach", "grasp", "lift", "place")
    SPLITS = SPLITS
    POSITION_KINDS = POSITION_KINDS
    DENSITY = 500.0
    HALF = 0.02  # cube half size
    ANCHOR_X = (-0.16, -0.08, 0.0)
    ANCHOR_Y = (-0.06, 0.0, 0.06)
    BEYOND = 0.05  # held-out positions reach this far outside the anchor grid
    TARGET = (0.15, 0.0)
    TARGET_HALF = 0.04

    ALIASES = SPLIT_ALIASES

    def __init__(self, config: TabletopConfig | None = None, split: str = "seen", **overrides: Any) -> None:
        split = canonical_split(split)
        overrides.setdefault("max_steps", 150)
        super().__init__(config, **overrides)
        self.split = split
        m = self.model
        self._obj = m.geom("object").id
        self._obj_qadr = m.jnt_qposadr[m.joint("object").id]
        self.anchors = np.array([[x, y] for y in self.ANCHOR_Y for x in self.ANCHOR_X])
        self._z0 = 0.0
        self._pos_kind = "seen"
        self._split: str | None = "seen"

    def _task_xml(self) -> tuple[str, str]:
        assets = speckle_material("m_object", (0.8, 0.2, 0.15)) + speckle_material("m_zone", (0.3, 0.7, 0.35), 32)
        tx, ty = self.TARGET
        h = self.HALF
        bodies = (f'<geom name="zone" type="box" size="{self.TARGET_HALF} {self.TARGET_HALF} 0.001" '
                  f'pos="{tx} {ty} {TABLE_Z + 0.001}" material="m_zone" contype="0" conaffinity="0"/>'
                  f'<body name="object" pos="0 0 {h}"><joint name="object" type="free"/>'
                  f'<geom name="object" type="box" size="{h} {h} {h}" material="m_object" density="{self.DENSITY}"/></body>')
        return assets, bodies

    def sample_position(self, rng: np.random.Generator, split: str) -> tuple[np.ndarray, str]:
        """An object position (2,) for ``split`` (a split or a held-out kind, see ``canonical_split``)
        and the kind it is (``seen``/``between``/``beyond``)."""
        split = canonical_split(split)
        if split == "heldout":
            split = "between" if rng.random() < 0.5 else "beyond"
        if split == "seen":
            return self.anchors[rng.integers(len(self.anchors))].copy(), "seen"
        lo = np.array([min(self.ANCHOR_X), min(self.ANCHOR_Y)])
        hi = np.array([max(self.ANCHOR_X), max(self.ANCHOR_Y)])
        for _ in range(1000):
            if split == "between":
                p = rng.uniform(lo, hi)
                if np.min(np.linalg.norm(self.anchors - p, axis=1)) >= 0.02:
                    return p, "between"
            else:
                p = rng.uniform(lo - self.BEYOND, hi + self.BEYOND)
                if np.any(p < lo - 0.01) or np.any(p > hi + 0.01):
                    return p, "beyond"
        raise RuntimeError("pick_place: could not sample a held-out position")  # pragma: no cover

    RESET_OPTIONS = ("position", "anchor", "split")

    def check_options(self, options: dict[str, Any] | None) -> dict[str, Any]:
        """The reset options, checked: ``position`` two finite numbers [x, y] (m, world frame)
        inside the workspace's x/y box, ``anchor`` an index into ``anchors`` (0..8), ``split`` a
        split name (``canonical_split``); not ``position`` and ``anchor`` together, no other keys.
        Returns them normalised (``position`` a float64 (2,) array, ``split`` canonical); raises
        ValueError naming the problem."""
        opts = dict(options or {})
        unknown = sorted(set(opts) - set(self.RESET_OPTIONS))
        if unknown:
            raise ValueError(f"pick_place: unknown reset option(s) {', '.join(map(str, unknown))} "
                             f"(known: {', '.join(self.RESET_OPTIONS)})")
        if "position" in opts and "anchor" in opts:
            raise ValueError("pick_place: give the reset option position or anchor, not both")
        if "position" in opts:
            p = opts["position"]
            vals = list(p) if isinstance(p, (list, tuple, np.ndarray)) else None
            if vals is None or len(vals) != 2 or not all(_is_number(v) for v in vals):
                raise ValueError(f"pick_place: position must be two numbers [x, y] in metres, got {p!r}")
            xy = np.array([float(v) for v in vals], dtype=np.float64)
            if not np.isfinite(xy).all():
                raise ValueError(f"pick_place: position must be finite, got {xy.tolist()}")
            lo, hi = np.asarray(self.config.workspace_low[:2]), np.asarray(self.config.workspace_high[:2])
            if np.any(xy < lo) or np.any(xy > hi):
                raise ValueError(f"pick_place: position {xy.tolist()} is outside the workspace (x in "
                                 f"[{lo[0]:g}, {hi[0]:g}], y in [{lo[1]:g}, {hi[1]:g}] m)")
            opts["position"] = xy
        if "anchor" in opts:
            a = opts["anchor"]
            if not _is_number(a) or isinstance(a, (float, np.floating)) or not 0 <= int(a) < len(self.anchors):
                raise ValueError(f"pick_place: anchor must be an integer in 0..{len(self.anchors) - 1}, got {a!r}")
            opts["anchor"] = int(a)
        if "split" in opts:
            if not isinstance(opts["split"], str):
                raise ValueError(f"pick_place: split must be a string, got {opts['split']!r}")
            opts["split"] = canonical_split(opts["split"])
        return opts

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):  # type: ignore[no-untyped-def]
        self.check_options(options)  # bad options are refused before the scene changes
        return super().reset(seed, options)

    def _task_reset(self, rng: np.random.Generator, options: dict[str, Any]) -> np.ndarray:
        options = self.check_options(options)
        if "position" in options:
            xy, kind = options["position"].copy(), "given"
        elif "anchor" in options:
            xy, kind = self.anchors[options["anchor"]].copy(), "seen"
        else:
            xy, kind = self.sample_position(rng, options.get("split", self.split))
        self._pos_kind, self._split = kind, split_of(kind) if kind != "given" else None
        _set_free_pose(self.data, self._obj_qadr, np.array([xy[0], xy[1], TABLE_Z + self.HALF]))
        return np.array([rng.uniform(0.12, 0.18), rng.uniform(-0.06, 0.06), rng.uniform(0.18, 0.22)])

    def _after_reset(self) -> None:
        self._z0 = float(self.data.geom_xpos[self._obj][2])

    def _in_zone(self, p: np.ndarray) -> bool:
        tx, ty = self.TARGET
        return bool(abs(p[0] - tx) < self.TARGET_HALF and abs(p[1] - ty) < self.TARGET_HALF)

    def _evaluate(self) -> tuple[bool, dict[str, bool], str | None, dict[str, Any]]:
        p = self.data.geom_xpos[self._obj]
        g = self.gripper_pos()
        dz = float(p[2] - self._z0)
        touched = self.pads_touching(self._obj)
        resting = dz < 0.005 and touched == 0 and self._grip_cmd < 0.5
        reach = self.between_fingers(self._obj)
        grasp = bool(self._grip_cmd > 0.5 and touched == 2)
        placed = bool(resting and self._in_zone(p) and self._milestones.get("lift", False))
        reached = {"reach": reach, "grasp": grasp, "lift": dz > 0.02, "place": placed}
        extras = {"object_pos": [float(x) for x in p], "split": self._split, "position_kind": self._pos_kind}
        if placed:
            return True, reached, None, extras
        if self._milestones.get("lift", False) and resting and not self._in_zone(p) and g[2] - p[2] > 0.03:
            return False, reached, "dropped", extras
        return False, reached, None, extras

    def _timeout_failure(self) -> str:
        return "timeout" if self._milestones.get("lift", False) else "empty"

    def task_state(self) -> dict[str, Any]:
        st = super().task_state()
        st.update(object_pos=self.data.geom_xpos[self._obj].copy(), object_half=self.HALF,
                  target=np.array(self.TARGET), target_half=self.TARGET_HALF, split=self._split,
                  position_kind=self._pos_kind)
        return st

    def _make_spec(self):  # type: ignore[no-untyped-def]
        spec = super()._make_spec()
        spec.extras.update(anchors=[[float(x), float(y)] for y in self.ANCHOR_Y for x in self.ANCHOR_X],
                           target=list(self.TARGET), target_half=self.TARGET_HALF, splits=list(self.SPLITS),
                           position_kinds=list(self.POSITION_KINDS))
        return spec


class RobosuiteTask:
    """``robosuite/TASK`` in the task registry: builds the robosuite env (directly where robosuite is
    importable, else in a ``.venv-robosuite`` child process: ``robosuite_proc``); its milestones."""

    def __init__(self, name: str) -> None:
        from .robosuite_env import TASKS as RS_TASKS

        self.name = name
        self.milestone_names = tuple(RS_TASKS[name]["milestones"])

    def __call__(self, **kw: Any) -> Any:
        import importlib.util

        try:
            spec = importlib.util.find_spec("robosuite")
        except (ImportError, ValueError):  # a broken entry in sys.modules: not the installed package
            spec = None
        # robosuite is a package: a module that merely shares its name (bench/robosuite.py, with bench/ on
        # sys.path or already imported) is not robosuite, and the child process in .venv-robosuite runs it
        if spec is not None and spec.submodule_search_locations is not None:
            from .robosuite_env import RobosuiteEnv

            return RobosuiteEnv(self.name, **kw)
        from .robosuite_proc import RobosuiteProcessEnv

        return RobosuiteProcessEnv(self.name, **kw)


ROBOSUITE_TASKS = ("Lift", "Stack", "PickPlaceCan", "NutAssemblySquare")
ROBOSUITE_OPTIONS = ("image_size", "wrist_size", "control_hz", "max_steps", "render", "render_samples")
TASKS: dict[str, Callable[..., Any]] = {
    "stack_extract": StackExtractEnv,
    "pick_place": PickPlaceEnv,
    **{f"robosuite/{t}": RobosuiteTask(t) for t in ROBOSUITE_TASKS},
}


def make_env(task: str, *, preset: str | None = None, **kw: Any) -> TabletopEnv:
    """Build the built-in simulator for ``task``.

    Args:
        task: one of ``TASKS`` (``stack_extract``, ``pick_place``, ``robosuite/Lift``, ``robosuite/Stack``,
            ``robosuite/PickPlaceCan``, ``robosuite/NutAssemblySquare``).
        preset: ``compact`` (160x320 top images, the default) or ``paper`` (320x640).
        **kw: TabletopConfig fields (``image_size``, ``render``, ``max_steps``, ...) and task options
            (``split`` for pick_place).
    """
    if task not in TASKS:
        raise KeyError(f"unknown task {task!r}; known tasks: {', '.join(sorted(TASKS))}")
    if preset is not None:
        if preset not in PRESET_IMAGE_SIZES:
            raise KeyError(f"unknown preset {preset!r}; known presets: {', '.join(PRESET_IMAGE_SIZES)}")
        kw.setdefault("image_size", PRESET_IMAGE_SIZES[preset])
    for key in ("image_size", "wrist_size"):  # lists from JSON / the CLI
        if key in kw:
            kw[key] = tuple(int(v) for v in kw[key])
    if isinstance(TASKS[task], RobosuiteTask):
        extra = sorted(set(kw) - set(ROBOSUITE_OPTIONS))
        if extra:
            raise ValueError(f"{task}: unknown options {extra} (robosuite tasks take {', '.join(ROBOSUITE_OPTIONS)})")
    return TASKS[task](**kw)
