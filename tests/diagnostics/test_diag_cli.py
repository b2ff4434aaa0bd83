"""The diagnostics commands end to end, in process, on a tiny checkpoint and tiny stored episodes."""

import json

import numpy as np
import pytest
from diag_toys import CLI_HW, run_cli

H, W = CLI_HW


_run = run_cli


def test_attention_json(setup, capsys):
    rc, out, err = _run(capsys, "attention", "--policy", setup["policy"], "--episodes", setup["episodes"],
                        "--episode", "ep_b", "--frame", "2", "--row", "1", "--col", "3", "--maps", "--points", "--json")
    assert rc == 0, err
    d = json.loads(out)
    assert d["patch"] == [1, 3] and d["episode"] == "ep_b" and d["frame"] == 2 and d["grid"] == [4, 8]
    assert len(d["heads"]) == 4 and np.asarray(d["maps"]).shape == (2, 2, 4, 8)
    np.testing.assert_allclose(np.asarray(d["maps"]).sum(axis=(2, 3)), 1.0, atol=1e-5)
    assert len(d["points"]["points"]) == 32
    rc, out, _ = _run(capsys, "attention", "--policy", setup["policy"], "--episodes", setup["episodes"],
                      "--episode", "1", "--u", "127", "--v", "0")
    assert rc == 0 and "patch (0, 7)" in out


def test_saliency_and_support_json(setup, capsys, tmp_path):
    rc, out, err = _run(capsys, "saliency", "--policy", setup["policy"], "--episodes", setup["episodes"],
                        "--frame", "-1", "--maps", "--save", str(tmp_path / "s.npz"), "--json")
    assert rc == 0, err
    d = json.loads(out)
    assert d["frame"] == 5 and np.asarray(d["perception"]).shape == (1, 4, 8) and len(d["top_cells"]) == 5
    z = np.load(tmp_path / "s.npz")
    assert z["overlay"].shape == (1, H, W)
    rc, out, err = _run(capsys, "support", "--policy", setup["policy"], setup["fine"], "--episodes",
                        setup["episodes"], "--box", "31.5", "15.5", "47.5", "31.5", "--k", "2", "--ring", "2", "--json")
    assert rc == 0, err
    d = json.loads(out)
    r0, r1 = d["results"]
    assert r0["grid"] == [4, 8] and r0["rho"] == pytest.approx(1.0) and r1["rho"] == pytest.approx(4.0)
    assert r0["k"] == 2.0 and r0["ring"] == 2 and 0 <= r0["n_eff"] <= r0["covered_cells"]


def test_swap_auto_and_single(setup, capsys):
    rc, out, err = _run(capsys, "swap", "--policy", setup["policy"], "--episodes", setup["episodes"], "--auto",
                        "--phases", "0", "0.5", "--json")
    assert rc == 0, err
    d = json.loads(out)
    assert d["pairs"] == 4 and d["mode"] == "auto"
    for key in ("d_depth_median", "d_rgb_median", "ratio_median"):
        assert d[key] > 0
    lo, hi = d["ratio_ci95"]
    assert lo <= d["ratio_median"] <= hi
    rc, out, err = _run(capsys, "swap", "--policy", setup["policy"], "--episodes", setup["episodes"],
                        "--episode", "ep_a", "--frame", "1", "--donor-episode", "ep_a", "--donor-frame", "1",
                        "--json", "--per-pair")
    assert rc == 0, err
    d = json.loads(out)
    assert d["pairs"] == 1 and d["results"][0]["d_depth"] == 0.0 and d["results"][0]["d_rgb"] == 0.0
    assert d["ratio_median"] is None


def test_profile_json(setup, capsys):
    rc, out, err = _run(capsys, "profile", "--policy", setup["policy"], "--reps", "2", "--warmup", "1", "--json")
    assert rc == 0, err
    b = json.loads(out)["budgets"][0]
    assert b["budget_ms"] == pytest.approx(1000 / 30)
    assert [s["name"] for s in b["stages"]] == ["rgb_encoder", "depth_encoder", "fusion", "wrist", "head"]
    assert b["serial_p95_ms"] == pytest.approx(sum(s["p95_ms"] for s in b["stages"]), abs=1e-3)
    assert b["fits"] == (b["serial_p95_ms"] <= b["budget_ms"])


@pytest.mark.parametrize("args, needle", [
    (["attention", "--episode", "nope"], "unknown episode 'nope'"),
    (["attention", "--episode", "9"], "episode index 9 is out of range"),
    (["attention", "--frame", "6"], "frame 6 is out of range"),
    (["attention", "--row", "4", "--col", "0"], "outside the 4x8 patch grid"),
    (["attention", "--u", "500", "--v", "3"], "outside the 128x64 image"),
    (["support", "--box", "200", "10", "220", "20"], "outside the 128x64 image"),
    (["support", "--box", "20", "10", "10", "20"], "is empty"),
    (["support"], "exactly one"),
    (["swap"], "exactly one"),
])
def test_clear_errors(setup, capsys, args, needle):
    cmd, rest = args[0], args[1:]
    rc, out, err = _run(capsys, cmd, "--policy", setup["policy"], "--episodes", setup["episodes"], *rest)
    assert rc == 2 and needle in err and "Traceback" not in err, err


def test_missing_policy_is_a_clear_error(setup, capsys):
    rc, _, err = _run(capsys, "saliency", "--policy", str(setup["root"] / "nothing"), "--episodes", setup["episodes"])
    assert rc == 2 and "does not exist" in err
