"""/api/studies on a real (tiny) study folder: its report and plot, a cell's episodes with outcome
and failure class, opening one (the cell's policy + the episode recorded again, same outcome),
errors as 4xx. The study's stages run in-process (no Ray): collect 2 stack_extract demonstrations,
train 4 steps, evaluate 2 episodes. Then copies of the bundled RQ2 study with damaged cells (a
cell.json without eval, a garbage results line, a train_key or a policy link leading outside the
folder): the damaged cells are listed with their reason, the others served, nothing registered."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from stereopatch.study import cells as C
from study_toys import make_study
from workbench.api import ApiConfig, create_app
from workbench.session import Session
from workbench.studies import StudyLibrary



@pytest.fixture(scope="module")
def study_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("study") / "tiny"
    return root, make_study(root)


@pytest.fixture
def client(study_dir, tmp_path):
    root, _ = study_dir
    session = Session([], [], data_roots=[tmp_path])
    lib = StudyLibrary([root])
    with TestClient(create_app(session, ApiConfig(version="test", viewer_url="http://127.0.0.1:9/", extras={"studies": lib}))) as c:
        c.session = session
        yield c


def test_study_list_report_and_plot(client, study_dir):
    root, cells = study_dir
    r = client.get("/api/studies")
    assert r.status_code == 200
    assert r.json()["studies"] == [{"name": "tiny", "task": "stack_extract", "cells": 2, "finished": 1,
                                    "folder": str(root.resolve()), "damaged": []}]
    rep = client.get("/api/studies/tiny").json()
    assert [c["key"] for c in rep["cells"]] == [cells[0]["key"]]
    assert rep["cells"][0]["splits"]["all"]["episodes"] == 2
    assert rep["unfinished"][0]["name"] == "appearance-act-2-s0"
    png = client.get("/api/studies/tiny/plot.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.content[:8] == b"\x89PNG\r\n\x1a\n"


def test_cell_episodes_and_opening_one(client, study_dir):
    root, cells = study_dir
    key = cells[0]["key"]
    d = client.get(f"/api/studies/tiny/cells/{key}/episodes").json()
    assert d["policy_available"] is True and d["variant"] == "stereopatch"
    assert [e["index"] for e in d["episodes"]] == [0, 1]
    assert [e["seed"] for e in d["episodes"]] == [90000, 90001]
    for e in d["episodes"]:
        assert (e["failure"] is None) == e["success"]
    shutil.rmtree(C.cell_dir(root, cells[0]) / "episodes", ignore_errors=True)
    r = client.post(f"/api/studies/tiny/cells/{key}/episodes/1/open")
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["rerun"] is True and out["outcome_matches"] is True
    assert out["policy"] in client.session.policy_names()
    assert out["episode"] in client.session.episode_ids()
    assert client.session.episode_entry(out["episode"]).to_dict()["outcome"]["seed"] == 90001
    from urllib.parse import parse_qs, urlsplit  # a deep link to the opened view (docs/app.md, "Links and keys")

    u = urlsplit(out["link"])
    assert (u.scheme, u.netloc, u.path) == ("http", "127.0.0.1:9", "/")
    assert parse_qs(u.query) == {"policy": [out["policy"]], "episode": [out["episode"]], "frame": ["0"]}
    again = client.get(f"/api/studies/tiny/cells/{key}/episodes").json()["episodes"][1]
    assert again["recorded"] is True
    r2 = client.post(f"/api/studies/tiny/cells/{key}/episodes/1/open").json()
    assert r2["rerun"] is False and r2["policy"] == out["policy"] and r2["episode"] == out["episode"]


def test_a_recording_with_an_unplaced_camera_is_recorded_again(study_dir, tmp_path):
    """A recorded evaluation episode whose camera pose is all zeros (recorded before evaluations
    read the cameras after the reset) is recorded again on Open, with the pose the simulator gives
    after that episode's reset."""
    import numpy as np

    from stereopatch.data.episode import open_episode
    from stereopatch.envs import make_env

    src, cells = study_dir
    root = tmp_path / "tiny"
    shutil.copytree(src, root)
    cell, key = cells[0], cells[0]["key"]
    rec = C.cell_dir(root, cell) / "episodes" / "eval_090000"
    session = Session([], [], data_roots=[tmp_path / "data"])
    with TestClient(create_app(session, ApiConfig(version="test", extras={"studies": StudyLibrary([root])}))) as c:
        if not rec.is_dir():  # recorded by an earlier Open of the shared folder, or now
            assert c.post(f"/api/studies/tiny/cells/{key}/episodes/0/open").status_code == 200
        m = json.loads((rec / "manifest.json").read_text())
        for cam in m["cameras"].values():
            cam["T_world_from_cam"] = [[0.0] * 4, [0.0] * 4, [0.0] * 4, [0.0, 0.0, 0.0, 1.0]]
        (rec / "manifest.json").write_text(json.dumps(m))
        r = c.post(f"/api/studies/tiny/cells/{key}/episodes/0/open")
        assert r.status_code == 200, r.text
        assert r.json()["rerun"] is True and r.json()["outcome_matches"] is True
        assert c.post(f"/api/studies/tiny/cells/{key}/episodes/0/open").json()["rerun"] is False
    env = make_env("stack_extract", preset=cell["preset"])
    try:
        env.reset(seed=90000, options={})
        want = env.camera("left").T_world_from_cam
    finally:
        env.close()
    np.testing.assert_allclose(open_episode(rec).camera.T_world_from_cam, want, atol=1e-9)


def test_errors_are_4xx(client, study_dir):
    root, cells = study_dir
    key = cells[0]["key"]
    assert client.get("/api/studies/nope").status_code == 404
    assert "no study 'nope'" in client.get("/api/studies/nope").json()["detail"]
    assert client.get("/api/studies/tiny/cells/NOT-A-KEY/episodes").status_code == 422
    assert client.get("/api/studies/tiny/cells/abcdef123456/episodes").status_code == 404
    r = client.post(f"/api/studies/tiny/cells/{key}/episodes/7/open")
    assert r.status_code == 404 and "no evaluation episode 7" in r.json()["detail"]
    assert client.post(f"/api/studies/tiny/cells/{key}/episodes/-1/open").status_code == 422
    unfinished = cells[1]["key"]
    r = client.post(f"/api/studies/tiny/cells/{unfinished}/episodes/0/open")
    assert r.status_code == 404


def test_library_refuses_a_folder_without_a_study(tmp_path):
    from workbench.errors import InvalidData

    with pytest.raises(InvalidData, match="holds no study"):
        StudyLibrary([tmp_path])


# ------------------------------------------------------------------------------------------------
# a copy of the bundled RQ2 study with damaged cells: the rest is served, nothing leaves the folder

REPO = Path(__file__).resolve().parents[2]
BUNDLED = REPO / "sample_data" / "studies" / "rq2"


def _copy_rq2(tmp_path) -> tuple[Path, list[str]]:
    root = tmp_path / "rq2"
    shutil.copytree(BUNDLED, root)  # never touch the bundled data itself
    return root, json.loads((root / "study.json").read_text())["cells"]


def _edit_cell(root: Path, key: str, fn) -> dict:
    p = root / "cells" / key / "cell.json"
    cell = json.loads(p.read_text())
    fn(cell)
    p.write_text(json.dumps(cell))
    return cell


@pytest.fixture
def damaged(tmp_path):
    root, keys = _copy_rq2(tmp_path)
    no_eval = _edit_cell(root, keys[0], lambda c: c.pop("eval"))
    res = root / "cells" / keys[1] / "eval.results.jsonl"
    lines = res.read_text().splitlines(keepends=True)
    res.write_text("".join(lines[:5] + ["garbage {not json\n"] + lines[5:]))
    session = Session([], [], data_roots=[tmp_path / "data"])
    lib = StudyLibrary([root])
    with TestClient(create_app(session, ApiConfig(version="test", extras={"studies": lib}))) as c:
        c.session, c.root, c.keys, c.no_eval = session, root, keys, no_eval
        yield c


def test_damaged_cells_are_listed_with_their_reason_and_the_rest_is_served(damaged):
    c, keys = damaged, damaged.keys
    r = c.get("/api/studies")
    assert r.status_code == 200, r.text
    (s,) = r.json()["studies"]
    assert s["name"] == "rq2_pick_place" and s["task"] == "pick_place"
    assert s["cells"] == len(keys) == 16 and s["finished"] == 14
    by_key = {d["key"]: d for d in s["damaged"]}
    assert sorted(by_key) == sorted(keys[:2])
    assert by_key[keys[0]] == {"key": keys[0], "name": damaged.no_eval["name"],
                               "reason": "cell.json: missing 'eval' (a table)"}
    assert by_key[keys[1]]["reason"] == "eval.results.jsonl line 6 is not JSON: 'garbage {not json'"
    rep = c.get("/api/studies/rq2_pick_place")
    assert rep.status_code == 200
    rep = rep.json()
    assert len(rep["cells"]) == 14 and not rep["unfinished"]
    assert {d["key"] for d in rep["damaged"]} == set(keys[:2])
    assert keys[0] not in {x["key"] for x in rep["cells"]} and keys[1] not in {x["key"] for x in rep["cells"]}
    for x in rep["cells"]:  # the served cells are whole: 40 seen + 40 held-out episodes each
        assert x["splits"]["seen"]["episodes"] == 40 and x["splits"]["heldout"]["episodes"] == 40
    png = c.get("/api/studies/rq2_pick_place/plot.png")
    assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
    for k in keys[2:]:  # every other cell's routes answer
        ep = c.get(f"/api/studies/rq2_pick_place/cells/{k}/episodes")
        assert ep.status_code == 200, ep.text
        assert len(ep.json()["episodes"]) == 80 and ep.json()["policy_available"] is False
    for k, why in ((keys[0], "missing 'eval'"), (keys[1], "line 6 is not JSON")):
        for r in (c.get(f"/api/studies/rq2_pick_place/cells/{k}/episodes"),
                  c.post(f"/api/studies/rq2_pick_place/cells/{k}/episodes/0/open")):
            assert r.status_code == 422, r.text
            assert r.json()["detail"].startswith(f"cell {k} of study 'rq2_pick_place' is damaged: ")
            assert why in r.json()["detail"]
    assert c.session.policy_names() == [] and c.session.episode_ids() == []


@pytest.mark.parametrize("line, why", [
    ('{"type": "episode", "index": "x", "seed": 1, "success": true}\n', "line 2: episode index 'x' is not an integer"),
    ('[1, 2]\n', "line 2: expected a JSON object, got list"),
    ('{"type": "episode", "index": 0, "seed": 5, "success": "yes"}\n', "success 'yes' is not true or false"),
])
def test_a_results_line_that_is_no_episode_record_damages_only_its_cell(tmp_path, line, why):
    root, keys = _copy_rq2(tmp_path)
    res = root / "cells" / keys[3] / "eval.results.jsonl"
    lines = res.read_text().splitlines(keepends=True)
    res.write_text("".join(lines[:1] + [line] + lines[1:]))
    lib = StudyLibrary([root])
    (s,) = [lib.summary(n) for n in lib.names()]
    assert [d["key"] for d in s["damaged"]] == [keys[3]] and why in s["damaged"][0]["reason"]
    assert s["finished"] == len(keys) - 1


def test_a_torn_last_line_is_not_damage(tmp_path):
    root, keys = _copy_rq2(tmp_path)
    res = root / "cells" / keys[4] / "eval.results.jsonl"
    res.write_text(res.read_text() + '{"type": "episode", "ind')  # a crash mid-write
    lib = StudyLibrary([root])
    assert lib.summary(lib.names()[0])["damaged"] == []
    assert len(lib.episodes(lib.names()[0], keys[4])["episodes"]) == 80


def test_a_train_key_leading_outside_the_study_is_refused_and_nothing_registered(tmp_path):
    root, keys = _copy_rq2(tmp_path)
    outside = tmp_path / "outside" / "pol"
    shutil.copytree(REPO / "sample_data" / "policies" / "patch_mlp_act", outside)  # a loadable policy
    # from root/train/, "../../outside/pol" is tmp_path/outside/pol; the other one climbs further
    _edit_cell(root, keys[0], lambda c: c.update(train_key="../../outside/pol"))
    _edit_cell(root, keys[1], lambda c: c.update(train_key="../../../../outside/pol"))
    session = Session([], [], data_roots=[tmp_path / "data"])
    lib = StudyLibrary([root])
    with TestClient(create_app(session, ApiConfig(version="test", extras={"studies": lib}))) as c:
        (s,) = c.get("/api/studies").json()["studies"]
        reasons = {d["key"]: d["reason"] for d in s["damaged"]}
        assert set(reasons) == set(keys[:2])
        assert "train_key '../../outside/pol' is not a cell key" in reasons[keys[0]]
        for k in keys[:2]:
            r = c.post(f"/api/studies/rq2_pick_place/cells/{k}/episodes/0/open")
            assert 400 <= r.status_code < 500 and "is damaged: cell.json: train_key" in r.json()["detail"], r.text
        assert session.policy_names() == [] and session.episode_ids() == []


def test_a_policy_folder_linked_outside_the_study_is_refused(tmp_path):
    root, keys = _copy_rq2(tmp_path)
    outside = tmp_path / "outside" / "pol"
    shutil.copytree(REPO / "sample_data" / "policies" / "patch_mlp_act", outside)
    cell = json.loads((root / "cells" / keys[2] / "cell.json").read_text())
    (root / "train").mkdir()
    (root / "train" / cell["train_key"]).symlink_to(outside, target_is_directory=True)
    session = Session([], [], data_roots=[tmp_path / "data"])
    lib = StudyLibrary([root])
    with TestClient(create_app(session, ApiConfig(version="test", extras={"studies": lib}))) as c:
        r = c.post(f"/api/studies/rq2_pick_place/cells/{keys[2]}/episodes/0/open")
        assert r.status_code == 403, r.text
        assert f"resolves to {outside}, outside {root}" in r.json()["detail"]
        assert c.get(f"/api/studies/rq2_pick_place/cells/{keys[2]}/episodes").status_code == 403
        assert session.policy_names() == [] and session.episode_ids() == []


def test_a_study_folder_damaged_after_it_was_added_is_listed_with_the_error(tmp_path):
    root, _ = _copy_rq2(tmp_path)
    lib = StudyLibrary([root])
    (root / "study.json").write_text("{broken")
    session = Session([], [], data_roots=[tmp_path / "data"])
    with TestClient(create_app(session, ApiConfig(version="test", extras={"studies": lib}))) as c:
        r = c.get("/api/studies")
        assert r.status_code == 200
        (s,) = r.json()["studies"]
        assert s["name"] == "rq2_pick_place" and "holds no study" in s["error"]
        r = c.get("/api/studies/rq2_pick_place")
        assert r.status_code == 422 and "holds no study" in r.json()["detail"]


def test_opening_an_episode_of_the_bundled_study_is_refused_with_the_retraining_command(tmp_path):
    """The bundled RQ2 study ships no policies (``train/`` is not committed): Open answers 409
    with the reason and the command that trains them again, registers nothing, and the listing
    says the cell cannot be opened; a cell whose policy folder is there can be opened again."""
    root, keys = _copy_rq2(tmp_path)
    session = Session([], [], data_roots=[tmp_path / "data"])
    lib = StudyLibrary([root])
    with TestClient(create_app(session, ApiConfig(version="test", extras={"studies": lib}))) as c:
        for k in keys:
            cell = json.loads((root / "cells" / k / "cell.json").read_text())
            assert c.get(f"/api/studies/rq2_pick_place/cells/{k}/episodes").json()["policy_available"] is False
            r = c.post(f"/api/studies/rq2_pick_place/cells/{k}/episodes/0/open")
            assert r.status_code == 409, r.text
            if str(cell.get("policy", "")).startswith("ws://"):  # a served cell (LeRobot's ACT): serve it again
                want = (f"the policy of cell {cell['name']} was served by a policy server ({cell['policy']}), not "
                        "trained by the study: start that server again (for a LeRobot checkpoint: `workbench policy "
                        "serve-lerobot --checkpoint DIR`) and open its episodes with `workbench serve --policy "
                        f"{cell['policy']}` (docs/policies.md)")
            else:
                want = (f"the policy of cell {cell['name']} is not bundled with study 'rq2_pick_place' "
                        f"(no train/{cell['train_key']}/config.json): re-train it with "
                        f"`stereopatch study run SPEC.toml --out {root.resolve()} --resume --stop-after train` "
                        "(SPEC.toml: the study's spec; the finished evaluations are kept)")
            assert r.json()["detail"] == want
            assert lib.open_refusal("rq2_pick_place", k) == want
        assert session.policy_names() == [] and session.episode_ids() == []
        # the same cell with its policy folder in place: the refusal is gone
        cell = json.loads((root / "cells" / keys[2] / "cell.json").read_text())
        shutil.copytree(REPO / "sample_data" / "policies" / "patch_mlp_act", root / "train" / cell["train_key"])
        assert lib.open_refusal("rq2_pick_place", keys[2]) is None
        assert c.get(f"/api/studies/rq2_pick_place/cells/{keys[2]}/episodes").json()["policy_available"] is True


def test_the_bundled_study_was_not_modified():
    for key in json.loads((BUNDLED / "study.json").read_text())["cells"]:
        cell = json.loads((BUNDLED / "cells" / key / "cell.json").read_text())
        assert "eval" in cell and cell["train_key"].isalnum()


@pytest.mark.slow
def test_the_studies_panel_lists_damaged_cells_with_their_reason(app_data, tmp_path):
    """``workbench serve --study DIR`` on a copy with a damaged cell: the server starts, the API
    lists the cell with its reason, and the viewer's Studies panel shows it beside the table; the
    shown cell has no policy in the folder, so Open is disabled with the reason."""
    import asyncio

    import httpx
    from servers import Served

    from workbench.viewer.studies import OPEN_LABEL
    from workbench.viewer.wsclient import HeadlessViewer

    root, keys = _copy_rq2(tmp_path)
    cell = _edit_cell(root, keys[0], lambda c: c.pop("eval"))
    pols = app_data["policies"]
    with Served(["--policy", str(pols / "tiny_sp"), "--episodes", str(app_data["stack"]), "--no-warm",
                 "--study", str(root)]) as s:
        r = httpx.get(s.api + "/api/studies", timeout=60)
        assert r.status_code == 200 and r.json()["studies"][0]["damaged"][0]["key"] == keys[0]

        async def run() -> None:
            async with HeadlessViewer(f"ws://127.0.0.1:{s.info['viewer_port']}") as v:
                await v.wait_markdown(f"{len(keys) - 1} finished, 0 unfinished, 1 damaged", timeout=120)
                assert v.has_markdown("**Damaged cells** (left out)")
                assert v.has_markdown(f"| {cell['name']} | cell.json: missing 'eval' (a table) |")
                # the bundled cells ship no policy: Open is disabled and the reason says how to get it
                await v.wait_markdown("**Open is disabled:** the policy of cell ", timeout=60)
                assert v.value(OPEN_LABEL).get("disabled") is True
                assert v.has_markdown(f"`stereopatch study run SPEC.toml --out {root.resolve()} --resume --stop-after train`")

        asyncio.run(run())


def test_a_training_that_saves_no_policy_is_not_marked_done(study_dir, tmp_path, monkeypatch):
    """A cell whose training ends without a policy fails its attempt instead of writing done.json, so
    --resume trains it again rather than evaluating a policy that is not there. Two ways there: steps
    = -5 slipped past the spec (written by hand or by an older version), which the training's own
    config check now refuses before anything runs, and a training command that exits 0 having saved
    nothing (stood in for here: the stage's bookkeeping is what is under test)."""
    from stereopatch.core.validation import DataError
    import stereopatch.training.cli as train_cli_module

    root, cells = study_dir
    cell = json.loads(json.dumps(cells[1]))
    cell["train"]["steps"] = -5
    shutil.copytree(C.data_dir(root, cell), C.data_dir(tmp_path, cell))
    with pytest.raises(DataError, match=r"--train\.steps: must be >= 1, got -5"):
        C.train_stage(cell, tmp_path)
    assert not (C.train_dir(tmp_path, cell) / "done.json").exists()
    assert not C.stage_done(tmp_path, cell, "train")

    cell["train"]["steps"] = 4
    monkeypatch.setattr(train_cli_module, "train_cli", lambda **kw: 0)
    with pytest.raises(RuntimeError, match="stereopatch train finished without a policy in .* \\(no ") as e:
        C.train_stage(cell, tmp_path)
    missing = str(e.value).rsplit("(no ", 1)[1].rstrip(")").split(", ")
    assert missing == ["config.json", "stats.json", "model.safetensors"]
    assert all(not (C.train_dir(tmp_path, cell) / f).exists() for f in missing)
    assert not (C.train_dir(tmp_path, cell) / "done.json").exists()
    assert not C.stage_done(tmp_path, cell, "train")


def test_study_status_and_report_commands_list_a_damaged_cell(tmp_path, capsys):
    from stereopatch.study.cli import report, status

    root, keys = _copy_rq2(tmp_path)
    cell = _edit_cell(root, keys[0], lambda c: c.update(train_key="../../outside/pol"))
    assert status(str(root)) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0].endswith(f"1 damaged, {len(keys) - 1} done")
    assert f"{cell['name']:<34} damaged      cell.json: train_key '../../outside/pol' is not a cell key" in out
    assert report(str(root), json=str(tmp_path / "r.json"), markdown=str(tmp_path / "r.md")) == 0
    md = (tmp_path / "r.md").read_text()
    assert f"Damaged cells (left out): {cell['name']} (cell.json: train_key '../../outside/pol'" in md
    rep = json.loads((tmp_path / "r.json").read_text())
    assert [d["key"] for d in rep["damaged"]] == [keys[0]] and len(rep["cells"]) == len(keys) - 1


def test_the_default_library_lists_the_bundled_studies_and_a_group_of_one_study_per_task():
    from workbench.studies import default_study_dirs

    root = BUNDLED.parent
    dirs = default_study_dirs()
    assert dirs == sorted(dirs) and all((d / "study.json").is_file() for d in dirs)
    rel = {str(d.relative_to(root)) for d in dirs}
    assert {"rq2", "rq2_seeds", "rq2_pretrained", "rq2_pretrained_seeds", "rq1/lift", "rq1/can"} <= rel
    assert "rq1" not in rel  # a group is no study
    lib = StudyLibrary(dirs)
    assert {"rq1_robosuite_lift", "rq1_robosuite_can"} <= set(lib.names())  # named by their manifests, not folders
    rep = lib.report("rq1_robosuite_lift")
    assert rep["task"] == "robosuite/Lift"
    can = lib.report("rq1_robosuite_can")
    assert can["task"] == "robosuite/PickPlaceCan" and can["milestone_order"] == ["reach", "grasp", "lift", "place"]
    for cell in can["cells"]:  # each finished cell's counts are its bundled episodes' (success and milestones)
        lines = (root / "rq1" / "can" / "cells" / cell["key"] / "eval.results.jsonl").read_text().splitlines()
        eps = [r for r in map(json.loads, lines) if r.get("type") != "campaign"]
        got = cell["splits"]["all"]
        assert (got["episodes"], got["successes"]) == (len(eps), sum(bool(r["success"]) for r in eps))
        assert got["milestones"]["place"] == sum(bool(r["milestones"]["place"]) for r in eps)
