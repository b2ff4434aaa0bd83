"""A robomimic image + depth dataset written exactly as robomimic's ``dataset_states_to_obs.py
--depth`` writes one, from views rendered by our own MuJoCo.

The scene mimics robosuite's Lift: a table whose top is the plane z = TABLE_TOP (0.8 m, robosuite's
table offset), a cube, robosuite's ``agentview`` camera (pos 0.5 0 1.35, quat 0.653 0.271 0.271
0.653) and a ``robot0_eye_in_hand`` camera on a moving gripper with an end-effector site.
What is stored follows robomimic's source:

- images and depth right way up (``EnvRobosuite.get_observation`` reverses robosuite's rows; the
  MuJoCo Python renderer already returns rows top first);
- ``*_depth`` (T, H, W, 1) float32 metric z-depth (``get_real_depth_map``; the renderer's depth
  mode gives metres directly);
- ``camera_info`` per demo, computed once at the first state (``get_camera_info``):
  intrinsics ``[[f, 0, W/2], [0, f, H/2], [0, 0, 1]]``, ``f = 0.5 H / tan(fovy pi / 360)``;
  extrinsics ``make_pose(cam_xpos, cam_xmat) @ diag(1, -1, -1, 1)``, and for eye-in-hand cameras
  that matrix ``.dot(eef_pose_inv)``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from stereopatch.envs import _gl  # noqa: F401  (picks the headless GL backend before mujoco)
import mujoco  # noqa: E402

TABLE_TOP = 0.8
H, W = 48, 64
T = 4
CAMERAS = ("agentview", "robot0_eye_in_hand")

XML = f"""
<mujoco model="lift_like">
  <visual>
    <global offwidth="{W}" offheight="{H}"/>
    <quality offsamples="0"/>
    <map znear="0.01" zfar="10"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".62 .55 .45" rgb2=".35 .32 .3" width="64" height="64"/>
    <material name="wood" texture="grid" texrepeat="6 6"/>
  </asset>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="table" type="box" size="0.4 0.4 0.025" pos="0 0 {TABLE_TOP - 0.025}" material="wood"/>
    <geom name="cube" type="box" size="0.02 0.02 0.02" pos="0.02 0.04 {TABLE_TOP + 0.02}" rgba=".8 .1 .1 1"/>
    <camera name="agentview" pos="0.5 0 1.35" quat="0.653 0.271 0.271 0.653" fovy="45"/>
    <body name="gripper" mocap="true" pos="-0.1 0 1.05">
      <geom type="box" size="0.01 0.03 0.01" rgba=".2 .2 .2 1" contype="0" conaffinity="0"/>
      <site name="gripper0_right_grip_site" pos="0 0 -0.06"/>
      <camera name="robot0_eye_in_hand" pos="0.05 0 0" quat="0 0.707108 0.707108 0" fovy="75"/>
    </body>
  </worldbody>
</mujoco>
"""


def _pose(pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    T_ = np.eye(4)
    T_[:3, :3] = np.asarray(rot).reshape(3, 3)
    T_[:3, 3] = pos
    return T_


def _axis_quat(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.array([np.cos(angle / 2), *(np.sin(angle / 2) * axis)])


def render_scene() -> dict:
    """Rendered frames, robomimic's camera_info and the ground truth used to check an import."""
    model = mujoco.MjModel.from_xml_string(XML)
    data = mujoco.MjData(model)
    r = mujoco.Renderer(model, H, W)
    site = model.site("gripper0_right_grip_site").id
    out: dict = {"rgb": {c: [] for c in CAMERAS}, "depth": {c: [] for c in CAMERAS}, "eef_pos": [], "eef_quat": []}
    camera_info, true_wrist_pose = {}, None
    try:
        for t in range(T):
            data.mocap_pos[0] = [-0.1 + 0.02 * t, 0.01 * t, 1.05 - 0.01 * t]
            data.mocap_quat[0] = _axis_quat([0.2, 0.3, 1.0], 0.4 + 0.1 * t)
            mujoco.mj_forward(model, data)
            for c in CAMERAS:
                r.update_scene(data, camera=c)
                out["rgb"][c].append(r.render().copy())
                r.enable_depth_rendering()
                out["depth"][c].append(r.render().astype(np.float32)[..., None])
                r.disable_depth_rendering()
            if t == 0:
                r.enable_segmentation_rendering()
                r.update_scene(data, camera="agentview")
                seg = r.render()
                r.disable_segmentation_rendering()
                out["table_mask"] = (seg[..., 0] == model.geom("table").id) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM))
                eef = _pose(data.site_xpos[site], data.site_xmat[site])
                for c in CAMERAS:  # robomimic's get_camera_info, line by line
                    cid = model.camera(c).id
                    f = 0.5 * H / np.tan(model.cam_fovy[cid] * np.pi / 360)
                    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]])
                    R = _pose(data.cam_xpos[cid], data.cam_xmat[cid]) @ np.diag([1.0, -1.0, -1.0, 1.0])
                    if "eye_in_hand" in c:
                        true_wrist_pose = R.copy()
                        eef_inv = np.zeros((4, 4))
                        eef_inv[:3, :3] = eef[:3, :3].T
                        eef_inv[:3, 3] = -eef_inv[:3, :3].dot(eef[:3, 3])
                        eef_inv[3, 3] = 1.0
                        R = R.dot(eef_inv)
                    camera_info[c] = dict(intrinsics=K.tolist(), extrinsics=R.tolist())
            out["eef_pos"].append(data.site_xpos[site].copy())
            q = np.zeros(4)
            mujoco.mju_mat2Quat(q, data.site_xmat[site])
            out["eef_quat"].append(q[[1, 2, 3, 0]])  # robosuite: xyzw
    finally:
        r.close()
    out["camera_info"] = camera_info
    out["true_wrist_pose"] = true_wrist_pose
    out["table_top"] = float(model.geom("table").pos[2] + model.geom("table").size[2])
    return out


def write_robomimic(path: Path, scene: dict, demos: int = 2) -> Path:
    """The scene as robomimic writes an image + depth dataset (the same frames in every demo)."""
    import h5py

    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        for d in range(demos):
            g = data.create_group(f"demo_{d}")
            obs = {f"{c}_image": np.stack(scene["rgb"][c]) for c in CAMERAS}
            obs |= {f"{c}_depth": np.stack(scene["depth"][c]) for c in CAMERAS}
            obs |= {"robot0_eef_pos": np.stack(scene["eef_pos"]), "robot0_eef_quat": np.stack(scene["eef_quat"]),
                    "robot0_gripper_qpos": rng.uniform(0, 0.04, (T, 2)), "object": rng.standard_normal((T, 10))}
            actions = rng.uniform(-1, 1, (T, 7))
            rewards = np.zeros(T)
            rewards[-1] = float(d == 0)
            g.create_dataset("actions", data=actions)
            g.create_dataset("states", data=rng.standard_normal((T, 32)))
            g.create_dataset("rewards", data=rewards)
            g.create_dataset("dones", data=(np.arange(T) == T - 1).astype(np.int64))
            for k, v in obs.items():
                g.create_dataset(f"obs/{k}", data=v)
                g.create_dataset(f"next_obs/{k}", data=np.concatenate([v[1:], v[-1:]]))
            g.attrs["model_file"] = XML
            g.attrs["num_samples"] = T
            g.attrs["camera_info"] = json.dumps(scene["camera_info"], indent=4)
        data.attrs["total"] = T * demos
        data.attrs["env_args"] = json.dumps({
            "env_name": "Lift", "env_version": "1.5.1", "type": 1,
            "env_kwargs": {"control_freq": 20, "camera_names": list(CAMERAS), "camera_heights": H,
                           "camera_widths": W, "camera_depths": True}}, indent=4)
    return path
