"""The built-in MuJoCo tabletop (headless): table, free gripper, top stereo pair, wrist camera.

World frame: the table top is the plane ``z = TABLE_Z = 0`` (metres), x to the right of the top
image, y towards its top. The gripper is a free body welded to a mocap target (``gravcomp``) with
two position-controlled slide fingers along world y; its origin is the grasp point between the
finger pads. A control step moves the mocap target a little every physics substep towards the
commanded target (at most ``max_speed`` m/s), so fingers carry objects and contacts stay stable.

Cameras (OpenCV convention through ``CameraModel``):

- ``left``: the reference top camera, looking straight down from ``camera_height`` with a narrow
  vertical field of view ``fovy``; ``Observation.rgb`` and the rendered metric ``depth`` are from it;
- ``right``: the same camera shifted by ``baseline`` along camera x (a rectified stereo pair);
- ``wrist``: on the gripper palm, looking down between the fingers.

Robot state (4,): gripper xyz (m) + finger opening (m, distance between the pads).
Action (4,): target gripper xyz (m, absolute, clipped to the workspace) + gripper command in [0, 1]
(0 = open, 1 = closed).

Tasks subclass :class:`TabletopEnv` and supply their bodies (``_task_xml``), their reset
(``_task_reset``) and their success / milestone / failure evaluation (``_evaluate``).
"""

from __future__ import annotations

import atexit
import weakref
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from . import _gl  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
import mujoco  # noqa: E402

from stereopatch.core.config import PRESETS  # noqa: E402
from stereopatch.core.geometry import intrinsics_from_fovy, opencv_pose_from_mujoco  # noqa: E402
from stereopatch.core.types import CameraModel, Observation  # noqa: E402
from .base import EnvSpec, StepInfo, xyz_gripper_action  # noqa: E402

TABLE_Z = 0.0
# the observation image size of every named policy preset (compact 160x320, paper 320x640, the
# pretrained presets the compact size): an env made for a preset renders what its policy takes
PRESET_IMAGE_SIZES: dict[str, tuple[int, int]] = {
    name: tuple(cfg.perception.image_size) for name, cfg in PRESETS.items()}  # type: ignore[misc]

_LIVE: "weakref.WeakSet[TabletopEnv]" = weakref.WeakSet()


@atexit.register
def _close_all() -> None:
    # GL contexts must be freed while the GL modules still exist (not from __del__ at shutdown)
    for env in list(_LIVE):
        try:
            env.close()
        except Exception:  # pragma: no cover - best effort at exit
            pass


@dataclass(frozen=True)
class TabletopConfig:
    """Scene and simulation settings (metres, seconds, degrees).

    image_size     (H, W) of the top cameras (left, right, depth)
    wrist_size     (h, w) of the wrist camera
    control_hz     control rate; ``round(1 / (control_hz * timestep))`` physics substeps per step
    timestep       physics timestep
    camera_height  height of the top cameras above the table
    fovy           vertical field of view of the top cameras
    baseline       stereo baseline along camera x (left -> right)
    camera_x       world x of the left (reference) camera; the pair straddles x = 0 by default
    wrist_fovy     vertical field of view of the wrist camera
    max_speed      speed limit of the gripper target (m/s)
    finger_open    finger travel when fully open (each pad's inner face at +-finger_open)
    max_steps      episode step limit
    render         render observations (False: zero images, for fast physics-only rollouts)
    workspace_low/high  box the gripper target is clipped to (grasp point, world frame)
    settle_steps   physics steps after a reset before the first observation
    """

    image_size: tuple[int, int] = (160, 320)
    wrist_size: tuple[int, int] = (64, 64)
    control_hz: float = 20.0
    timestep: float = 0.002
    camera_height: float = 1.2
    fovy: float = 14.0
    baseline: float = 0.1
    camera_x: float = -0.05
    wrist_fovy: float = 80.0
    max_speed: float = 0.35
    finger_open: float = 0.045
    max_steps: int = 120
    render: bool = True
    workspace_low: tuple[float, float, float] = (-0.30, -0.15, 0.012)
    workspace_high: tuple[float, float, float] = (0.25, 0.15, 0.25)
    settle_steps: int = 50
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def substeps(self) -> int:
        return max(1, int(round(1.0 / (self.control_hz * self.timestep))))


def _scene_xml(cfg: TabletopConfig, task_assets: str, task_bodies: str) -> str:
    H, W = cfg.image_size
    h, w = cfg.wrist_size
    off = max(W, w, 64), max(H, h, 64)
    cx, cz, b = cfg.camera_x, cfg.camera_height + TABLE_Z, cfg.baseline
    q = cfg.finger_open
    # Tight solref/solimp and elliptic cones with impratio 10 keep stacks still and grasps firm
    # (docs/simulator.md). Fingers: condim 4, friction 2, kp 400, force range 15 N.
    return f"""
<mujoco model="stereopatch_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{cfg.timestep}" cone="elliptic" impratio="10" gravity="0 0 -9.81"/>
  <size memory="8M"/>
  <statistic extent="1.5" center="0 0 0.3"/>
  <visual>
    <global offwidth="{off[0]}" offheight="{off[1]}"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient=".75 .75 .75" diffuse=".2 .2 .2" specular="0 0 0"/>
    <map znear="0.01" zfar="4"/>
  </visual>
  <default>
    <geom solref="0.005 1" solimp="0.95 0.99 0.001"/>
    <default class="pad">
      <geom type="box" friction="2 0.05 0.001" condim="4" rgba=".25 .25 .28 1" mass="0.03"/>
    </default>
  </default>
  <asset>
    <texture name="t_table" type="2d" builtin="flat" rgb1=".62 .58 .52" markrgb=".28 .25 .22"
             mark="random" random="0.5" width="512" height="512"/>
    <material name="m_table" texture="t_table" texuniform="true" texrepeat="0.8 0.8"/>
    <texture name="t_gripper" type="cube" builtin="flat" rgb1=".3 .3 .33" markrgb=".12 .12 .14"
             mark="random" random="0.5" width="16" height="16"/>
    <material name="m_gripper" texture="t_gripper"/>
    {task_assets}
  </asset>
  <worldbody>
    <light name="top" pos="0 0 2" dir="0 0 -1" directional="true" diffuse=".2 .2 .2" castshadow="false"/>
    <geom name="table" type="box" size=".9 .6 .02" pos="0 0 {TABLE_Z - 0.02}" material="m_table"/>
    <camera name="left" pos="{cx} 0 {cz}" fovy="{cfg.fovy}"/>
    <camera name="right" pos="{cx + b} 0 {cz}" fovy="{cfg.fovy}"/>
    <body name="target" mocap="true" pos="0.15 0 0.2"/>
    <body name="gripper" pos="0.15 0 0.2" gravcomp="1">
      <freejoint name="gripper_free"/>
      <geom name="palm" type="box" size=".016 .06 .009" pos="0 0 .081" material="m_gripper" mass="0.3"/>
      <camera name="wrist" pos="0 0 .0715" fovy="{cfg.wrist_fovy}"/>
      <body name="finger_l" gravcomp="1">
        <joint name="finger_l" type="slide" axis="0 1 0" range="0 {q}" damping="4" armature="0.001"/>
        <geom name="pad_l" class="pad" size=".012 .005 .042" pos="0 .005 .03"/>
      </body>
      <body name="finger_r" gravcomp="1">
        <joint name="finger_r" type="slide" axis="0 -1 0" range="0 {q}" damping="4" armature="0.001"/>
        <geom name="pad_r" class="pad" size=".012 .005 .042" pos="0 -.005 .03"/>
      </body>
    </body>
    {task_bodies}
  </worldbody>
  <equality>
    <weld body1="gripper" body2="target" relpose="0 0 0 1 0 0 0" solref="0.01 1"/>
  </equality>
  <contact>
    <exclude body1="gripper" body2="finger_l"/>
    <exclude body1="gripper" body2="finger_r"/>
    <exclude body1="finger_l" body2="finger_r"/>
  </contact>
  <actuator>
    <position name="finger_l" joint="finger_l" kp="400" forcerange="-15 15" ctrlrange="0 {q}"/>
    <position name="finger_r" joint="finger_r" kp="400" forcerange="-15 15" ctrlrange="0 {q}"/>
  </actuator>
</mujoco>"""


def speckle_material(name: str, rgb: tuple[float, float, float], texels: int = 16, dark: float = 0.45) -> str:
    """MJCF assets of a cube-mapped random-speckle material (classical stereo needs texture)."""
    r, g, b = rgb
    return (f'<texture name="t_{name}" type="cube" builtin="flat" rgb1="{r} {g} {b}" '
            f'markrgb="{r * dark:.3f} {g * dark:.3f} {b * dark:.3f}" mark="random" random="0.5" '
            f'width="{texels}" height="{texels}"/><material name="{name}" texture="t_{name}"/>')


class TabletopEnv:
    """Base class of the MuJoCo tabletop tasks (see the module docstring for frames and units)."""

    task_name = "tabletop"
    milestone_names: tuple[str, ...] = ()

    def __init__(self, config: TabletopConfig | None = None, **overrides: Any) -> None:
        cfg = config or TabletopConfig()
        if overrides:
            unknown = set(overrides) - {f.name for f in cfg.__dataclass_fields__.values()}
            if unknown:
                raise TypeError(f"{type(self).__name__}: unknown options {sorted(unknown)}")
            cfg = replace(cfg, **overrides)
        self.config = cfg
        self.model = mujoco.MjModel.from_xml_string(_scene_xml(cfg, *self._task_xml()))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._gripper = m.body("gripper").id
        self._mocap = m.body_mocapid[m.body("target").id]
        self._free_adr = m.jnt_qposadr[m.joint("gripper_free").id]
        self._free_dof = m.jnt_dofadr[m.joint("gripper_free").id]
        self._finger_adr = [m.jnt_qposadr[m.joint(n).id] for n in ("finger_l", "finger_r")]
        self._pad_ids = (m.geom("pad_l").id, m.geom("pad_r").id)
        self._pads = set(self._pad_ids)
        self._cam_ids = {n: m.camera(n).id for n in ("left", "right", "wrist")}
        self._ws_low = np.asarray(cfg.workspace_low, dtype=np.float64)
        self._ws_high = np.asarray(cfg.workspace_high, dtype=np.float64)
        self._target = np.zeros(3)
        self._grip_cmd = 0.0
        self._steps = 0
        self._milestones: dict[str, bool] = {}
        self._info = StepInfo()
        self._rng = np.random.default_rng()
        self._top: mujoco.Renderer | None = None
        self._wrist: mujoco.Renderer | None = None
        self._closed = False
        self._spec = self._make_spec()
        _LIVE.add(self)

    # ----------------------------------------------------------------------------------- hooks
    def _task_xml(self) -> tuple[str, str]:
        """(assets, bodies) MJCF fragments of the task's objects."""
        return "", ""

    def _task_reset(self, rng: np.random.Generator, options: dict[str, Any]) -> np.ndarray:
        """Place the task's objects; return the gripper's start position (3,)."""
        return np.array([0.15, 0.0, 0.2])

    def _evaluate(self) -> tuple[bool, dict[str, bool], str | None, dict[str, Any]]:
        """(success, milestones reached now, failure class or None, extras) after a step."""
        return False, {}, None, {}

    def _timeout_failure(self) -> str:
        """The failure class when the step limit is reached without success."""
        return "timeout"

    def task_state(self) -> dict[str, Any]:
        """Privileged simulator state for scripted experts and tests (not part of Observation)."""
        return {"gripper": self.gripper_pos(), "opening": self.finger_opening()}

    # ------------------------------------------------------------------------------------ spec
    def _make_spec(self) -> EnvSpec:
        cfg = self.config
        low = np.array([*cfg.workspace_low, 0.0], dtype=np.float32)
        high = np.array([*cfg.workspace_high, 1.0], dtype=np.float32)
        # Nearest thing the reference camera sees: the palm top above the highest gripper target.
        near = cfg.camera_height - (cfg.workspace_high[2] + 0.10)
        far = cfg.camera_height + 0.01
        return EnvSpec(
            action_low=low, action_high=high, action_names=("x", "y", "z", "gripper"),
            state_names=("x", "y", "z", "opening"), control_hz=float(cfg.control_hz),
            camera_names=("left", "right", "wrist"),
            image_sizes={"left": tuple(cfg.image_size), "right": tuple(cfg.image_size),
                         "wrist": tuple(cfg.wrist_size)},
            workspace_low=np.asarray(cfg.workspace_low, dtype=np.float32),
            workspace_high=np.asarray(cfg.workspace_high, dtype=np.float32),
            max_steps=int(cfg.max_steps), task=self.task_name, stereo_baseline=float(cfg.baseline),
            depth_range=(float(near), float(far)),
            extras={"milestones": list(self.milestone_names), "table_z": TABLE_Z,
                    "gripper_command": "0 = open, 1 = closed"},
        )

    @property
    def spec(self) -> EnvSpec:
        return self._spec

    # ------------------------------------------------------------------------------- cameras
    def camera(self, name: str = "left") -> CameraModel:
        """``CameraModel`` of ``left``, ``right`` or ``wrist`` at the current simulator state."""
        cid = self._cam_ids[name]
        H, W = self.config.wrist_size if name == "wrist" else self.config.image_size
        fovy = float(self.model.cam_fovy[cid])
        T = opencv_pose_from_mujoco(self.data.cam_xpos[cid], self.data.cam_xmat[cid])
        return CameraModel(K=intrinsics_from_fovy(fovy, W, H), T_world_from_cam=T, width=W, height=H)

    def _renderers(self) -> tuple[mujoco.Renderer, mujoco.Renderer]:
        if self._top is None or self._wrist is None:
            H, W = self.config.image_size
            h, w = self.config.wrist_size
            self._top = mujoco.Renderer(self.model, H, W)
            self._wrist = mujoco.Renderer(self.model, h, w)
        return self._top, self._wrist

    def render_segmentation(self, camera: str = "left") -> np.ndarray:
        """Geom id per pixel ``(H, W) int32`` of a top camera (-1 where nothing is hit)."""
        top, _ = self._renderers()
        top.enable_segmentation_rendering()
        try:
            top.update_scene(self.data, camera=camera)
            seg = top.render()
        finally:
            top.disable_segmentation_rendering()
        ids = seg[..., 0].astype(np.int32)
        return np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), ids, -1)

    # ----------------------------------------------------------------------------- state
    def gripper_pos(self) -> np.ndarray:
        return self.data.xpos[self._gripper].copy()

    def finger_opening(self) -> float:
        return float(self.data.qpos[self._finger_adr[0]] + self.data.qpos[self._finger_adr[1]])

    def _state(self) -> np.ndarray:
        return np.array([*self.gripper_pos(), self.finger_opening()], dtype=np.float32)

    def geoms_touching(self, geom_ids: set[int] | list[int]) -> set[int]:
        """Geoms in contact with any of ``geom_ids``."""
        ids = set(int(g) for g in geom_ids)
        out: set[int] = set()
        d = self.data
        for i in range(d.ncon):
            g1, g2 = int(d.contact[i].geom1), int(d.contact[i].geom2)
            if g1 in ids:
                out.add(g2)
            if g2 in ids:
                out.add(g1)
        return out

    REACH_TOLERANCE = 0.002  # m of clearance that still counts as between the fingers

    def between_fingers(self, geom: int, tol: float | None = None) -> bool:
        """Whether box ``geom`` overlaps the space between the two finger pads.

        That space spans the pads' own length and width and the gap between their inner faces;
        an object in it is caught if the gripper closes now, so this is what ``reach`` means.
        Tested on the pads' axes (the gripper never rotates), with the box's extent along each
        axis taken from its own orientation. A two-pad grasp always has the object there (the
        pads close on its faces), so ``reach`` can never come after ``grasp``.
        """
        t = self.REACH_TOLERANCE if tol is None else float(tol)
        m, d = self.model, self.data
        pl, pr = self._pad_ids
        half_pad = m.geom_size[pl][:3]
        centre = 0.5 * (d.geom_xpos[pl] + d.geom_xpos[pr])
        gap = max(0.0, 0.5 * abs(float(d.geom_xpos[pl][1] - d.geom_xpos[pr][1])) - float(half_pad[1]))
        space = np.array([half_pad[0], gap, half_pad[2]])
        extent = np.abs(d.geom_xmat[geom].reshape(3, 3)) @ m.geom_size[geom][:3]  # box half extents on x, y, z
        return bool(np.all(np.abs(d.geom_xpos[geom] - centre) <= space + extent + t))

    def pads_touching(self, geom: int) -> int:
        """How many finger pads touch ``geom`` (0, 1 or 2)."""
        d = self.data
        n = set()
        for i in range(d.ncon):
            g1, g2 = int(d.contact[i].geom1), int(d.contact[i].geom2)
            if g1 == geom and g2 in self._pads:
                n.add(g2)
            elif g2 == geom and g1 in self._pads:
                n.add(g1)
        return len(n)

    # --------------------------------------------------------------------------- episode
    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> Observation:
        """Start an episode; the same ``seed`` and ``options`` give the same episode."""
        self._check_open()
        self._rng = np.random.default_rng(seed)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        home = np.asarray(self._task_reset(self._rng, dict(options or {})), dtype=np.float64)
        home = np.clip(home, self._ws_low, self._ws_high)
        d.qpos[self._free_adr:self._free_adr + 3] = home
        d.qpos[self._free_adr + 3:self._free_adr + 7] = (1.0, 0.0, 0.0, 0.0)
        for a in self._finger_adr:
            d.qpos[a] = self.config.finger_open
        d.mocap_pos[self._mocap] = home
        d.mocap_quat[self._mocap] = (1.0, 0.0, 0.0, 0.0)
        self._target = home.copy()
        self._grip_cmd = 0.0
        d.ctrl[:] = self.config.finger_open
        mujoco.mj_forward(m, d)
        for _ in range(self.config.settle_steps):
            mujoco.mj_step(m, d)
        self._steps = 0
        self._milestones = {k: False for k in self.milestone_names}
        self._after_reset()
        self._info = StepInfo(milestones=dict(self._milestones), step=0)
        return self._observe()

    def _after_reset(self) -> None:
        """Record whatever the evaluation compares against (objects have settled)."""

    @property
    def info(self) -> StepInfo:
        """The StepInfo of the latest reset/step."""
        return self._info

    def step(self, action: np.ndarray) -> tuple[Observation, StepInfo]:
        """Apply ``action`` (target xyz m + gripper command) for one control period."""
        self._check_open()
        a = xyz_gripper_action(action)
        self._target = np.clip(a[:3], self._ws_low, self._ws_high)
        self._grip_cmd = float(np.clip(a[3], 0.0, 1.0))
        m, d = self.model, self.data
        d.ctrl[:] = self.config.finger_open * (1.0 - self._grip_cmd)
        step_len = self.config.max_speed * m.opt.timestep
        for _ in range(self.config.substeps):
            # move the mocap target a little every substep (never one jump per control step)
            delta = self._target - d.mocap_pos[self._mocap]
            n = float(np.linalg.norm(delta))
            if n > step_len:
                delta *= step_len / n
            d.mocap_pos[self._mocap] += delta
            mujoco.mj_step(m, d)
        self._steps += 1
        success, reached, failure, extras = self._evaluate()
        for k, v in reached.items():
            self._milestones[k] = self._milestones.get(k, False) or bool(v)
        done = bool(success or failure is not None)
        if not done and self._steps >= self.config.max_steps:
            failure, done = self._timeout_failure(), True
        if self._info.done:  # keep the first verdict once the episode is over
            success, failure, done = self._info.success, self._info.failure, True
        self._info = StepInfo(success=bool(success), milestones=dict(self._milestones), failure=failure,
                              done=done, step=self._steps, extras=extras)
        return self._observe(), self._info

    # ---------------------------------------------------------------------------- render
    def _observe(self) -> Observation:
        cfg = self.config
        H, W = cfg.image_size
        h, w = cfg.wrist_size
        left = self.camera("left")
        extras: dict[str, Any] = {"stereo_baseline": float(cfg.baseline), "depth_range": self._spec.depth_range,
                                  "camera_right": self.camera("right"),
                                  "camera_wrist": self.camera("wrist"), "step": self._steps}
        if not cfg.render:
            return Observation(rgb=np.zeros((H, W, 3), np.uint8), depth=np.zeros((H, W), np.float32),
                               wrist=np.zeros((h, w, 3), np.uint8), state=self._state(), camera=left,
                               rgb_right=np.zeros((H, W, 3), np.uint8), timestamp=float(self.data.time),
                               extras=extras)
        top, wr = self._renderers()
        top.update_scene(self.data, camera="left")
        rgb = top.render()
        # depth in its own render call (offsamples=0: no MSAA blur on depth edges)
        top.enable_depth_rendering()
        try:
            depth = top.render().astype(np.float32, copy=False)
        finally:
            top.disable_depth_rendering()
        top.update_scene(self.data, camera="right")
        rgb_right = top.render()
        wr.update_scene(self.data, camera="wrist")
        wrist = wr.render()
        return Observation(rgb=rgb, depth=depth, wrist=wrist, state=self._state(), camera=left,
                           rgb_right=rgb_right, timestamp=float(self.data.time), extras=extras)

    # ----------------------------------------------------------------------------- close
    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"{type(self).__name__} is closed")

    def close(self) -> None:
        """Release the renderers (GL contexts). Safe to call twice."""
        for r in (self._top, self._wrist):
            if r is not None:
                r.close()
        self._top = self._wrist = None
        self._closed = True

    def __enter__(self) -> "TabletopEnv":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:  # noqa: BLE001 - at interpreter exit modules may already be gone: nothing to report to
            return
