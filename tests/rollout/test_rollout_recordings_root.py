"""The recordings root of ``workbench serve``: live runs record there, a restart lists what is
there (damaged ones as damaged), the Rollout panel's "recorded:" line shows only the current run's
files, and ``--recordings`` that names a file is refused in one line."""

from __future__ import annotations

import functools
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

from rollout_helpers import ROOT
from rollout_helpers import wait_for as _wait_for

from workbench.rollout.service import close_service, service_for
from workbench.session import Session, default_recordings_root, repo_root

wait_for = functools.partial(_wait_for, timeout=60.0)


def _short_run(svc, seed: int, steps: int = 4) -> list[str]:
    before = svc.status()["recorded"]
    svc.start(env="sim:stack_extract", policy="expert", seed=seed, rate=0, max_steps=steps)
    assert svc.wait(120), "the rollout did not finish"
    return [i for i in svc.status()["recorded"] if i not in before]


def test_live_runs_record_under_the_root_and_a_restart_lists_them(tmp_path):
    from fastapi.testclient import TestClient

    from workbench.api import ApiConfig, create_app

    root = tmp_path / "recordings"
    s1 = Session([], [], data_roots=[tmp_path], recordings_dir=root)
    svc = service_for(s1)
    try:
        assert svc.record_root == root  # the Session's recordings root, not a temporary folder
        ids = _short_run(svc, seed=7)
    finally:
        close_service(s1)
    assert ids == ["recordings:expert_stack_extract_seed7_unfinished"]
    assert (root / "expert_stack_extract_seed7_unfinished" / "manifest.json").is_file()
    # a damaged recording beside it: listed as damaged, the others still listed
    (root / "broken").mkdir()
    (root / "broken" / "manifest.json").write_text("{not json", encoding="utf-8")

    s2 = Session([], [], data_roots=[tmp_path], recordings_dir=root)  # the restart
    app = create_app(s2, ApiConfig())
    try:
        with TestClient(app) as c:
            st = c.get("/api/rollout/status").json()
            assert st["state"] == "idle" and st["record_root"] == str(root)
            rows = {r["name"]: r for r in st["recordings"]}
            assert set(rows) == {"broken", "expert_stack_extract_seed7_unfinished"}
            row = rows["expert_stack_extract_seed7_unfinished"]
            assert (row["id"], row["policy"], row["task"], row["seed"], row["outcome"], row["steps"]) == (
                ids[0], "expert", "stack_extract", 7, "unfinished", 4)
            assert row["error"] is None
            bad = rows["broken"]
            assert bad["outcome"] == "damaged" and "manifest" in bad["error"]
            assert any("damaged recording 'broken'" in m for m in s2.messages)
            # in the Episode list, the recorded one opens with its 4 frames
            listed = {e["id"]: e for e in c.get("/api/episodes").json()["episodes"]}
            assert ids[0] in listed and listed[ids[0]]["frames"] == 4
            assert st["recorded"] == [r["id"] for r in st["recordings"]]
            # a new run beside them: a fresh name, the earlier recordings kept and still listed
            svc2 = service_for(s2)
            again = _short_run(svc2, seed=7)
            assert again == ["recordings:expert_stack_extract_seed7_unfinished-2"]
            names = [r["name"] for r in c.get("/api/rollout/status").json()["recordings"]]
            assert names.count("expert_stack_extract_seed7_unfinished") == 1 and names[-1].endswith("-2")
    finally:
        close_service(s2)


def test_the_recorded_line_shows_only_the_current_runs_files(tmp_path):
    import viser

    from workbench.viewer.rollout_panel import RolloutPanel

    session = Session([], [], data_roots=[tmp_path], recordings_dir=tmp_path / "rec")
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    v = SimpleNamespace(session=session, gui=server.gui, scene=server.scene, client=SimpleNamespace(client_id=0),
                        app=SimpleNamespace(refresh_all=lambda: None), state=SimpleNamespace(episode="a"))
    panel = RolloutPanel(v)
    svc = service_for(session)
    pre = svc.record_root.name  # "rec": the Session's recordings root
    try:
        first = _short_run(svc, seed=5)
        assert first == [f"{pre}:expert_stack_extract_seed5_unfinished"]
        assert wait_for(lambda: f"recorded: {first[0]} (in the episode list)" in panel.status.content, timeout=10)
        svc.start(env="sim:stack_extract", policy="expert", seed=6, rate=0, start_paused=True)
        # the second run: its own folder is being written, nothing of the first run is shown
        assert wait_for(lambda: "recording: expert_stack_extract_seed6_incomplete" in panel.status.content,
                        timeout=30), panel.status.content
        assert "seed5" not in panel.status.content and svc.status().get("run_recorded") == []
        svc.command("stop")
        assert svc.wait(60)
        assert svc.status()["run_recorded"] == [f"{pre}:expert_stack_extract_seed6_stopped"]
        assert wait_for(lambda: f"recorded: {pre}:expert_stack_extract_seed6_stopped (in the episode list)"
                        in panel.status.content, timeout=10), panel.status.content
        assert "seed5" not in panel.status.content
        # the API's lists keep both runs
        assert svc.status()["recorded"] == first + [f"{pre}:expert_stack_extract_seed6_stopped"]
        assert pre == "rec"
    finally:
        panel.close()
        svc.close()
        server.stop()


def test_the_default_recordings_root_is_user_writable_and_never_sample_data(monkeypatch, tmp_path):
    monkeypatch.delenv("WORKBENCH_RECORDINGS", raising=False)
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    assert default_recordings_root() == tmp_path / "xdg" / "stereopatch-workbench" / "recordings"
    monkeypatch.delenv("XDG_DATA_HOME")
    d = default_recordings_root()
    assert d == Path.home() / ".local" / "share" / "stereopatch-workbench" / "recordings"
    assert not d.is_relative_to(repo_root() / "sample_data")
    monkeypatch.setenv("WORKBENCH_RECORDINGS", str(tmp_path / "mine"))
    assert default_recordings_root() == tmp_path / "mine"


def _workbench(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).parent / "workbench"
    return subprocess.run([str(exe), *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT,
                          stdin=subprocess.DEVNULL)


def test_serve_refuses_a_recordings_path_that_is_a_file_and_documents_the_option(tmp_path):
    f = tmp_path / "not-a-folder"
    f.write_text("x", encoding="utf-8")
    r = _workbench("serve", "--recordings", str(f), "--port", "0", "--viewer-port", "0", "--no-warm")
    assert r.returncode == 2, r.stdout + r.stderr
    err = r.stderr.strip()
    assert err == f"workbench serve: --recordings: recordings folder {str(f)!r} is a file, not a folder"
    assert "Traceback" not in r.stdout + r.stderr
    h = _workbench("serve", "--help")
    assert h.returncode == 0
    text = " ".join(h.stdout.replace("│", " ").split())  # tyro draws a box around the options
    assert "--recordings" in text and "live rollouts record their episodes here" in text
    assert "stereopatch-workbench/recordings" in text
