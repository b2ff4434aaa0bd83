"""robosuite tasks as an environment of this project (docs/simulator.md, "robosuite").

Runs only inside ``.venv-robosuite`` (``scripts/robosuite_env.sh``: robosuite 1.5.2 needs
mujoco 3.3.x, the project's own environment has MuJoCo 4); the project reaches it through the robot
bridge: ``workbench bridge --driver sim:robosuite/Lift`` started with that environment's python.

Sensing (the paper's): the fixed reference camera ``agentview`` with RGB and metric depth, its
``CameraModel`` from the MuJoCo camera, the eye-in-hand wrist camera ``robot0_eye_in_hand``, and the
robot state. Images are (H, W) = (160, 320) for the reference camera and (64, 64) for the wrist, in
OpenCV row order (row 0 at the top: robosuite's ``IMAGE_CONVENTION`` is set to ``opencv``).

- **depth**: robosuite renders MuJoCo's normalised depth buffer ``d`` in [0, 1]; metres are
  ``near / (1 - d (1 - near / far))`` with ``near = znear * extent`` and ``far = zfar * extent``
  (``model.vis.map``, ``model.stat.extent``): robosuite's ``camera_utils.get_real_depth_map``. It is
  the z-depth along the optical axis, as the project's depth maps are.
- **camera**: ``T_world_from_cam`` from ``cam_xpos`` / ``cam_xmat`` with the axes flipped to OpenCV
  (equal to robosuite's ``get_camera_extrinsic_matrix``); ``K`` from the vertical field of view with
  the principal point at ``((W - 1) / 2, (H - 1) / 2)`` (pixel centres at integer coordinates, the
  project's convention; robosuite's ``get_camera_intrinsic_matrix`` puts it at ``(W / 2, H / 2)``,
  half a pixel away).
- **action** (4,): target end-effector position xyz (metres, world frame, absolute, clipped to the
  workspace box) + gripper command in [0, 1] (0 open, 1 closed), the built-in tabletop's convention.
  Each step sends robosuite's OSC_POSE controller (delta input, ``input_max`` 1, ``output_max``
  0.05 m / 0.5 rad) the position delta ``clip(target - eef, +-0.05 m) / 0.05``, a zero orientation
  delta (OSC holds the current orientation, up to slow drift) and the gripper ``2 * command - 1``
  (-1 open, +1 closed).
- **state** (4,): end-effector xyz (m) and finger opening (m), the built-in tabletop's state, so that the
  presets' policies fit both simulators unchanged. OSC holds the hand's orientation (the actions
  never rotate it), so its quaternion (x, y, z, w) is not part of the state: it is in
  ``Observation.extras["eef_quat"]``.
- **rendering**: robosuite's own offscreen renderer; ``render_samples`` sets MuJoCo's multisample
  anti-aliasing of that buffer (``<visual><quality offsamples>``, through robosuite's
  ``set_xml_processor``): None keeps robosuite's default (4 samples), 0 turns it off (edges are
  not smoothed; about 3x faster renders in software GL on this project's CPUs; docs/simulator.md).
  Demonstrations and evaluations of one policy should use the same value: ``spec.extras`` records it.
- **success**: the task's own ``_check_success``.
- **milestones** (cumulative, in this order): ``reach`` (the grip site within 3 cm of the object's
  centre), ``grasp`` (robosuite's ``_check_grasp`` of the gripper's finger pads on the object),
  ``lift`` (the object 2 cm above the lowest it has been this episode: robosuite drops it onto the
  table after the reset; for Lift this is the task's own rule, the cube's centre 4 cm above the
  table), and for Stack / PickPlaceCan / NutAssemblySquare ``place`` (cubeA touches cubeB with its
  centre above cubeB's top face; the can lies in its bin quadrant; the nut is on its peg), whether
  or not the hand has let go yet (robosuite's success also needs that).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from stereopatch.core.geometry import intrinsics_from_fovy, opencv_pose_from_mujoco
from stereopatch.core.types import CameraModel, Observation
from .base import EnvSpec, StepInfo, xyz_gripper_action

#: robosuite environment and its object of interest (a body name, for task_state) per task name
TASKS: dict[str, dict[str, Any]] = {
    "Lift": {"env_name": "Lift", "object": "cube_main", "milestones": ("reach", "grasp", "lift")},
    "Stack": {"env_name": "Stack", "object": "cubeA_main", "milestones": ("reach", "grasp", "lift", "place")},
    "PickPlaceCan": {"env_name": "PickPlaceCan", "object": "Can_main",
                     "milestones": ("reach", "grasp", "lift", "place")},
    "NutAssemblySquare": {"env_name": "NutAssemblySquare", "object": "SquareNut_main",
                          "milestones": ("reach", "grasp", "lift", "place")},
}
REACH_M = 0.03  # grip site to object centre for ``reach``
LIFT_M = 0.02  # object above its lowest height this episode for ``lift``
REFERENCE = "agentview"
WRIST = "robot0_eye_in_hand"
MAX_RENDER_SAMPLES = 16  # MuJoCo's offscreen multisampling: 0 (off) .. 16
POS_STEP = 0.05  # metres per control step at full OSC input (output_max)
ROT_STEP = 0.5  # radians per control step at full OSC input


def _with_render_samples(xml: str, n: int) -> str:
    """robosuite's model XML with ``<visual><quality offsamples="n"/>`` set (elements made if absent)."""
    import xml.etree.ElementTree as ET

    root = ET.fromstring(xml)
    visual = root.find("visual")
    if visual is None:
        visual = ET.SubElement(root, "visual")
    quality = visual.find("quality")
    if quality is None:
        quality = ET.SubElement(visual, "quality")
    quality.set("offsamples", str(int(n)))
    return ET.tostring(root, encoding="unicode")


class RobosuiteEnv:
    """A robosuite task (Panda, OSC_POSE) behind the project's Env protocol (module docstring)."""

    def __init__(self, task: str = "Lift", image_size: tuple[int, int] = (160, 320),
                 wrist_size: tuple[int, int] = (64, 64), control_hz: float = 20.0, max_steps: int = 300,
                 render: bool = True, render_samples: int | None = None) -> None:
        if task not in TASKS:
            raise ValueError(f"robosuite task {task!r}: expected one of {', '.join(TASKS)}")
        if render_samples is not None and (isinstance(render_samples, bool) or not isinstance(render_samples, int)
                                           or not 0 <= render_samples <= MAX_RENDER_SAMPLES):
            raise ValueError(f"render_samples must be an integer 0..{MAX_RENDER_SAMPLES} (or None for robosuite's "
                             f"default), got {render_samples!r}")
        os.environ.setdefault("MUJOCO_GL", "egl")
        try:
            import robosuite
            import robosuite.macros as macros
        except ImportError as e:  # a ValueError: `workbench bridge` answers it in one line
            raise ValueError(f"robosuite is not installed in this python ({e}): build .venv-robosuite with "
                             "`bash scripts/robosuite_env.sh` and run this with .venv-robosuite/bin/python") from None
        import mujoco  # after robosuite: without it, nothing of MuJoCo is loaded

        macros.IMAGE_CONVENTION = "opencv"  # row 0 at the top (read when the camera sensors are made)
        from robosuite.controllers import load_composite_controller_config

        self.task = task
        self.render = bool(render)  # False: no camera rendering, blank images (expert statistics only)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.wrist_size = (int(wrist_size[0]), int(wrist_size[1]))
        cfg = load_composite_controller_config(controller="BASIC", robot="Panda")
        arm = cfg["body_parts"]["right"]
        if arm.get("type") != "OSC_POSE":
            raise RuntimeError(f"robosuite's BASIC Panda controller is {arm.get('type')!r}, expected OSC_POSE")
        arm.update(input_type="delta", input_max=1, input_min=-1,
                   output_max=[POS_STEP] * 3 + [ROT_STEP] * 3, output_min=[-POS_STEP] * 3 + [-ROT_STEP] * 3)
        (H, W), (h, w) = self.image_size, self.wrist_size
        self._env = robosuite.make(
            TASKS[task]["env_name"], robots="Panda", controller_configs=cfg, has_renderer=False,
            has_offscreen_renderer=bool(render), use_camera_obs=bool(render), use_object_obs=True,
            camera_names=[REFERENCE, WRIST], camera_heights=[H, h], camera_widths=[W, w],
            camera_depths=[True, False], control_freq=int(control_hz), horizon=10**9, ignore_done=True,
            reward_shaping=False)
        if render_samples is not None:  # every reset rebuilds the sim from the XML: set it there
            self._env.set_xml_processor(lambda xml: _with_render_samples(xml, int(render_samples)))
        self._obs_raw = self._env.reset()
        sim = self._env.sim
        self._cam_ids = {n: sim.model.camera_name2id(n) for n in (REFERENCE, WRIST)}
        self._object_body = sim.model.body_name2id(TASKS[task]["object"])
        # the workspace box: over the table top (over both bins for PickPlace's bins arena)
        arena = self._env.model.mujoco_arena
        if hasattr(arena, "table_offset"):
            centre, half = np.asarray(arena.table_offset, dtype=np.float64), (0.3, 0.35)
        else:
            centre, half = (np.asarray(self._env.bin1_pos) + np.asarray(self._env.bin2_pos)) / 2.0, (0.3, 0.55)
        self.table_z = float(centre[2])
        tx, ty = float(centre[0]), float(centre[1])
        ws_low = np.array([tx - half[0], ty - half[1], self.table_z + 0.005], dtype=np.float32)
        ws_high = np.array([tx + half[0], ty + half[1], self.table_z + 0.45], dtype=np.float32)
        self.render_samples = int(sim.model._model.vis.quality.offsamples)
        extent = float(sim.model.stat.extent)
        self.near = float(sim.model.vis.map.znear) * extent
        self.far = float(sim.model.vis.map.zfar) * extent
        self._spec = EnvSpec(
            action_low=np.array([*ws_low, 0.0], np.float32), action_high=np.array([*ws_high, 1.0], np.float32),
            action_names=("x", "y", "z", "gripper"),
            state_names=("x", "y", "z", "opening"), control_hz=float(control_hz),
            camera_names=(REFERENCE, WRIST), image_sizes={REFERENCE: self.image_size, WRIST: self.wrist_size},
            workspace_low=ws_low, workspace_high=ws_high, max_steps=int(max_steps), task=f"robosuite/{task}",
            depth_range=(0.3, 3.0),
            extras={"table_z": self.table_z, "gripper_command": "0 = open, 1 = closed", "milestones": list(TASKS[task]["milestones"]),
                    "simulator": f"robosuite {robosuite.__version__} on mujoco {mujoco.__version__}", "controller": "OSC_POSE (delta)",
                    "render_samples": self.render_samples})
        self._steps = 0
        self._milestones = {k: False for k in TASKS[task]["milestones"]}
        self._z0 = 0.0
        self._info = StepInfo()
        self._closed = False

    # ---------------------------------------------------------------------------- protocol
    @property
    def spec(self) -> EnvSpec:
        return self._spec

    @property
    def info(self) -> StepInfo:
        """The StepInfo of the latest reset/step."""
        return self._info

    @property
    def robosuite_env(self) -> Any:
        """The wrapped robosuite environment (tests compare against robosuite's own utilities)."""
        return self._env

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> Observation:
        self._check_open()
        if options:
            raise ValueError(f"robosuite/{self.task}: reset takes no options, got {sorted(options)}")
        if seed is not None:
            # the placement samplers hold this very Generator: reseed it in place
            self._env.rng.bit_generator.state = np.random.default_rng(int(seed)).bit_generator.state
        self._obs_raw = self._env.reset()
        self._steps = 0
        self._z0 = float(self.object_pos()[2])
        self._milestones = {k: False for k in self._milestones}
        self._info = StepInfo(success=bool(self._env._check_success()), milestones=dict(self._milestones), step=0)
        return self._observe()

    def step(self, action: np.ndarray) -> tuple[Observation, StepInfo]:
        """Move towards the target xyz and set the gripper (module docstring) for one control step."""
        self._check_open()
        a = xyz_gripper_action(action)
        self._obs_raw, _, _, _ = self._env.step(self.robosuite_action(a))
        self._steps += 1
        success = bool(self._env._check_success())
        done = success or self._steps >= self._spec.max_steps
        failure = "timeout" if done and not success else None
        if self._info.done:  # keep the first verdict once the episode is over
            success, failure, done = self._info.success, self._info.failure, True
        for k, v in self._reached(success).items():
            self._milestones[k] = self._milestones[k] or v
        self._info = StepInfo(success=success, milestones=dict(self._milestones), failure=failure, done=done,
                              step=self._steps, extras={"object_z": float(self.object_pos()[2])})
        return self._observe(), self._info

    def _reached(self, success: bool) -> dict[str, bool]:
        """This step's milestones (module docstring), before accumulation."""
        rs, obj = self._env, self.object_pos()
        self._z0 = min(self._z0, float(obj[2]))
        grip = np.asarray(rs.sim.data.site_xpos[rs.robots[0].eef_site_id["right"]], dtype=np.float64)
        if self.task == "Lift":
            geoms = rs.cube
        elif self.task == "Stack":
            geoms = rs.cubeA
        elif self.task == "PickPlaceCan":
            geoms = rs.objects[rs.object_id]
        else:
            geoms = rs.nuts[rs.nut_id]
        out = {"reach": bool(np.linalg.norm(grip - obj) < REACH_M),
               "grasp": bool(rs._check_grasp(gripper=rs.robots[0].gripper, object_geoms=geoms)),
               "lift": bool(obj[2] > self._z0 + LIFT_M or (self.task == "Lift" and success))}
        if "place" in self._milestones:
            if self.task == "Stack":  # on cubeB: touching it, centre above its top face (not pushed beside it)
                b = rs.sim.data.body_xpos[rs.sim.model.body_name2id("cubeB_main")]
                out["place"] = bool(rs.check_contact(rs.cubeA, rs.cubeB) and obj[2] > b[2] + float(rs.cubeB.size[2]))
            elif self.task == "PickPlaceCan":
                out["place"] = bool(not rs.not_in_bin(obj, rs.object_id))
            else:
                out["place"] = bool(success)
        return out

    def robosuite_action(self, action: np.ndarray) -> np.ndarray:
        """robosuite's 7-vector (OSC delta position, zero rotation, gripper) for a project action."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        target = np.clip(a[:3], self._spec.workspace_low, self._spec.workspace_high)
        delta = np.clip(target - self.eef_pos(), -POS_STEP, POS_STEP) / POS_STEP
        grip = 2.0 * float(np.clip(a[3], 0.0, 1.0)) - 1.0
        return np.array([*delta, 0.0, 0.0, 0.0, grip], dtype=np.float64)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._env.close()

    # ------------------------------------------------------------------------ state, cameras
    def eef_pos(self) -> np.ndarray:
        return np.asarray(self._obs_raw["robot0_eef_pos"], dtype=np.float64).copy()

    def object_pos(self) -> np.ndarray:
        return np.asarray(self._env.sim.data.body_xpos[self._object_body], dtype=np.float64).copy()

    def task_state(self) -> dict[str, Any]:
        """Privileged simulator state for tests and scripted experts (not part of Observation):
        ``gripper`` and ``object`` positions (m, world), ``table_z``, ``object_half`` (the object's half
        height, m) and, where the task has one, ``target``: where the object goes (PickPlaceCan: its
        bin quadrant's centre on the bin floor; Stack: the top face of cubeB)."""
        rs = self._env
        out: dict[str, Any] = {"gripper": self.eef_pos(), "object": self.object_pos(), "table_z": self.table_z,
                               "task": self.task}
        if self.task == "Lift":
            out["object_half"] = float(rs.cube.size[2])
        elif self.task == "Stack":
            out["object_half"] = float(rs.cubeA.size[2])
            b = np.asarray(rs.sim.data.body_xpos[rs.sim.model.body_name2id("cubeB_main")], dtype=np.float64)
            out["target"] = b + np.array([0.0, 0.0, float(rs.cubeB.size[2])])
        elif self.task == "PickPlaceCan":
            obj = rs.objects[rs.object_id]
            out["object_half"] = float(obj.vertical_radius if hasattr(obj, "vertical_radius") else 0.06)
            out["target"] = np.asarray(rs.target_bin_placements[rs.object_id], dtype=np.float64).copy()
        return out

    def step_count(self) -> int:
        return self._steps

    def camera(self, name: str = REFERENCE) -> CameraModel:
        """``CameraModel`` of ``agentview`` or ``robot0_eye_in_hand`` at the current state."""
        if name not in self._cam_ids:
            raise ValueError(f"camera {name!r}: expected one of {', '.join(self._cam_ids)}")
        cid = self._cam_ids[name]
        sim = self._env.sim
        H, W = self.image_size if name == REFERENCE else self.wrist_size
        T = opencv_pose_from_mujoco(sim.data.cam_xpos[cid], sim.data.cam_xmat[cid])
        return CameraModel(K=intrinsics_from_fovy(float(sim.model.cam_fovy[cid]), W, H), T_world_from_cam=T,
                           width=W, height=H)

    def metric_depth(self, normalised: np.ndarray) -> np.ndarray:
        """Metres (z-depth) from MuJoCo's normalised depth buffer (module docstring)."""
        d = np.asarray(normalised, dtype=np.float64)
        return (self.near / (1.0 - d * (1.0 - self.near / self.far))).astype(np.float32)

    def _state(self) -> np.ndarray:
        o = self._obs_raw
        q = np.asarray(o["robot0_gripper_qpos"], dtype=np.float64)
        return np.array([*o["robot0_eef_pos"], abs(q[0] - q[1])], dtype=np.float32)

    def _observe(self) -> Observation:
        o = self._obs_raw
        if self.render:
            rgb = np.ascontiguousarray(o[f"{REFERENCE}_image"], dtype=np.uint8)
            depth = self.metric_depth(o[f"{REFERENCE}_depth"][..., 0])
            wrist = np.ascontiguousarray(o[f"{WRIST}_image"], dtype=np.uint8)
        else:  # render=False: blank images (scripted-expert statistics read the privileged state only)
            (H, W), (h, w) = self.image_size, self.wrist_size
            rgb, wrist = np.zeros((H, W, 3), np.uint8), np.zeros((h, w, 3), np.uint8)
            depth = np.zeros((H, W), np.float32)
        return Observation(rgb=rgb, depth=depth, wrist=wrist, state=self._state(), camera=self.camera(REFERENCE),
                           timestamp=float(self._env.sim.data.time),
                           extras={"camera_wrist": self.camera(WRIST), "step": self._steps,
                                   "eef_quat": [float(x) for x in o["robot0_eef_quat"]],
                                   "depth_range": self._spec.depth_range}).validate()

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"{type(self).__name__} is closed")
