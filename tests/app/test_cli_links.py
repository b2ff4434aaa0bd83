"""Deep links for the command line (``deeplinks.cli_link``: the ids ``workbench serve`` gives) and
``workbench swap --auto`` pairing the episodes of their own task (pick_place, not only stack_extract)."""

from __future__ import annotations

import json
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import numpy as np

from app_toys import H, W, camera
from workbench.deeplinks import cli_link, episode_id, parse
from workbench.session import Session


def _pick_place(path: Path, seed: int, frames: int = 4) -> Path:
    from stereopatch.data.store import EpisodeMeta, EpisodeWriter

    rng = np.random.default_rng(seed)
    meta = EpisodeMeta(fps=10, task="pick_place", cameras={"rgb": camera()}, state_names=["x", "y", "z", "opening"],
                       action_names=["x", "y", "z", "gripper"])
    with EpisodeWriter(path, meta, fsync=False) as w:
        for t in range(frames):
            w.append({"rgb": rng.integers(0, 256, (H, W, 3), dtype=np.uint8), "depth": np.full((H, W), 1.0, np.float32),
                      "wrist": rng.integers(0, 256, (16, 16, 3), dtype=np.uint8),
                      "state": np.array([0.01 * t, 0.0, 0.2, 0.04], np.float32),
                      "action": np.array([0.01 * t, 0.0, 0.2, 0.0], np.float32)})
    return path


def test_cli_link_names_the_episode_as_serve_registers_it(app_data, monkeypatch):
    root = app_data["stack"]
    s = Session([app_data["policies"] / "tiny_sp"], [root], data_roots=[app_data["root"]])
    ep = root / "ep1"
    assert episode_id(root, ep) in s.episode_ids()
    monkeypatch.delenv("WORKBENCH_VIEWER_URL", raising=False)
    url = cli_link(policy=str(app_data["policies"] / "tiny_sp"), episodes=root, episode_path=ep, frame=2, patch=(1, 3),
                   tab="Swaps")
    assert url.startswith("http://127.0.0.1:8080/?")
    q = {k: v[0] for k, v in parse_qs(urlsplit(url).query).items()}
    assert q == {"policy": "tiny_sp", "episode": "stack_extract:ep1", "frame": "2", "patch": "1,3", "tab": "Swaps"}
    r = parse(url, policies=s.policy_names(), episodes=s.episode_ids(), frames=s.frames, grid=lambda _: (4, 8),
              tabs=["Swaps"], current_policy=None, current_episode=None)
    assert not r.ignored and (r.policy, r.episode, r.frame, r.patch, r.tab) == ("tiny_sp", "stack_extract:ep1", 2, (1, 3), "Swaps")
    monkeypatch.setenv("WORKBENCH_VIEWER_URL", "http://127.0.0.1:9999/viewer/?websocket=x")
    url = cli_link(policy="ws://127.0.0.1:7000", frame=0)
    assert url == "http://127.0.0.1:9999/viewer/?websocket=x&policy=ws://127.0.0.1:7000&frame=0"


def test_swap_auto_pairs_pick_place_episodes(app_data, tmp_path, capsys):
    from workbench.commands.diagnostics import swap

    root = tmp_path / "pp"
    for i in range(3):
        _pick_place(root / f"ep{i}", i)
    rc = swap(str(app_data["policies"] / "tiny_sp"), str(root), auto=True, phases=(0.0, 1.0), per_pair=True,
              n_boot=50, feature_cache=False, device="cpu", json=True)
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["mode"] == "auto" and out["pairs"] == 6  # ep0->ep1, ep1->ep2, ep2->ep0 at two phases
    labels = {r["label"].replace("@0", "@").replace("@3", "@") for r in out["results"]}
    assert labels == {"ep0@ <- ep1@", "ep1@ <- ep2@", "ep2@ <- ep0@"}, labels
