"""``study positions`` replays a pick_place cell's evaluation episodes exactly (same outcomes) and
measures where the gripper first closes against the object and the nearest anchor."""

import numpy as np
import pytest

from stereopatch.study import cells as C
from stereopatch.study.positions import replay_positions
from stereopatch.study.runner import prepare
from stereopatch.study.spec import parse_spec
from stereopatch.study.status import StudyFolderError

pytestmark = pytest.mark.slow


def test_replay_matches_the_evaluation_and_measures_the_close(tmp_path):
    import torch

    torch.set_num_threads(1)
    raw = {"study": {"name": "pp", "task": "pick_place", "variants": ["patch_mlp"]},
           "coverage": [{"anchors": [4], "demos_per_anchor": 1}],
           "train": {"steps": 3, "batch_size": 4, "val_fraction": 0.0, "threads": 1},
           "eval": {"seen": 1, "heldout": 1, "seed": 70000}}
    cell = prepare(parse_spec(raw), tmp_path, resume=False)[0]
    for stage in (C.collect_stage, C.train_stage, C.eval_stage):
        stage(cell, tmp_path)
    res = replay_positions(tmp_path, cell["name"], split=None)
    assert res["summary"]["episodes"] == 2 and res["summary"]["replayed_as_recorded"] == 2
    anchors = np.array([[x, y] for y in (-0.06, 0.0, 0.06) for x in (-0.16, -0.08, 0.0)])
    for r in res["episodes"]:
        obj = np.array(r["object_xy"])
        d = np.linalg.norm(anchors - obj, axis=1)
        assert r["object_to_anchor_m"] == pytest.approx(d.min(), abs=1e-4)
        assert r["nearest_anchor"] == pytest.approx(anchors[d.argmin()].tolist(), abs=1e-4)
        if r["close_xy"] is not None:
            xy = np.array(r["close_xy"])
            assert r["err_object_m"] == pytest.approx(np.linalg.norm(xy - obj), abs=2e-4)
            assert r["snapped"] == (r["err_anchor_m"] < r["err_object_m"])
    assert res["episodes"][0]["split"] == "seen" and res["episodes"][0]["object_to_anchor_m"] < 1e-6
    with pytest.raises(StudyFolderError, match="no cell 'nope'"):
        replay_positions(tmp_path, "nope")
