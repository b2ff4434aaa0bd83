"""Closed-loop probes: the paired campaign (control and intervention arms on the same reset seeds,
read back from the arms' results files), its statistics computed by hand from the discordant
counts, resumption after a kill, the interventions' edits, and bad input."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from stereopatch.evaluation.paired import (Intervention, PairedCampaign, ProbeEnv, ProbeError, arm_paths, box_mask,
                                           mcnemar_exact_p, newcombe_paired_interval, paired_summary, policy_grid,
                                           run_paired, target_cells)
from stereopatch.evaluation.results import EpisodeResult, ResultsFileError, ResultsWriter, read_results

ROOT = Path(__file__).resolve().parents[2]
POLICY = str(ROOT / "sample_data" / "policies" / "patch_mlp_act")
PY = sys.executable
Z = 1.959963984540054
# a box over the middle of the 10x20 grid, where the stacks stand: occluding its depth changes outcomes
CELLS = "1,4,8,15"


# -- by hand -------------------------------------------------------------------------------------


def _wilson(k, n):
    p = k / n
    den = 1 + Z * Z / n
    c = (p + Z * Z / (2 * n)) / den
    h = Z * math.sqrt(p * (1 - p) / n + Z * Z / (4 * n * n)) / den
    return max(0.0, c - h), min(1.0, c + h)


def _by_hand(ctl, itv):
    """delta, (L, U) and McNemar p of intervention - control, from the pairs (Newcombe 1998, method 10)."""
    n = len(ctl)
    e = sum(c and t for c, t in zip(ctl, itv))
    b = sum(c and not t for c, t in zip(ctl, itv))  # control only
    c_ = sum(t and not c for c, t in zip(ctl, itv))  # intervention only
    h = n - e - b - c_
    p1, p2 = (e + c_) / n, (e + b) / n
    l1, u1 = _wilson(e + c_, n)
    l2, u2 = _wilson(e + b, n)
    den = (e + c_) * (b + h) * (e + b) * (c_ + h)
    phi = (e * h - c_ * b) / math.sqrt(den) if den else 0.0
    d = p1 - p2
    lo = d - math.sqrt(max(0.0, (p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2))
    hi = d + math.sqrt(max(0.0, (u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2))
    m = b + c_
    p = 1.0 if m == 0 else min(1.0, 2 * sum(math.comb(m, k) for k in range(min(b, c_) + 1)) / 2 ** m)
    return d, (max(-1.0, lo), min(1.0, hi)), p, (b, c_)


def test_statistics_match_the_definitions():
    # a table with every cell filled: 40 pairs, 20 both, 3 control only, 12 intervention only, 5 neither
    ctl = [True] * 20 + [True] * 3 + [False] * 12 + [False] * 5
    itv = [True] * 20 + [False] * 3 + [True] * 12 + [False] * 5
    d, (lo, hi), p, (b, c) = _by_hand(ctl, itv)
    assert (b, c) == (3, 12) and d == pytest.approx(9 / 40)
    got_lo, got_hi = newcombe_paired_interval(20, 12, 3, 5)
    assert (got_lo, got_hi) == (pytest.approx(lo, abs=1e-12), pytest.approx(hi, abs=1e-12))
    assert lo < d < hi and 0 < lo  # 9 of 15 discordant pairs more: an interval above 0
    assert mcnemar_exact_p(3, 12) == pytest.approx(p, abs=1e-15)
    assert mcnemar_exact_p(3, 12) == pytest.approx(2 * sum(math.comb(15, k) for k in range(4)) / 2 ** 15)
    assert mcnemar_exact_p(0, 0) == 1.0 and mcnemar_exact_p(5, 5) == 1.0
    assert mcnemar_exact_p(0, 6) == pytest.approx(2 / 64)


def _arm_file(path, arm, outcomes, seed=7, splits=None):
    camp = {"policy": "expert", "policy_id": "expert", "task": "pick_place", "seed": seed, "episodes": len(outcomes),
            "env": {}, "schedule": "s", "milestone_order": ["reach"],
            "probe": {"arm": arm, "intervention": {} if arm == "control" else {"kind": "occlude", "grid": [10, 20],
                                                                              "cells": [0, 0, 1, 1], "modality": "depth"}}}
    with ResultsWriter(path, camp, fsync=False) as w:
        for i, ok in enumerate(outcomes):
            w.append(EpisodeResult(i, seed + i, ok, {"reach": ok}, None if ok else "empty", 10,
                                   split=(splits or ["seen", "heldout"])[i % 2]))


def test_summary_per_split_from_the_files(tmp_path):
    ctl = [True, True, True, False, True, True, False, True]
    itv = [False, True, False, False, True, False, True, True]
    paths = arm_paths(tmp_path / "p.json")
    _arm_file(paths["control"], "control", ctl)
    _arm_file(paths["intervention"], "intervention", itv)
    s = paired_summary(paths["control"], paths["intervention"])
    assert set(s["splits"]) == {"all", "seen", "heldout"} and s["complete"]
    for name, sel in (("all", range(8)), ("seen", range(0, 8, 2)), ("heldout", range(1, 8, 2))):
        c, t = [ctl[i] for i in sel], [itv[i] for i in sel]
        d, (lo, hi), p, (b, cc) = _by_hand(c, t)
        st = s["splits"][name]
        assert st["pairs"] == len(c) and st["table"]["control_only"] == b and st["table"]["intervention_only"] == cc
        assert st["difference"] == pytest.approx(d)
        assert st["difference_ci95"] == [pytest.approx(lo, abs=1e-12), pytest.approx(hi, abs=1e-12)]
        assert st["mcnemar_p"] == pytest.approx(p)
    # arms of different start states are refused
    other = tmp_path / "other.results.jsonl"
    _arm_file(other, "intervention", itv, seed=8)
    with pytest.raises(ResultsFileError, match="seed is 7 .* and 8"):
        paired_summary(paths["control"], other)


# -- the interventions' edits --------------------------------------------------------------------


@pytest.fixture(scope="module")
def sim():
    from stereopatch.envs import make_env

    env = make_env("stack_extract")
    obs = env.reset(seed=100000)
    yield env, obs
    env.close()


def test_occlude_fills_the_cells_and_nothing_else(sim):
    env, obs = sim
    iv = Intervention("occlude", cells=(1, 4, 8, 15), modality="both")
    out = ProbeEnv(env, iv).apply(obs)
    H, W = obs.depth.shape
    m = box_mask((1, 4, 8, 15), (10, 20), (H, W))
    # cell rows 1..8 of 10 cover pixel rows round(H/10)..round(9H/10), likewise columns
    assert m.sum() == (round(9 * H / 10) - round(H / 10)) * (round(16 * W / 20) - round(4 * W / 20))
    d = obs.depth[np.isfinite(obs.depth) & (obs.depth > 0)]
    assert np.all(out.depth[m] == np.float32(np.median(d)))
    assert np.array_equal(out.depth[~m], obs.depth[~m]) and np.array_equal(out.rgb[~m], obs.rgb[~m])
    assert np.all(out.rgb[m] == np.round(obs.rgb.reshape(-1, 3).astype(np.float64).mean(0)).astype(np.uint8))
    assert np.array_equal(out.wrist, obs.wrist) and np.array_equal(out.state, obs.state)


def test_depth_edit_moves_the_target_region_only(sim):
    env, obs = sim
    cells = target_cells(obs, env.task_state(), (10, 20))
    assert cells is not None
    out = ProbeEnv(env, Intervention("depth-edit", h_mm=25.0)).apply(obs)
    m = box_mask(cells, (10, 20), obs.depth.shape)
    diff = out.depth.astype(np.float64) - obs.depth
    assert np.allclose(diff[m], 0.025, atol=1e-6) and np.all(diff[~m] == 0)
    # the stack's top face projects inside the box
    from stereopatch.core.geometry import project

    top = np.asarray(env.task_state()["top_pos"])
    uv, _ = project(top[None], obs.camera)
    r, c = int(uv[0, 1] * 10 / obs.depth.shape[0]), int(uv[0, 0] * 20 / obs.depth.shape[1])
    assert cells[0] <= r <= cells[2] and cells[1] <= c <= cells[3]


def test_bad_interventions_are_refused_with_the_reason():
    with pytest.raises(ProbeError, match="unknown intervention 'blur'"):
        Intervention("blur")
    with pytest.raises(ProbeError, match="occlude needs a patch set"):
        Intervention("occlude")
    with pytest.raises(ProbeError, match=r"outside the 10x20 patch grid \(rows 0..9"):
        Intervention("occlude", cells=(0, 0, 10, 3))
    with pytest.raises(ProbeError, match="is empty"):
        Intervention("occlude", cells=(3, 0, 2, 3))
    with pytest.raises(ProbeError, match="not a policy checkpoint directory"):
        policy_grid(str(ROOT))
    assert policy_grid(POLICY) == (10, 20)


@pytest.mark.parametrize("args, message", [
    (["--intervention", "blur"], "unknown intervention 'blur'; known: depth-swap, occlude, depth-edit"),
    (["--intervention", "occlude", "--cells", "0,0,99,1"], "patch set 0,0,99,1 is outside the 10x20 patch grid"),
    (["--intervention", "occlude", "--cells", "1,2"], "patch set '1,2' must be four integers"),
    (["--intervention", "occlude"], "occlude needs a patch set"),
])
def test_cli_bad_input_is_one_line_exit_2(tmp_path, capsys, args, message):
    from workbench.cli import main

    rc = main(["closed-loop-probe", "--policy", POLICY, "--episodes", "2", "--out", str(tmp_path / "p.json"), *args])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not list(tmp_path.iterdir())  # nothing ran, nothing written


# -- a small campaign, killed and resumed --------------------------------------------------------


def _episodes_in(path: Path) -> int:
    if not path.exists():
        return 0
    return sum(1 for line in path.read_text().splitlines() if line.startswith('{"type": "episode"'))


@pytest.fixture(scope="module")
def probe(tmp_path_factory):  # about a minute of CPU: the slow tests below share it
    """4 start states per arm, occluding the depth of the middle cells: the CLI killed (SIGKILL)
    once the control arm has finished an episode, then resumed."""
    out = tmp_path_factory.mktemp("probe") / "probe.json"
    paths = arm_paths(out)
    cmd = [PY, "-m", "workbench.cli", "closed-loop-probe", "--policy", POLICY, "--task", "stack_extract",
           "--intervention", "occlude", "--cells", CELLS, "--episodes", "4", "--seed", "100000",
           "--out", str(out), "--quiet", "--json"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    t0 = time.monotonic()
    try:
        while _episodes_in(paths["control"]) < 1 and proc.poll() is None and time.monotonic() - t0 < 300:
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    before = _episodes_in(paths["control"])
    assert 1 <= before < 4, f"the kill came too late ({before} control episodes)"
    assert not out.exists() and _episodes_in(paths["intervention"]) == 0
    again = subprocess.run(cmd + ["--resume"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    return {"out": out, "paths": paths, "before": before, "summary": json.loads(again.stdout)}


@pytest.mark.slow
def test_resumed_probe_runs_only_what_was_missing(probe):
    s, before = probe["summary"], probe["before"]
    assert s["runs"]["control"]["episodes_resumed"] == before
    assert s["runs"]["control"]["episodes_run"] == 4 - before
    assert s["runs"]["intervention"] == {**s["runs"]["intervention"], "episodes_run": 4, "episodes_resumed": 0}
    for arm, path in probe["paths"].items():
        lines = [json.loads(x) for x in path.read_text().splitlines()]
        assert sorted(x["index"] for x in lines[1:]) == [0, 1, 2, 3]  # each episode once
        assert lines[0]["campaign"]["probe"]["arm"] == arm
    assert json.loads(probe["out"].read_text())["splits"] == s["splits"]
    # a resume with another intervention is refused, naming the arm file
    p = subprocess.run([PY, "-m", "workbench.cli", "closed-loop-probe", "--policy", POLICY, "--intervention",
                        "occlude", "--cells", "0,0,2,2", "--episodes", "4", "--seed", "100000",
                        "--out", str(probe["out"]), "--resume", "--quiet"], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 2 and "belongs to another probe arm" in p.stderr and "Traceback" not in p.stderr


@pytest.mark.slow
def test_arms_share_seeds_and_the_interval_is_the_hand_computed_one(probe):
    rc, ri = (read_results(probe["paths"][a]) for a in ("control", "intervention"))
    assert [r.seed for r in rc.episodes] == [r.seed for r in ri.episodes] == [100000 + i for i in range(4)]
    assert [r.index for r in rc.episodes] == [r.index for r in ri.episodes] == [0, 1, 2, 3]
    assert all(r.extras["arm"] == "intervention" and r.extras["intervention"]["changed_fraction_mean"] > 0.3
               for r in ri.episodes)
    assert rc.campaign["probe"] == {"arm": "control", "intervention": {}}
    assert ri.campaign["probe"]["intervention"]["cells"] == [1, 4, 8, 15]
    ctl, itv = [r.success for r in rc.episodes], [r.success for r in ri.episodes]
    d, (lo, hi), p, (b, c) = _by_hand(ctl, itv)
    st = probe["summary"]["splits"]["all"]
    assert st["pairs"] == 4 and (st["table"]["control_only"], st["table"]["intervention_only"]) == (b, c)
    assert st["difference"] == pytest.approx(d)
    assert st["difference_ci95"] == [pytest.approx(lo, abs=1e-12), pytest.approx(hi, abs=1e-12)]
    assert st["mcnemar_p"] == pytest.approx(p)
    assert set(probe["summary"]["splits"]) == {"all"}  # stack_extract has no seen / held-out split


@pytest.mark.slow
def test_control_arm_is_a_plain_campaign(probe, tmp_path):
    """The control arm's episodes are those of the plain campaign (one thread: deterministic here)."""
    from stereopatch.evaluation.evaluate import evaluate

    plain = evaluate(POLICY, "stack_extract", 2, seed=100000, progress=False)
    rc = read_results(probe["paths"]["control"])
    assert [(r.seed, r.success, r.failure) for r in rc.episodes[:2]] == \
        [(r["seed"], r["success"], r["failure"]) for r in plain["results"]]


@pytest.mark.slow
def test_depth_swap_runs_with_a_donor_scene(tmp_path):
    iv = Intervention("depth-swap", grid=(10, 20), donor_offset=7)
    s = run_paired(PairedCampaign("expert", "stack_extract", 1, iv, seed=100000), tmp_path / "swap.json",
                   fsync=False)
    ri = read_results(arm_paths(tmp_path / "swap.json")["intervention"])
    assert ri.campaign["probe"]["intervention"]["donor_offset"] == 7
    # the expert reads the simulator's state, not the observation: the swap changes pixels, not outcomes
    assert ri.episodes[0].extras["intervention"]["changed_fraction_mean"] > 0
    assert s["splits"]["all"]["table"]["control_only"] == s["splits"]["all"]["table"]["intervention_only"] == 0


@pytest.mark.slow
def test_a_probe_on_ray_equals_the_serial_one_per_split(tmp_path):
    """Both arms as Ray tasks on an embedded cluster (as a study runs): the arms' files hold what the
    serial run writes; pick_place has seen / held-out start states, so the summary has both splits,
    each with the interval and p computed by hand from that split's pairs."""
    pytest.importorskip("ray")
    paired = PairedCampaign("expert", "pick_place", 2, Intervention("occlude", cells=(1, 4, 8, 15)), seed=515100)

    def stable(path):
        return [{k: v for k, v in vars(r).items() if k not in ("wall_s", "finished")}
                for r in read_results(path).episodes]

    serial = run_paired(paired, tmp_path / "serial.json", fsync=False)
    dist = run_paired(paired, tmp_path / "ray.json", ray_address="local", fsync=False)
    for arm in ("control", "intervention"):
        assert stable(arm_paths(tmp_path / "ray.json")[arm]) == stable(arm_paths(tmp_path / "serial.json")[arm])
    assert dist["splits"] == serial["splits"] and set(dist["splits"]) == {"all", "seen", "heldout"}
    rc, ri = (read_results(arm_paths(tmp_path / "ray.json")[a]) for a in ("control", "intervention"))
    assert [r.seed for r in rc.episodes] == [r.seed for r in ri.episodes] == [515100, 515101]
    for name in ("all", "seen", "heldout"):
        sel = [i for i, r in enumerate(rc.episodes) if name == "all" or r.split == name]
        d, (lo, hi), p, (b, c) = _by_hand([rc.episodes[i].success for i in sel], [ri.episodes[i].success for i in sel])
        st = dist["splits"][name]
        assert st["pairs"] == len(sel) and (st["table"]["control_only"], st["table"]["intervention_only"]) == (b, c)
        assert st["difference"] == pytest.approx(d) and st["mcnemar_p"] == pytest.approx(p)
        assert st["difference_ci95"] == [pytest.approx(lo, abs=1e-12), pytest.approx(hi, abs=1e-12)]
    assert dist["splits"]["seen"]["pairs"] == dist["splits"]["heldout"]["pairs"] == 1


def test_an_unreachable_ray_address_is_one_line_exit_2(tmp_path, capsys):
    from stereopatch.core.raynet import free_port
    from workbench.cli import main

    rc = main(["closed-loop-probe", "--policy", "expert", "--intervention", "occlude", "--cells", "0,0,1,1",
               "--episodes", "1", "--out", str(tmp_path / "p.json"), "--quiet",
               "--ray-address", f"127.0.0.1:{free_port()}"])
    err = capsys.readouterr().err
    assert rc == 2 and "cannot connect to the Ray cluster" in err and len(err.strip().splitlines()) == 1, err
