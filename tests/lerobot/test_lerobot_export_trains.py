"""The LeRobot export as LeRobot 0.4.4 itself uses it, in its own environment (.venv-lerobot):
``LeRobotDataset`` reads every frame of a ``--depth-profile lerobot-0.4`` export in random order
(PyAV, as ``lerobot-train`` does here) with state and action equal to the native episodes, and
``lerobot-train`` runs ACT on it to a saved checkpoint. Tiny written episodes; skipped without
.venv-lerobot (``bash scripts/lerobot_env.sh``)."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("av")
pytest.importorskip("pyarrow")

from stereopatch.data.cli import export_episodes  # noqa: E402
from stereopatch.data.store import EpisodeMeta, EpisodeWriter, open_episode  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
VENV = ROOT / ".venv-lerobot"
READY = (VENV / "bin" / "python").exists() and (VENV / ".installed").exists()
pytestmark = pytest.mark.skipif(not READY, reason="no .venv-lerobot with LeRobot 0.4.4 (bash scripts/lerobot_env.sh)")

H, W, FPS = 32, 48, 20
LENGTHS = (11, 8)

# run by .venv-lerobot's python: every frame in a shuffled order, as one JSON line
READ_ALL = r"""
import json, random, sys
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
ds = LeRobotDataset("stereopatch/test", root=sys.argv[1], video_backend="pyav")
order = list(range(len(ds)))
random.Random(3).shuffle(order)
out = {"n": len(ds), "fps": ds.fps, "state": {}, "action": {}, "shapes": {}, "depth_grey": True, "frame_index": {}}
for i in order:
    s = ds[i]
    out["state"][i] = s["observation.state"].tolist()
    out["action"][i] = s["action"].tolist()
    out["frame_index"][i] = int(s["frame_index"])
    for k, v in s.items():
        if k.startswith("observation.images."):
            out["shapes"][k] = list(v.shape)
    d = s["observation.images.depth"].numpy()
    out["depth_grey"] &= bool(np.abs(d[0] - d[2]).max() < 1e-6)
print(json.dumps(out))
"""


def _episodes(root: Path) -> Path:
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    for i, n in enumerate(LENGTHS):
        with EpisodeWriter(root / f"ep_{i:04d}", EpisodeMeta(fps=FPS, task="pick_place"), fsync=False) as w:
            for t in range(n):
                rgb = np.stack([(xx * 5 + t * 9) % 256, (yy * 7 + t * 5) % 256, (xx + yy + 13 * t) % 256], -1)
                depth = (0.7 + 0.2 * np.sin((xx + 3 * t) / 6.0) + 0.01 * rng.random((H, W))).astype(np.float32)
                w.append({"rgb": rgb.astype(np.uint8), "depth": depth,
                          "state": rng.normal(size=4).astype(np.float32),
                          "action": rng.normal(size=4).astype(np.float32)})
            w.close({"success": True})
    return root


def _env() -> dict[str, str]:
    return {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "OMP_NUM_THREADS": "1",
            "WANDB_MODE": "disabled", "HF_HOME": os.environ.get("HF_HOME", str(Path.home() / ".cache" / "huggingface"))}


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    base = tmp_path_factory.mktemp("lerobot_trains")
    src = _episodes(base / "demos")
    out = base / "ds"
    assert export_episodes([src], out, depth_profile="lerobot-0.4", progress=False) == 0
    return src, out


def test_lerobot_reads_every_frame_in_random_order_with_the_native_state_and_action(exported):
    src, out = exported
    r = subprocess.run([str(VENV / "bin" / "python"), "-c", READ_ALL, str(out)], capture_output=True, text=True,
                       timeout=600, env=_env())
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["n"] == sum(LENGTHS) and got["fps"] == FPS
    assert got["shapes"] == {"observation.images.rgb": [3, H, W], "observation.images.depth": [3, H, W]}
    assert got["depth_grey"]  # R = G = B: the 8-bit depth codes as a grey image
    eps = [open_episode(p) for p in sorted(src.iterdir())]
    state = np.concatenate([e.array("state") for e in eps])
    action = np.concatenate([e.array("action") for e in eps])
    frame = np.concatenate([np.arange(n) for n in LENGTHS])
    for i in range(sum(LENGTHS)):  # float32 through parquet and torch: exactly the stored values
        np.testing.assert_array_equal(np.asarray(got["state"][str(i)], np.float32), state[i])
        np.testing.assert_array_equal(np.asarray(got["action"][str(i)], np.float32), action[i])
        assert got["frame_index"][str(i)] == frame[i]


def test_lerobot_train_runs_act_on_the_export_to_a_checkpoint(exported, tmp_path):
    _, out = exported
    run = tmp_path / "train"
    cmd = [str(VENV / "bin" / "lerobot-train"), "--dataset.repo_id=stereopatch/test", f"--dataset.root={out}",
           "--dataset.video_backend=pyav", "--policy.type=act", "--policy.device=cpu",
           "--policy.pretrained_backbone_weights=null", "--policy.push_to_hub=false",
           # a small ACT so that the test takes seconds; the proof in docs/interop.md uses the defaults
           "--policy.dim_model=32", "--policy.n_heads=2", "--policy.dim_feedforward=64",
           "--policy.n_encoder_layers=1", "--policy.n_vae_encoder_layers=1", "--policy.chunk_size=4",
           "--policy.n_action_steps=4", f"--output_dir={run}", "--steps=2", "--batch_size=2", "--save_freq=2",
           "--log_freq=1", "--num_workers=0", "--wandb.enable=false"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=_env(), cwd=tmp_path)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-3000:])
    model = run / "checkpoints" / "last" / "pretrained_model"
    for f in ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
        assert (model / f).is_file(), f
    cfg = json.loads((model / "config.json").read_text())
    assert cfg["type"] == "act"
    assert sorted(cfg["input_features"]) == ["observation.images.depth", "observation.images.rgb", "observation.state"]
    assert cfg["input_features"]["observation.images.depth"]["shape"] == [3, H, W]
    assert cfg["output_features"]["action"]["shape"] == [4]
