"""The study runner on a real embedded Ray instance with tiny cells (stack_extract, a few training
steps, two evaluation episodes): a raising stage is retried then reported with its log, a study
killed with SIGKILL resumes without redoing finished cells (and continues a half-trained one from
its checkpoint), Ray-distributed evaluation equals the serial one, the folder lock."""

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("ray")

from stereopatch.study.cells import read_json  # noqa: E402
from stereopatch.study.runner import StudyStateError, run_study  # noqa: E402
from stereopatch.study.spec import SpecError, load_spec, parse_spec  # noqa: E402
from stereopatch.study.states import CellState  # noqa: E402
from stereopatch.study.status import format_status, study_status  # noqa: E402

pytestmark = pytest.mark.slow


def tiny(tmp_path, variants=("patch_mlp",), steps=4, retries=1, **train):
    text = f"""
[study]
name = "tiny"
task = "stack_extract"
variants = {json.dumps(list(variants))}
[[coverage]]
demos = 2
[train]
steps = {steps}
batch_size = 4
ckpt_every = {train.pop("ckpt_every", 2)}
val_fraction = 0.0
threads = 1
{"".join(f"{k} = {json.dumps(v)}" + chr(10) for k, v in train.items())}
[eval]
episodes = 2
seed = 90000
[retries]
max = {retries}
"""
    p = tmp_path / "tiny.toml"
    p.write_text(text)
    return p


def test_a_raising_stage_is_retried_then_reported_with_its_log(tmp_path):
    # the spec check refuses lr = -1 up front; a stage that raises at run time is made by changing the
    # checked cell afterwards (the training's own config check then refuses it inside the train stage)
    with pytest.raises(SpecError, match=r"\[train\]\.lr"):
        load_spec(tiny(tmp_path, lr=-1.0, retries=1))
    study = load_spec(tiny(tmp_path, retries=1))
    study.cells[0].train["lr"] = -1.0
    out = tmp_path / "out"
    s = run_study(study, out, num_cpus=2, progress=False)
    assert s["done"] == 0 and len(s["failed"]) == 1
    f = s["failed"][0]
    assert f["stage"] == "train" and "--train.lr: must be > 0, got -1.0" in f["error"]
    cell = study.cells[0].to_dict()
    st = read_json(out / "cells" / cell["key"] / "state.json")
    assert st["status"] == "failed" and st["failed_stage"] == "train"
    assert CellState.parse(st["status"]) is CellState.FAILED
    assert st["attempts"]["train"] == 2  # the first attempt and one retry
    assert len(st["errors"]) == 2 and all("--train.lr: must be > 0" in e["traceback"] for e in st["errors"])
    log = Path(f["log"]).read_text()
    assert log.count("=== train patch_mlp-act-2-s0") == 2 and "DataError: --train.lr: must be > 0, got -1.0" in log
    assert (out / "data" / cell["data_key"] / "data.json").is_file()  # collection itself succeeded
    txt = format_status(study_status(out))
    assert "failed in train: DataError: --train.lr: must be > 0, got -1.0" in txt and f["log"] in txt
    # the CLI's exit status says so too, and a second driver on the same folder is refused
    with pytest.raises(StudyStateError, match="already holds study 'tiny'; pass --resume"):
        run_study(study, out, num_cpus=1, progress=False)


def test_study_folder_lock(tmp_path):
    import fcntl

    out = tmp_path / "out"
    out.mkdir()
    with open(out / ".lock", "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        f.write("pid 12345")
        f.flush()
        with pytest.raises(StudyStateError, match="in use by another 'study run' \\(pid 12345\\)"):
            run_study(load_spec(tiny(tmp_path)), out, progress=False)


def _kill_group(p):
    try:
        os.killpg(p.pid, signal.SIGKILL)  # the driver and what it started (its own session)
    except ProcessLookupError:
        pass


def test_resume_after_sigkill_skips_finished_cells_and_continues_training(tmp_path):
    spec = tiny(tmp_path, variants=("patch_mlp", "appearance"), steps=200, ckpt_every=5)
    study = load_spec(spec)
    first, second = [c.to_dict() for c in study.cells]
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "stereopatch.cli", "study", "run", str(spec), "--out", str(out),
           "--num-cpus", "1", "--quiet"]
    import psutil

    ours = {q.pid for q in psutil.Process().children(recursive=True)}
    p = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    done_eval = out / "cells" / first["key"] / "eval.json"
    half = out / "train" / second["train_key"] / "train_state.json"
    try:
        deadline = time.monotonic() + 400
        while time.monotonic() < deadline and not (done_eval.is_file() and half.is_file()):
            assert p.poll() is None, "the study ended before it could be killed"
            time.sleep(0.2)
        assert done_eval.is_file() and half.is_file()
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=30)
    finally:
        _kill_group(p)
        # what the driver started in sessions of its own (Ray's processes) goes too: the test suite is
        # a subreaper (tests/conftest.py), so they are below pytest, not below init
        left = [q for q in psutil.Process().children(recursive=True) if q.pid not in ours]
        for q in left:
            with contextlib.suppress(psutil.Error):
                q.kill()
        psutil.wait_procs(left, timeout=30)
    assert not (out / "train" / second["train_key"] / "done.json").is_file()
    # what the killed run left in state.json reads as the cell states: one done, one training
    assert [CellState.parse(read_json(out / "cells" / c["key"] / "state.json")["status"]) for c in (first, second)] \
        == [CellState.DONE, CellState.TRAINING]
    step_at_kill = read_json(half)["step"]
    assert 0 < step_at_kill < 200
    before = done_eval.read_bytes(), done_eval.stat().st_mtime_ns
    s = run_study(study, out, resume=True, num_cpus=1, progress=False)
    assert s["skipped"] == 1 and s["done"] == 1 and not s["failed"]
    assert (done_eval.read_bytes(), done_eval.stat().st_mtime_ns) == before  # not redone
    log = (out / "cells" / second["key"] / "log.txt").read_text()
    assert "=== train appearance-act-2-s0 (resume)" in log
    assert read_json(out / "train" / second["train_key"] / "done.json")["resumed"] is True
    # the resumed training continued the logged steps (none lost beyond the last checkpoint, none twice)
    steps = [json.loads(x)["step"] for x in (out / "train" / second["train_key"] / "train_log.jsonl")
             .read_text().splitlines()]
    assert steps == sorted(set(steps)) and steps[-1] == 200
    st = study_status(out)
    assert st["counts"] == {"done": 2}
    # all finished: nothing to do, no Ray -- even with the demonstrations and the trained policies
    # gone, as in a study folder that ships only its results
    shutil.rmtree(out / "data")
    shutil.rmtree(out / "train")
    again = run_study(study, out, resume=True, progress=False)
    assert again["skipped"] == 2 and again["ray"] is None
    assert study_status(out)["counts"] == {"done": 2}


def test_ray_evaluation_equals_the_serial_one(tmp_path):
    from stereopatch.evaluation.on_ray import RayExecutor
    from stereopatch.evaluation.evaluate import EpisodeRunner, SerialExecutor, evaluate
    from stereopatch.core.raynet import init_ray, shutdown_ray

    def stable(s):
        return [{k: v for k, v in r.items() if k not in ("wall_s", "finished")} for r in s["results"]]

    serial = evaluate("expert", "pick_place", 4, seed=424200, progress=False, executor=SerialExecutor())
    info = init_ray(num_cpus=2)
    try:
        assert info["address"].startswith("127.0.0.1:")
        dist = evaluate("expert", "pick_place", 4, seed=424200, progress=False, executor=RayExecutor(EpisodeRunner))
    finally:
        shutdown_ray(info)
    assert stable(dist) == stable(serial)
    assert [r["split"] for r in stable(dist)] == ["seen", "heldout", "seen", "heldout"]


def test_train_gpu_request_follows_the_spec():
    from stereopatch.study.runner import Scheduler

    raw = {"study": {"task": "stack_extract"}, "coverage": [{"demos": 2}], "eval": {"episodes": 2}}
    cell = parse_spec(raw).cells[0].to_dict()
    sched = Scheduler(root=Path("."), todo=[cell], states={cell["key"]: {"attempts": {}, "errors": []}}, tasks={},
                      board=None, gpu=True, progress=False)
    assert sched._opts("train", cell) == {"num_cpus": 1.0, "num_gpus": 1}  # auto + a GPU in the cluster
    sched.gpu = False
    assert sched._opts("train", cell) == {"num_cpus": 1.0, "num_gpus": 0}
    cell["resources"]["train_gpus"] = 0
    sched.gpu = True
    assert sched._opts("train", cell)["num_gpus"] == 0


def test_eval_cli_ray_address_local_gives_the_serial_results(tmp_path):
    from stereopatch.evaluation.evaluate import eval_cli

    outs = {}
    for name, kw in (("serial", {}), ("ray", {"ray_address": "local"})):
        js = tmp_path / f"{name}.json"
        assert eval_cli(policy="expert", task="pick_place", episodes=2, seed=515100, json_out=str(js), quiet=True,
                        **kw) == 0
        outs[name] = [{k: v for k, v in r.items() if k not in ("wall_s", "finished")}
                      for r in json.loads(js.read_text())["results"]]
    assert outs["ray"] == outs["serial"] and len(outs["ray"]) == 2


def test_unreachable_ray_address_is_one_clear_line(tmp_path, capsys):
    from stereopatch.core.raynet import free_port
    from stereopatch.study.cli import run

    spec = tiny(tmp_path)
    rc = run(str(spec), str(tmp_path / "out"), ray_address=f"127.0.0.1:{free_port()}", quiet=True)
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("study run: cannot connect to the Ray cluster at '127.0.0.1:")


def test_a_stage_waits_for_another_process_still_training_its_run(tmp_path):
    """The training lock: a second holder waits, and gives up after its wait naming the holder."""
    import fcntl

    from stereopatch.study.cells import _training_lock

    lock = tmp_path / ".run.lock"
    with open(lock, "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        f.write("pid 4242")
        f.flush()
        t0 = time.monotonic()
        with pytest.raises(RuntimeError, match=r"cell c: another process is still training it \(pid 4242\) after 1 s"):
            with _training_lock(lock, "cell c", wait_s=0.6):
                pass
        assert time.monotonic() - t0 >= 0.6
    with _training_lock(lock, "cell c", wait_s=0.6):  # released: taken at once
        assert lock.read_text() == f"pid {os.getpid()}"
