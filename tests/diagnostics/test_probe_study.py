"""``workbench probe-study``: the probes over a dataset as resumable per-episode units, the aggregate
against hand-computed values, SIGKILL safety, bad input, the Ray path."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from diag_toys import run_cli

from workbench.commands import probe_study as ps

FAST = ["--h-mm", "-20", "0", "20", "--per-episode", "2", "--k-max", "3", "--n-random", "1", "--n-boot", "200",
        "--no-progress"]
REPO = Path(__file__).resolve().parents[2]


def _units(out: Path) -> dict[str, dict]:
    return {f"{p.parent.name}:{p.stem}": json.loads(p.read_text()) for p in sorted((out / "units").glob("*/*.json"))}


def _study(capsys, setup, out, *extra):
    return run_cli(capsys, "probe-study", "--policy", setup["policy"], "--episodes", setup["episodes"],
                   "--out", str(out), *FAST, *extra)


def test_resume_skips_finished_units_and_redoes_corrupt_ones(setup, capsys, tmp_path):
    out = tmp_path / "job"
    rc, text, err = _study(capsys, setup, out)
    assert rc == 0, err
    assert "8 units run, 0 finished before" in text
    first = _units(out)
    assert sorted(first) == [f"{p}:{e}" for p in ("deletion", "depth-edit") for e in ("ep_a", "ep_b", "ep_c", "ep_d")]
    agg = json.loads((out / "aggregate.json").read_text())
    assert agg["ran"] == 8 and agg["skipped"] == 0 and Path(agg["plot"]).is_file()
    # the same folder again: refused without --resume
    rc, _, err = _study(capsys, setup, out)
    assert rc == 2 and "pass --resume" in err
    # --resume with other options: refused, naming what differs
    rc, _, err = _study(capsys, setup, out, "--resume", "--block", "1")
    assert rc == 2 and "other options" in err
    # --resume: nothing to do
    rc, text, err = _study(capsys, setup, out, "--resume")
    assert rc == 0 and "0 units run, 8 finished before, 0 redone" in text, err
    # a corrupt unit file and one holding another unit are reported and redone; a missing one is run
    (out / "units" / "depth-edit" / "ep_b.json").write_text('{"unit": "depth-ed')
    (out / "units" / "deletion" / "ep_c.json").write_text(json.dumps(first["deletion:ep_a"]))
    (out / "units" / "deletion" / "ep_d.json").unlink()
    rc, text, err = _study(capsys, setup, out, "--resume", "--json")
    assert rc == 0, err
    assert "unit depth-edit:ep_b is corrupt (unreadable" in err
    assert "unit deletion:ep_c is corrupt (it holds unit 'deletion:ep_a')" in err
    agg = json.loads(text)
    assert agg["ran"] == 3 and agg["skipped"] == 5 and sorted(agg["redone"]) == ["deletion:ep_c", "depth-edit:ep_b"]
    again = _units(out)
    for key in ("depth-edit:ep_b", "deletion:ep_c", "deletion:ep_d"):  # the redone units are the same numbers
        assert again[key]["result"] == first[key]["result"]


def test_aggregate_equals_hand_computed_values_from_the_units(setup, capsys, tmp_path):
    out = tmp_path / "job"
    rc, _, err = _study(capsys, setup, out, "--seed", "3")
    assert rc == 0, err
    units = _units(out)
    agg = json.loads((out / "aggregate.json").read_text())
    n_boot, seed = 200, 3
    # depth edit: per-episode slope = mean of its frames'; dataset = mean over all frames
    de = agg["depth_edit"]
    groups = [np.array([f["slope"] for f in units[f"depth-edit:{e['episode']}"]["result"]["frames"]])
              for e in de["episodes"]]
    for e, g in zip(de["episodes"], groups):
        assert e["slope"] == pytest.approx(g.mean(), abs=1e-12)
        assert e["slope"] == pytest.approx(units[f"depth-edit:{e['episode']}"]["result"]["slope"], abs=1e-9)
    allv = np.concatenate(groups)
    assert de["frames"] == allv.size and de["slope"] == pytest.approx(allv.mean(), abs=1e-12)
    rng = np.random.default_rng(seed)  # the bootstrap over frames, by hand
    boots = allv[rng.integers(0, allv.size, size=(n_boot, allv.size))].mean(1)
    assert de["slope_ci95_frames"] == pytest.approx([np.percentile(boots, 2.5), np.percentile(boots, 97.5)])
    rng = np.random.default_rng(seed)  # over episodes: whole episodes resampled
    pick = rng.integers(0, len(groups), size=(n_boot, len(groups)))
    boots = np.array([np.concatenate([groups[i] for i in row]).mean() for row in pick])
    assert de["slope_ci95_episodes"] == pytest.approx([np.percentile(boots, 2.5), np.percentile(boots, 97.5)])
    ctl = np.concatenate([[f["control_slope"] for f in units[f"depth-edit:{e['episode']}"]["result"]["frames"]]
                          for e in de["episodes"]])
    assert de["control_slope"] == pytest.approx(ctl.mean(), abs=1e-12)
    # deletion: a frame's area = mean of its curve; an episode's = mean over its frames (what the
    # deletion command reports for that episode); the dataset's = mean over all frames
    dl = agg["deletion"]
    for mod, pre in (("depth", ""), ("rgb", "rgb_")):
        for name in ("attention", "random", "saliency"):
            per_ep = [units[f"deletion:{e['episode']}"]["result"] for e in dl["episodes"]]
            for e, r in zip(dl["episodes"], per_ep):
                assert e["auc"][mod][name] == pytest.approx(r[f"{pre}auc_{name}"], abs=1e-9)
            allv = np.concatenate([r["frame_auc"][mod][name] for r in per_ep])
            assert dl["auc"][mod][name]["mean"] == pytest.approx(allv.mean(), abs=1e-12)
            assert dl["auc"][mod][name]["frames"] == allv.size


def test_aggregate_of_hand_made_units():
    """Episodes of 2 and 1 frames: the dataset slope weighs frames, not episodes."""
    def unit(ep, slopes, ctl):
        return {"episode": ep, "result": {"frames": [{"slope": s, "control_slope": c} for s, c in zip(slopes, ctl)],
                                          "readout": "grasp_z", "h_mm": [-1.0, 1.0]}}

    a = ps.aggregate_depth_edit([unit("a", [1.0, 2.0], [0.0, 0.5]), unit("b", [4.0], [None])], n_boot=500, seed=1)
    assert a["slope"] == pytest.approx(7 / 3) and a["control_slope"] == pytest.approx(0.25)
    assert [e["slope"] for e in a["episodes"]] == [1.5, 4.0] and a["episodes"][1]["control_slope"] is None
    assert a["frames"] == 3 and a["readouts"] == {"grasp_z": 2}
    lo, hi = a["slope_ci95_episodes"]
    assert 1.5 - 1e-9 <= lo <= hi <= 4.0 + 1e-9  # every resample's mean lies between the episodes' own
    assert ps.bootstrap_episodes_ci([np.array([2.0, 2.0]), np.array([2.0])], n_boot=50) == [2.0, 2.0]


def test_sigkill_mid_job_loses_no_finished_unit(setup, capsys, tmp_path):
    out = tmp_path / "job"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    cmd = [sys.executable, "-m", "workbench.cli", "probe-study", "--policy", setup["policy"], "--episodes",
           setup["episodes"], "--out", str(out), *FAST, "--h-mm", *[str(h) for h in range(-40, 41, 5)]]
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and p.poll() is None and not list((out / "units").glob("*/*.json")):
            time.sleep(0.01)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=30)
    kept = _units(out)  # every file there parses and holds its unit: writes are atomic
    assert kept, "no unit finished before the kill"
    for key, d in kept.items():
        probe, ep = key.split(":")
        assert ps.check_unit(d, probe, ep) is None
    argv = ["--policy", setup["policy"], "--episodes", setup["episodes"], "--out", str(out), *FAST,
            "--h-mm", *[str(h) for h in range(-40, 41, 5)], "--resume", "--json"]
    rc, text, err = run_cli(capsys, "probe-study", *argv)
    assert rc == 0, err
    agg = json.loads(text)
    assert agg["skipped"] == len(kept) and agg["ran"] == 8 - len(kept) and not agg["redone"]
    assert len(agg["depth_edit"]["episodes"]) == 4 and len(agg["deletion"]["episodes"]) == 4
    after = _units(out)
    assert all(after[k] == v for k, v in kept.items())  # finished units were not redone


def test_bad_input_gives_one_clear_line(setup, capsys, tmp_path):
    base = ["--policy", setup["policy"], "--episodes", setup["episodes"], "--out", str(tmp_path / "j"), "--no-progress"]
    for argv, msg in ((["--probe", "saliency"], "unknown probe 'saliency'; known: depth-edit, deletion, both"),
                      (["--episodes", str(tmp_path / "nope")], "does not exist"),
                      (["--policy", str(tmp_path / "nopol")], "policy checkpoint"),
                      (["--plot", str(tmp_path / "p.jpg")], "must end in .png or .svg"),
                      (["--h-mm", "5", "5"], "at least two different finite values"),
                      (["--k-max", "0"], "--k-max must be at least 1"),
                      (["--ray-address", "127.0.0.1:1"], "cannot connect to the Ray cluster")):
        rc, _, err = run_cli(capsys, "probe-study", *base, *argv)
        assert rc == 2 and msg in err, (argv, err)
        assert "Traceback" not in err
        assert not (tmp_path / "j" / "probe_study.json").exists()  # refused before anything was written
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "x.txt").write_text("not a job")
    rc, _, err = run_cli(capsys, "probe-study", *base[:4], "--out", str(busy), "--no-progress")
    assert rc == 2 and "is not empty and holds no probe study" in err


def test_units_on_an_embedded_ray_equal_the_in_process_ones(setup, capsys, tmp_path):
    pytest.importorskip("ray")
    import ray

    a, b = tmp_path / "serial", tmp_path / "ray"
    rc, _, err = _study(capsys, setup, a, "--probe", "deletion")
    assert rc == 0, err
    rc, text, err = _study(capsys, setup, b, "--probe", "deletion", "--ray-address", "local", "--json")
    assert rc == 0, err
    agg = json.loads(text)
    assert agg["ray"]["embedded"] is True and agg["ray"]["address"].startswith("127.0.0.1:")
    assert not ray.is_initialized()  # the job stopped the instance it started
    ua, ub = _units(a), _units(b)
    assert sorted(ua) == sorted(ub)
    for k in ua:
        np.testing.assert_allclose(ub[k]["result"]["frame_auc"]["depth"]["attention"],
                                   ua[k]["result"]["frame_auc"]["depth"]["attention"], atol=1e-6)


def test_resume_redoes_units_whose_numbers_are_all_nan_or_do_not_fit_their_frames(setup, capsys, tmp_path):
    out = tmp_path / "job"
    rc, _, err = _study(capsys, setup, out)
    assert rc == 0, err
    first = _units(out)
    for key, d in first.items():  # every unit a real run writes passes the check
        probe, ep = key.split(":")
        assert ps.check_unit(d, probe, ep) is None, key
    # deletion ep_a: every curve NaN (null) and one frame's areas missing; depth-edit ep_b: all slopes NaN
    a = json.loads(json.dumps(first["deletion:ep_a"]))
    a["result"]["curves"] = {name: [None] * len(c) for name, c in a["result"]["curves"].items()}
    (out / "units" / "deletion" / "ep_a.json").write_text(json.dumps(a))
    b = json.loads(json.dumps(first["depth-edit:ep_b"]))
    for f in b["result"]["frames"]:
        f["slope"] = f["control_slope"] = float("nan")  # json writes NaN, as a torn float() would
    (out / "units" / "depth-edit" / "ep_b.json").write_text(json.dumps(b))
    c = json.loads(json.dumps(first["deletion:ep_c"]))
    n = len(c["result"]["frames"])
    c["result"]["frame_auc"]["depth"]["attention"] = c["result"]["frame_auc"]["depth"]["attention"][:-1]
    (out / "units" / "deletion" / "ep_c.json").write_text(json.dumps(c))
    rc, text, err = _study(capsys, setup, out, "--resume", "--json")
    assert rc == 0, err
    assert re.search(r"unit deletion:ep_a is corrupt \(depth (attention|random|saliency) curve: all NaN\): redoing it",
                     err), err
    assert "unit depth-edit:ep_b is corrupt (per-frame slopes: all NaN): redoing it" in err
    assert f"unit deletion:ep_c is corrupt (depth attention areas: {n - 1} values for {n} frames)" in err
    agg = json.loads(text)
    assert sorted(agg["redone"]) == ["deletion:ep_a", "deletion:ep_c", "depth-edit:ep_b"] and agg["ran"] == 3
    again = _units(out)
    for key in ("deletion:ep_a", "deletion:ep_c", "depth-edit:ep_b"):  # redone: the same numbers as the first run
        assert again[key]["result"] == first[key]["result"]
    assert agg["deletion"]["curves"]["depth"]["attention"] == pytest.approx(
        json.loads((out / "aggregate.json").read_text())["deletion"]["curves"]["depth"]["attention"])
    assert all(v is not None for v in agg["deletion"]["curves"]["depth"]["attention"])


def _unit(probe, result):
    return {"unit": f"{probe}:e", "probe": probe, "episode": "e", "result": result}


def _deletion(**over):
    r = {"frames": [{}, {}, {}], "k": [1, 2],
         "frame_auc": {"depth": {"attention": [0.1, 0.2, 0.3], "random": [0.1, None, 0.2]}},
         "curves": {"attention": [0.1, 0.2], "random": [0.05, 0.1]}}
    r.update(over)
    return _unit("deletion", r)


@pytest.mark.parametrize("unit, why", [
    (_deletion(), None),
    (_deletion(curves={"attention": [None, None], "random": [0.05, 0.1]}), "depth attention curve: all NaN"),
    (_deletion(frame_auc={"depth": {"attention": [0.1, 0.2], "random": [0.1, 0.2, 0.3]}}),
     "depth attention areas: 2 values for 3 frames"),
    (_deletion(frame_auc={"depth": {"attention": [None, None, None], "random": [0.1, 0.2, 0.3]}}),
     "depth attention areas: all NaN"),
    (_deletion(frame_auc={"depth": {"attention": ["a", 0.2, 0.3], "random": [0.1, 0.2, 0.3]}}),
     "depth attention areas: not numbers"),
    (_deletion(curves={"attention": [0.1], "random": [0.05, 0.1]}),
     "depth attention curve: 1 values for 2 deletion sizes"),
    (_deletion(k=[]), "no deletion sizes k"),
    (_deletion(frames=[]), "no frames"),
    (_unit("depth-edit", {"frames": [{"slope": 0.5, "control_slope": None}, {"slope": None, "control_slope": 0.1}]}),
     None),
    (_unit("depth-edit", {"frames": [{"slope": None, "control_slope": 0.1}, {"slope": float("nan"),
                                                                             "control_slope": 0.2}]}),
     "per-frame slopes: all NaN"),
    (_unit("depth-edit", {"frames": [{"slope": 0.1}]}), "no per-frame slopes"),
])
def test_check_unit_on_hand_made_units(unit, why):
    assert ps.check_unit(unit, unit["probe"], "e") == why
