"""Result files name paths relative to themselves; readers resolve them against the file.

A folder of results (a policy with its eval.json, a study) moves between machines and checkouts
whole, so what is written must not depend on where it was written: the results header's ``policy``,
a summary's ``policy`` and ``results_file``, a study cell's ``state.json`` and logs. Files written
before (absolute paths) still read.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest

from stereopatch.evaluation.report import campaign_summary
from stereopatch.evaluation.results import EpisodeResult, ResultsWriter, read_results, relative_path, resolve_path, scrub_paths

CAMPAIGN = {"policy_id": "sha256:x", "task": "stack_extract", "seed": 7, "episodes": 1, "env": {}, "schedule": "s",
            "milestone_order": ["reach", "grasp", "lift"], "record": None}


def _ep(i=0):
    return EpisodeResult(i, 7 + i, True, {"reach": True, "grasp": True, "lift": True}, None, 40, wall_s=0.1)


def test_relative_path_and_resolve_path_are_inverse(tmp_path):
    f = tmp_path / "study" / "cells" / "k" / "eval.json"
    target = tmp_path / "study" / "train" / "t"
    assert relative_path(target, f) == "../../train/t"
    assert resolve_path("../../train/t", f) == str(target.resolve())
    assert relative_path(f.parent, f) == "." and resolve_path(".", f) == str(f.parent.resolve())
    assert resolve_path("/old/machine/train/t", f) == "/old/machine/train/t"  # an older file: as it is


def test_the_results_header_names_the_policy_relative_to_itself_and_moves_with_it(tmp_path):
    root = tmp_path / "a"
    pol = root / "policies" / "p"
    res = root / "runs" / "r.results.jsonl"
    with ResultsWriter(res, {**CAMPAIGN, "policy": str(pol), "record": str(root / "rec")}) as w:
        w.append(_ep())
    header = json.loads(res.read_text().splitlines()[0])
    assert header["campaign"]["policy"] == "../policies/p" and header["campaign"]["record"] == "../rec"
    assert str(tmp_path) not in res.read_text()
    back = read_results(res)
    assert back.campaign["policy"] == str(pol.resolve()) and back.campaign["record"] == str((root / "rec").resolve())
    # the whole folder moved: the header now names the moved policy
    shutil.move(str(root), str(tmp_path / "b"))
    moved = read_results(tmp_path / "b" / "runs" / "r.results.jsonl")
    assert moved.campaign["policy"] == str((tmp_path / "b" / "policies" / "p").resolve())
    assert campaign_summary(moved)["policy"] == moved.campaign["policy"]
    # resuming the moved campaign is the same campaign (the policy's id counts, not its path)
    with ResultsWriter(tmp_path / "b" / "runs" / "r.results.jsonl",
                       {**CAMPAIGN, "policy": str(tmp_path / "b" / "policies" / "p")}, resume=True) as w:
        assert sorted(w.done) == [0]


def test_an_old_header_with_an_absolute_policy_still_reads(tmp_path):
    res = tmp_path / "old.results.jsonl"
    head = {"type": "campaign", "format": "stereopatch-eval-results", "version": 1,
            "campaign": {**CAMPAIGN, "policy": "/work/elsewhere/train/abc"}}
    res.write_text(json.dumps(head) + "\n" + _ep().to_line() + "\n")
    assert read_results(res).campaign["policy"] == "/work/elsewhere/train/abc"
    assert read_results(res).episodes == [_ep()]


def test_the_summary_json_names_policy_and_results_relative_to_itself(tmp_path):
    from stereopatch.evaluation.evaluate import eval_cli

    pol = tmp_path / "policies" / "stereopatch_act"
    shutil.copytree(Path(__file__).resolve().parents[2] / "sample_data" / "policies" / "stereopatch_act", pol,
                    ignore=shutil.ignore_patterns("eval.*"))
    out = pol / "eval.json"
    import torch

    n = torch.get_num_threads()
    try:
        assert eval_cli(policy=str(pol), task="stack_extract", episodes=1, seed=100000, json_out=str(out),
                        results=str(tmp_path / "build" / "sp.results.jsonl"), quiet=True) == 0
    finally:
        torch.set_num_threads(n)
    s = json.loads(out.read_text())
    assert s["policy"] == "." and s["results_file"] == "../../build/sp.results.jsonl"
    assert str(tmp_path) not in out.read_text() and str(tmp_path) not in (tmp_path / "build" / "sp.results.jsonl").read_text()
    # the summary read back (an older kind of results file) resolves its policy against itself
    assert read_results(out).campaign["policy"] == str(pol.resolve())


def test_scrub_paths_writes_the_study_relative_and_the_machine_by_placeholder(tmp_path):
    import ray  # an installed package, for its path

    study = tmp_path / "study"
    text = (f'File "{Path(__file__).resolve().parents[2] / "stereopatch" / "evaluation" / "evaluate.py"}", line 3\n'
            f'File "{Path(ray.__file__).resolve()}", line 9\n'
            f"'out': '{study}/train/abc', python {sys.prefix}/bin/python")
    got = scrub_paths(text, {str(study): "../.."})
    assert 'File "<src>/stereopatch/evaluation/evaluate.py"' in got
    assert 'File "<site-packages>/ray/__init__.py"' in got
    assert "'out': '../../train/abc'" in got and "<python>/bin/python" in got
    assert str(tmp_path) not in got and scrub_paths(got, {str(study): "../.."}) == got


def test_a_cell_log_and_state_name_no_machine_folder(tmp_path):
    from stereopatch.study import cells as C
    from stereopatch.study.runner import _save_state, cell_state

    root = tmp_path / "study"
    cell = {"key": "k1", "train_key": "t1", "data_key": "d1"}
    log = C.cell_dir(root, cell) / "log.txt"
    with pytest.raises(RuntimeError):
        with C.logged(log, "train k1", root):
            print(json.dumps({"out": str(C.train_dir(root, cell))}))
            raise RuntimeError(f"no file {root / 'data' / 'd1' / 'x.zarr'}")
    text = log.read_text()
    assert '"out": "../../train/t1"' in text and "RuntimeError: no file ../../data/d1/x.zarr" in text
    assert 'File "<src>/stereopatch/study/cells.py"' in text
    assert str(tmp_path) not in text
    err = {"stage": "train", "error": f"RuntimeError: no file {root}/data/d1/x.zarr", "log": str(log),
           "traceback": f'File "{root}/train/t1/run.py", line 1', "time": 0.0}
    _save_state(root, cell, {"status": "failed", "attempts": {"train": 1}, "errors": [err]})
    stored = json.loads((C.cell_dir(root, cell) / "state.json").read_text())
    assert stored["errors"][0]["log"] == "log.txt"
    assert stored["errors"][0]["error"] == "RuntimeError: no file ../../data/d1/x.zarr"
    assert stored["errors"][0]["traceback"] == 'File "../../train/t1/run.py", line 1'
    # read back by the runner: the log is a path here again
    assert cell_state(root, cell)["errors"][0]["log"] == str(log.resolve())
