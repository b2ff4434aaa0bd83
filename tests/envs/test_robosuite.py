"""robosuite as a simulator (docs/simulator.md, "robosuite"): the real robosuite 1.5.2 in
``.venv-robosuite`` (the project's own environment cannot import it), driven through a subprocess;
then a bridge round trip from this environment."""

from __future__ import annotations

import importlib.util
import json
import os
import select
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
RS_PY = ROOT / ".venv-robosuite" / "bin" / "python"
BUILD = "scripts/robosuite_env.sh"

pytestmark = pytest.mark.timeout(600)
needs_robosuite = pytest.mark.skipif(not RS_PY.exists(), reason=f"no .venv-robosuite: build it with `bash {BUILD}`")


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "WORKBENCH_BRIDGE_TOKEN"}
    env.update(MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    return env


# Runs in .venv-robosuite; prints one JSON line of measurements the test checks. Table pixels are
# chosen by geometry alone (their ray meets the table-top plane inside the table and on its near
# half, away from the robot's base), never by their depth.
PROBE = r'''
import json, sys
import numpy as np
from robosuite.utils import camera_utils as CU
from stereopatch.envs.robosuite_env import RobosuiteEnv, REFERENCE
from stereopatch.core.geometry import backproject, project

env = RobosuiteEnv("Lift")
obs = env.reset(seed=7)
rs = env.robosuite_env
sim = rs.sim
out = {"rgb": list(obs.rgb.shape), "depth": list(obs.depth.shape), "wrist": list(obs.wrist.shape),
       "state": list(obs.state.shape), "dtypes": [str(obs.rgb.dtype), str(obs.depth.dtype), str(obs.wrist.dtype)],
       "rgb_std": float(obs.rgb.std()), "wrist_std": float(obs.wrist.std())}
H, W = obs.depth.shape
raw = rs._get_observations(force_update=True)[REFERENCE + "_depth"][..., 0]
out["depth_vs_robosuite"] = float(np.abs(env.metric_depth(raw) - CU.get_real_depth_map(sim, raw)).max())
cam = obs.camera
out["T_vs_robosuite"] = float(np.abs(cam.T_world_from_cam - CU.get_camera_extrinsic_matrix(sim, REFERENCE)).max())
K_rs = CU.get_camera_intrinsic_matrix(sim, REFERENCE, H, W)
out["K"], out["K_rs"] = cam.K.tolist(), K_rs.tolist()
# table plane
tz = env.table_z
tx, ty = rs.model.mujoco_arena.table_offset[:2]
hx, hy = rs.table_full_size[0] / 2, rs.table_full_size[1] / 2
vs, us = np.mgrid[0:H, 0:W]
rays = np.stack([(us - cam.K[0, 2]) / cam.K[0, 0], (vs - cam.K[1, 2]) / cam.K[1, 1], np.ones_like(us, float)], -1)
R, t = cam.T_world_from_cam[:3, :3], cam.T_world_from_cam[:3, 3]
dw = rays @ R.T
s = (tz - t[2]) / dw[..., 2]
hit = t + s[..., None] * dw
obj = env.object_pos()
sel = ((s > 0) & (np.abs(hit[..., 0] - tx) < hx - 0.02) & (np.abs(hit[..., 1] - ty) < hy - 0.02)
       & (hit[..., 0] > tx + 0.08) & (np.linalg.norm(hit[..., :2] - obj[:2], axis=-1) > 0.06))
pts, mask = backproject(obs.depth, cam)
err = np.abs(pts[..., 2] - tz)[sel & mask]
out["table_pixels"] = int(sel.sum())
out["table_err_median"] = float(np.median(err))
out["table_within_3mm"] = float((err < 0.003).mean())
# the cube re-projects to its pixel; robosuite's own projection agrees
uv, z = project(obj, cam)
out["cube_uv"], out["cube_z"] = uv.tolist(), float(z)
rc = CU.project_points_from_world_to_camera(obj[None], CU.get_camera_transform_matrix(sim, REFERENCE, H, W), H, W)[0]
out["cube_rc_robosuite"] = [int(rc[0]), int(rc[1])]
u, v = int(round(uv[0])), int(round(uv[1]))
out["depth_at_cube"] = float(obs.depth[v, u])
out["rgb_at_cube"] = obs.rgb[v, u].tolist()
# seeded resets place the cube the same way; another seed elsewhere
env.reset(seed=7); a = env.object_pos()
env.reset(seed=8); b = env.object_pos()
out["same_seed"], out["other_seed"] = float(np.abs(a - obj).max()), float(np.abs(b - obj).max())
# steps: a target 10 cm above the hand raises it; the gripper command closes the fingers
z0, open0 = float(env.eef_pos()[2]), float(obs.state[3])
target = env.eef_pos() + np.array([0.0, 0.0, 0.10])
for _ in range(3):
    o2, info = env.step(np.array([*target, 1.0], np.float32))
out["rs_action"] = env.robosuite_action(np.array([*(env.eef_pos() + [0.2, -0.01, 0.0]), 0.0])).tolist()
out["dz"], out["d_open"] = float(env.eef_pos()[2] - z0), float(o2.state[3] - open0)
out["step"], out["success"], out["success_rs"] = info.step, info.success, bool(rs._check_success())
try:
    env.step(np.zeros(3, np.float32))
except ValueError as e:
    out["bad_action"] = str(e)
env.close()
print("PROBE " + json.dumps(out))
'''


@pytest.fixture(scope="module")
def probe() -> dict:
    p = subprocess.run([str(RS_PY), "-c", PROBE], cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=540)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("PROBE ")]
    assert p.returncode == 0 and lines, f"robosuite probe failed ({p.returncode}):\n{p.stderr[-3000:]}"
    return json.loads(lines[-1][6:])


@needs_robosuite
def test_reset_step_render_shapes(probe):
    assert probe["rgb"] == [160, 320, 3] and probe["depth"] == [160, 320] and probe["wrist"] == [64, 64, 3]
    assert probe["state"] == [4] and probe["dtypes"] == ["uint8", "float32", "uint8"]
    assert probe["rgb_std"] > 5 and probe["wrist_std"] > 2  # real renders, not blank frames
    assert probe["step"] == 3 and probe["success"] is False and probe["success_rs"] is False
    assert 0.01 < probe["dz"] < 0.1  # three OSC steps towards a target 10 cm up (the arm lags its goal)
    assert probe["d_open"] < -0.005  # gripper command 1 closes the fingers
    # the mapping onto robosuite's OSC input: position delta / 0.05 m clipped to 1, no rotation, -1 = open
    assert probe["rs_action"][0] == pytest.approx(1.0) and probe["rs_action"][1] == pytest.approx(-0.2, abs=1e-6)
    assert probe["rs_action"][3:6] == [0.0, 0.0, 0.0] and probe["rs_action"][6] == -1.0
    assert probe["bad_action"] == "action: expected 4 values (x, y, z, gripper), got 3"
    assert probe["same_seed"] == 0.0 and probe["other_seed"] > 1e-3


@needs_robosuite
def test_depth_in_metres_against_robosuite_and_the_table_plane(probe):
    assert probe["depth_vs_robosuite"] < 1e-4  # robosuite's get_real_depth_map (float32 rounding far away)
    assert probe["T_vs_robosuite"] < 1e-9  # robosuite's get_camera_extrinsic_matrix
    K, K_rs = np.array(probe["K"]), np.array(probe["K_rs"])
    assert K[0, 0] == pytest.approx(K_rs[0, 0]) and K[1, 1] == pytest.approx(K_rs[1, 1])
    assert K[0, 2] == pytest.approx(K_rs[0, 2] - 0.5) and K[1, 2] == pytest.approx(K_rs[1, 2] - 0.5)  # pixel centres
    assert probe["table_pixels"] > 3000
    assert probe["table_err_median"] < 0.002 and probe["table_within_3mm"] > 0.9


@needs_robosuite
def test_cube_reprojects_to_its_pixel(probe):
    u, v = probe["cube_uv"]
    assert 0 <= u < 320 and 0 <= v < 160
    row, col = probe["cube_rc_robosuite"]
    assert abs(row - v) <= 1 and abs(col - u) <= 1  # robosuite's own projection (integer pixels)
    # the depth there is the cube's near surface: between its centre and one cube size in front
    assert probe["cube_z"] - 0.05 < probe["depth_at_cube"] < probe["cube_z"]
    r, g, b = probe["rgb_at_cube"]
    assert r > g + 40 and r > b + 40  # Lift's cube is red


OTHERS = r'''
import json
import numpy as np
from stereopatch.envs.robosuite_env import RobosuiteEnv
from stereopatch.core.geometry import project
out = {}
for task in ("Stack", "PickPlaceCan", "NutAssemblySquare"):
    env = RobosuiteEnv(task)
    obs = env.reset(seed=1)
    uv, z = project(env.object_pos(), obs.camera)
    o2, info = env.step(np.array([*env.eef_pos(), 0.0], np.float32))
    out[task] = {"shapes": [list(obs.rgb.shape), list(obs.depth.shape), list(o2.wrist.shape)], "uv": uv.tolist(),
                 "z": float(z), "rgb_std": float(o2.rgb.std()), "step": info.step, "success": info.success,
                 "task": env.spec.task, "median_depth": float(np.median(obs.depth))}
    env.close()
print("OTHERS " + json.dumps(out))
'''


@needs_robosuite
def test_stack_pickplace_nutassembly_reset_step_render():
    p = subprocess.run([str(RS_PY), "-c", OTHERS], cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=540)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("OTHERS ")]
    assert p.returncode == 0 and lines, f"robosuite failed ({p.returncode}):\n{p.stderr[-3000:]}"
    out = json.loads(lines[-1][7:])
    for task, r in out.items():
        assert r["task"] == f"robosuite/{task}" and r["step"] == 1 and r["success"] is False
        assert r["shapes"] == [[160, 320, 3], [160, 320], [64, 64, 3]] and r["rgb_std"] > 5
        u, v = r["uv"]
        assert 0 <= u < 320 and 0 <= v < 160 and 0.3 < r["z"] < 2.0, (task, r)  # the object is in view
        assert 0.3 < r["median_depth"] < 3.0  # metres


SAMPLES = r"""
import json
import numpy as np
from stereopatch.envs.robosuite_env import RobosuiteEnv
out, obs, obj = {}, {}, {}
for n in (None, 0):  # one at a time: robosuite's renderers do not make their GL context current per render
    env = RobosuiteEnv("PickPlaceCan", render_samples=n)
    env.reset(seed=3)
    out[str(n)] = {"extras": env.spec.extras["render_samples"], "attr": env.render_samples}
    env.reset(seed=4)  # a reset rebuilds the sim from the XML: the setting stays
    out[str(n)]["after_reset"] = int(env.robosuite_env.sim.model._model.vis.quality.offsamples)
    obs[n], obj[n] = env.reset(seed=5), env.object_pos()
    env.close()
a, b = obs[None], obs[0]
out["rgb_mean_abs_diff"] = float(np.abs(a.rgb.astype(float) - b.rgb.astype(float)).mean())
out["rgb_px_changed"] = float((np.abs(a.rgb.astype(int) - b.rgb.astype(int)).max(-1) > 0).mean())
out["depth_median_abs_diff"] = float(np.median(np.abs(a.depth - b.depth)))
out["object_same"] = float(np.abs(obj[None] - obj[0]).max())
try:
    RobosuiteEnv("Lift", render_samples=99)
except ValueError as e:
    out["bad"] = str(e)
print("SAMPLES " + json.dumps(out))
"""


@needs_robosuite
def test_render_samples_turns_off_antialiasing_and_keeps_the_scene():
    """render_samples=0: MuJoCo's offscreen multisampling off (robosuite's default is 4), kept over
    resets, recorded in the spec; the same scene (object, depth) with only edge pixels changed."""
    p = subprocess.run([str(RS_PY), "-c", SAMPLES], cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=540)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("SAMPLES ")]
    assert p.returncode == 0 and lines, f"robosuite failed ({p.returncode}):\n{p.stderr[-3000:]}"
    out = json.loads(lines[-1][8:])
    assert out["None"]["extras"] == out["None"]["attr"] == out["None"]["after_reset"] == 4  # robosuite's default
    assert out["0"]["extras"] == out["0"]["attr"] == out["0"]["after_reset"] == 0
    # the same scene; multisampling's depth resolve is off by about a millimetre (the table plane:
    # 0.8 mm median error with 4 samples, under 1 um without), so depth agrees to a few millimetres
    assert out["object_same"] < 1e-9 and out["depth_median_abs_diff"] < 5e-3
    assert 0.0 < out["rgb_px_changed"] < 0.5 and 0.0 < out["rgb_mean_abs_diff"] < 10.0
    assert "render_samples must be an integer 0..16" in out["bad"] and "99" in out["bad"]


def test_render_samples_xml_edit_keeps_the_rest_of_the_model():
    import xml.etree.ElementTree as ET

    from stereopatch.envs.robosuite_env import _with_render_samples

    for xml in ('<mujoco><worldbody/></mujoco>', '<mujoco><visual><map znear="0.001"/></visual></mujoco>',
                '<mujoco><visual><quality shadowsize="2048" offsamples="4"/></visual></mujoco>'):
        root = ET.fromstring(_with_render_samples(xml, 0))
        q = root.find("visual/quality")
        assert q is not None and q.get("offsamples") == "0"
        assert len(root.findall("visual")) == 1 and len(root.findall("visual/quality")) == 1
    root = ET.fromstring(_with_render_samples('<mujoco><visual><map znear="0.001"/><quality shadowsize="2048"/>'
                                              '</visual><worldbody/></mujoco>', 2))
    assert root.find("visual/map").get("znear") == "0.001" and root.find("worldbody") is not None
    assert root.find("visual/quality").get("shadowsize") == "2048" and root.find("visual/quality").get("offsamples") == "2"


def test_make_env_names_the_robosuite_options():
    from stereopatch.envs import make_env

    with pytest.raises(ValueError, match="render_samples"):
        make_env("robosuite/Lift", antialias=0)


EXPERTS = r'''
import json
import numpy as np
from stereopatch.envs.robosuite_env import RobosuiteEnv
from stereopatch.envs.robosuite_experts import expert_success, make_robosuite_expert
out = {t: expert_success(t, seeds) for t, seeds in (("Lift", [0, 1]), ("Stack", [0]), ("PickPlaceCan", [0]))}
env = RobosuiteEnv("Lift", render=False)
state = env.task_state()
try:
    make_robosuite_expert(env)
    env.task = "NutAssemblySquare"
    make_robosuite_expert(env)
except KeyError as e:
    out["nut"] = str(e)
out["lift_state"] = {k: (np.asarray(v).tolist() if not isinstance(v, str) else v) for k, v in state.items()}
env.close()
print("EXPERTS " + json.dumps(out))
'''


@needs_robosuite
def test_scripted_experts_succeed_from_privileged_state():
    """Each expert on a few seeds, rolled without rendering (the 100-seed rates are bench/robosuite.py's):
    Lift lifts the cube, Stack puts cubeA on cubeB, PickPlaceCan puts the can in its bin quadrant;
    NutAssemblySquare has no expert and says why."""
    p = subprocess.run([str(RS_PY), "-c", EXPERTS], cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=540)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("EXPERTS ")]
    assert p.returncode == 0 and lines, f"robosuite failed ({p.returncode}):\n{p.stderr[-3000:]}"
    out = json.loads(lines[-1][8:])
    for task in ("Lift", "Stack", "PickPlaceCan"):
        r = out[task]
        assert r["task"] == f"robosuite/{task}" and r["successes"] == r["episodes"], r
        assert 0 < r["steps_mean"] < 300
    assert "no scripted expert for robosuite/NutAssemblySquare" in out["nut"] and "rotation" in out["nut"]
    st = out["lift_state"]
    # at reset robosuite places the cube 1 cm above the table top (its sampler's z_offset); it drops on the first steps
    assert 0.019 <= st["object_half"] <= 0.023 and -0.003 < st["object"][2] - st["table_z"] - st["object_half"] < 0.015


@pytest.mark.skipif(importlib.util.find_spec("robosuite") is not None, reason="robosuite is installed in this environment")
def test_without_robosuite_the_driver_says_how_to_build_it():
    """The project's own environment has no robosuite: the driver refuses in one line."""
    p = subprocess.run([sys.executable, "-m", "workbench.cli", "bridge", "--driver", "sim:robosuite/Lift", "--port", "0"],
                       cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120)
    assert p.returncode == 1 and p.stdout == ""
    assert p.stderr.strip().splitlines() == [
        "bridge: robosuite is not installed in this python (No module named 'robosuite'): build .venv-robosuite "
        "with `bash scripts/robosuite_env.sh` and run this with .venv-robosuite/bin/python"]


@pytest.mark.parametrize("args, message", [
    (["--driver", "sim:stack_extract", "--render-samples", "0"],
     "bridge: --render-samples is for sim:robosuite/TASK drivers (got --driver 'sim:stack_extract')"),
    (["--driver", "sim:robosuite/Lift", "--render-samples", "17"], "bridge: --render-samples must be 0..16 (got 17)"),
    (["--driver", "sim:robosuite/Lift", "--render-samples", "-1"], "bridge: --render-samples must be 0..16 (got -1)"),
])
def test_bridge_refuses_a_render_samples_that_does_not_fit(args, message):
    """Checked before any driver is built (so also where robosuite is not installed): one line, exit 1."""
    p = subprocess.run([sys.executable, "-m", "workbench.cli", "bridge", *args, "--port", "0"],
                       cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120)
    assert (p.returncode, p.stdout, p.stderr.strip().splitlines()) == (1, "", [message])


def test_rollout_refuses_a_render_samples_that_does_not_fit(capsys):
    """``workbench rollout --render-samples`` is for ``--env sim:robosuite/TASK``, 0..16: exit 2, one line."""
    from workbench.rollout.cli import rollout

    for env, n, msg in [("sim:stack_extract", 0, "rollout: --render-samples is for --env sim:robosuite/TASK (got "
                                                 "--env 'sim:stack_extract'; behind a bridge give it to workbench bridge)"),
                        ("ws://127.0.0.1:9", 0, "rollout: --render-samples is for --env sim:robosuite/TASK"),
                        ("sim:robosuite/Lift", 17, "rollout: --render-samples must be 0..16 (got 17)")]:
        assert rollout("expert", env=env, render_samples=n, quiet=True) == 2
        err = capsys.readouterr().err
        assert err.startswith(msg) and len(err.strip().splitlines()) == 1, err


@needs_robosuite
def test_bridge_round_trip(tmp_path):
    from workbench.rollout.bridge_client import BridgeEnv

    token_file = tmp_path / "token"
    env = {**_env(), "XDG_RUNTIME_DIR": str(tmp_path)}
    proc = subprocess.Popen([str(RS_PY), "-m", "workbench.cli", "bridge", "--driver", "sim:robosuite/Lift",
                             "--port", "0", "--host", "127.0.0.1", "--token-file", str(token_file),
                             "--deadman-ms", "5000", "--render-samples", "0"], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    try:
        buf, url, printed_token = b"", None, None
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and printed_token is None:
            assert proc.poll() is None, f"bridge exited: {proc.stderr.read().decode()[-3000:]}"
            r, _, _ = select.select([proc.stdout], [], [], 0.5)
            if r:
                buf += os.read(proc.stdout.fileno(), 4096)
            for line in buf.decode(errors="replace").splitlines():
                if line.startswith("bridge: serving sim:robosuite/Lift on ws://"):
                    url = line.split(" on ", 1)[1].split()[0]
                if line.startswith("bridge: token in "):
                    printed_token = line[len("bridge: token in "):].split(" (mode")[0]
        assert url and printed_token == str(token_file), buf.decode()
        with BridgeEnv(url, token_file=printed_token, timeout_s=300) as client:
            spec = client.spec
            assert spec.task == "robosuite/Lift" and spec.camera_names == ("agentview", "robot0_eye_in_hand")
            assert spec.action_names == ("x", "y", "z", "gripper") and spec.image_sizes["agentview"] == (160, 320)
            assert spec.extras["render_samples"] == 0  # --render-samples reached the renderer
            obs = client.reset(seed=3)
            assert obs.rgb.shape == (160, 320, 3) and obs.depth.shape == (160, 320) and obs.wrist.shape == (64, 64, 3)
            assert obs.camera is not None and (obs.camera.height, obs.camera.width) == (160, 320)
            assert abs(np.linalg.det(obs.camera.T_world_from_cam[:3, :3]) - 1) < 1e-6
            depth = obs.depth[np.isfinite(obs.depth) & (obs.depth > 0)]
            assert 0.3 < float(np.median(depth)) < 3.0  # metres
            x, y, z = (float(v) for v in obs.state[:3])
            for _ in range(2):
                obs, info = client.step(np.array([x, y, z + 0.1, 0.0], np.float32))
            assert info.step == 2 and not info.done and obs.state[2] > z + 0.005  # the hand rises
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
        proc.stdout.close()
        proc.stderr.close()
