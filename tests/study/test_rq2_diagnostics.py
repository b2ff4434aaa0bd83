"""``studies/rq2_diagnostics.py`` on a tiny pick_place study: the replays reproduce the evaluation,
the swap deltas follow what each variant reads (an RGB-only policy never moves with depth), and
the bias-table figures are those of the trained checkpoint."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from stereopatch.study import cells as C
from stereopatch.study.runner import prepare
from stereopatch.study.spec import parse_spec

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]


def test_diagnostics_script_on_a_tiny_study(tmp_path):
    import torch

    torch.set_num_threads(1)
    raw = {"study": {"name": "pp", "task": "pick_place", "variants": ["stereopatch", "appearance"]},
           "coverage": [{"anchors": [4], "demos_per_anchor": 1}],
           "train": {"steps": 3, "batch_size": 4, "val_fraction": 0.0, "threads": 1, "lr": 0.01},
           "eval": {"seen": 1, "heldout": 1, "seed": 71000}}
    cells = prepare(parse_spec(raw), tmp_path, resume=False)
    for cell in cells:
        for stage in (C.collect_stage, C.train_stage, C.eval_stage):
            stage(cell, tmp_path)
    names = {c["variant"]: c["name"] for c in cells}
    out = tmp_path / "diag.json"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, str(ROOT / "studies" / "rq2_diagnostics.py"), str(tmp_path),
                        "--cells", names["stereopatch"], names["appearance"], "--split", "all", "--episodes", "2", "--json", str(out)],
                       capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    d = json.loads(out.read_text())
    assert json.loads(r.stdout) == d and d["split"] == "all"
    sp, app = d["cells"][names["stereopatch"]], d["cells"][names["appearance"]]
    for c in (sp, app):
        assert len(c["episodes"]) == 2 and c["replayed_as_recorded"] == 2
        assert c["swap"]["pairs"] == 2 and c["swap"]["k"] == 10
        for e in c["episodes"]:
            assert e["rho"] > 0 and e["covered_cells"] >= 1 and e["n_eff"] >= 0
            assert 0 <= e["wrist_saliency_fraction"] <= 1
    # an RGB-only policy does not read depth: swapping it in changes nothing, swapping RGB does
    assert app["swap"]["d_depth_median"] == 0.0 and app["swap"]["d_rgb_median"] > 0
    assert "bias_tables" not in app and "attention_self_mass" not in app["episodes"][0]
    for e in sp["episodes"]:
        assert 0 <= e["attention_self_mass"] <= e["attention_neighbourhood_mass"] <= 1
        assert e["attention_mean_distance"] >= 0
    # the bias figures are the trained model's own tables (read here through the policy loader)
    from stereopatch.checkpoint.store import load_policy

    pol = load_policy(C.train_dir(tmp_path, next(c for c in cells if c["variant"] == "stereopatch")))
    blocks = pol.perception.fusion.blocks
    assert [b["block"] for b in sp["bias_tables"]] == list(range(len(blocks)))
    for rec, blk in zip(sp["bias_tables"], blocks):
        assert rec["b_row_range"] > 0 and rec["b_col_range"] > 0  # three steps at lr 0.01 moved them from zero
        assert rec["b_row_range"] == pytest.approx(float(blk.b_row.detach().max() - blk.b_row.detach().min()), rel=1e-5)
        assert rec["b_col_range"] == pytest.approx(float(blk.b_col.detach().max() - blk.b_col.detach().min()), rel=1e-5)
        assert rec["b_row_at_0"] == pytest.approx(float(blk.b_row.detach()[blk.b_row.numel() // 2]), rel=1e-5, abs=1e-9)


def _load_plot_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("rq2_diagnostics_plot", ROOT / "studies" / "rq2_diagnostics_plot.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_diagnostics_plot_draws_the_files_and_refuses_others(tmp_path):
    mod = _load_plot_module()
    ep = {"index": 1, "success": True, "wrist_saliency_fraction": 0.4, "attention_self_mass": 0.006,
          "attention_neighbourhood_mass": 0.05, "attention_patch": [0, 0]}
    cells = {"stereopatch-act-9x10-s0": {"episodes": [ep], "swap": {"d_depth_median": 0.3, "d_rgb_median": 0.03}},
             "appearance-act-9x10-s0": {"episodes": [{"index": 1, "wrist_saliency_fraction": 0.7}],
                                        "swap": {"d_depth_median": 0.0, "d_rgb_median": 0.02}}}
    files = []
    for sp in ("seen", "heldout"):
        f = tmp_path / f"{sp}.json"
        f.write_text(json.dumps({"split": sp, "frame": 0, "cells": cells}))
        files.append(str(f))
    out = tmp_path / "d.png"
    assert mod.main([*files, "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    # a corner cell has 4 cells in its 3x3 neighbourhood; an inner one 9 (10 x 20 grid: 200 cells)
    assert mod.uniform_masses((10, 20), (0, 0)) == pytest.approx((1 / 200, 4 / 200))
    assert mod.uniform_masses((10, 20), (5, 5)) == pytest.approx((1 / 200, 9 / 200))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"cells": []}))
    with pytest.raises(SystemExit, match="not an rq2_diagnostics.py output"):
        mod.main([str(bad), "--out", str(out)])
    bad.write_text("{")
    with pytest.raises(SystemExit, match="not a readable JSON file"):
        mod.main([str(bad), "--out", str(out)])
    with pytest.raises(SystemExit, match="no file is for frame 15"):
        mod.main([*files, "--out", str(out), "--frame", "15"])
