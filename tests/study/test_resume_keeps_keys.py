"""A resumed study keeps what its ``study.json`` holds beyond the spec: the keys the runner does not
write and the cells evaluated elsewhere and copied in (RQ2's LeRobot ACT cell is one), which the
report then still reads.

The study folder is built by the runner itself from a one-cell spec (RQ2 narrowed to StereoPatch at
its first coverage) whose finished cell is copied from the bundled RQ2 results, so the resume has
nothing to run (no Ray); the bundled folder is only read."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

from stereopatch.study.cells import read_json, write_json
from stereopatch.study.report import build_report
from stereopatch.study.runner import merged_manifest, run_study
from stereopatch.study.spec import load_spec
from stereopatch.study.status import study_status

REPO = Path(__file__).resolve().parents[2]
RQ2 = REPO / "sample_data" / "studies" / "rq2"
LEROBOT_KEY = "3c916c9469ea"  # RQ2's lerobot_act cell (docs/interop.md)

SPEC = """
[study]
name = "rq2_one"
task = "pick_place"
preset = "compact"
variants = ["stereopatch"]
heads = ["act"]
seeds = [0]
[[coverage]]
anchors = 9
demos_per_anchor = 2
[collect]
seed = 0
noise = 1.0
[train]
steps = 4000
batch_size = 32
val_fraction = 0.0
ckpt_every = 500
threads = 1
[eval]
seen = 40
heldout = 40
seed = 100000
[resources]
train_cpus = 1
eval_cpus = 1
[retries]
max = 2
"""


def _one_cell_study(tmp_path):
    spec = tmp_path / "one.toml"
    spec.write_text(SPEC)
    (cell,) = [c.to_dict() for c in load_spec(spec).cells]
    assert cell["key"] in read_json(RQ2 / "study.json")["cells"], "the bundled RQ2 study no longer has this cell"
    out = tmp_path / "out"
    shutil.copytree(RQ2 / "cells" / cell["key"], out / "cells" / cell["key"])
    s = run_study(load_spec(spec), out, resume=True, progress=False)  # writes study.json; the cell is done
    assert s["skipped"] == 1 and s["ray"] is None
    return spec, out, cell


def test_resume_keeps_foreign_keys_and_cells_and_the_report_reads_them(tmp_path):
    spec, out, own = _one_cell_study(tmp_path)
    # what a separate evaluation does (docs/interop.md): its cell folder copied in, its key appended;
    # and a key of study.json that the runner does not write
    shutil.copytree(RQ2 / "cells" / LEROBOT_KEY, out / "cells" / LEROBOT_KEY)
    m = read_json(out / "study.json")
    assert m["cells"] == [own["key"]]
    m["cells"].append(LEROBOT_KEY)
    m["lerobot_act"] = {"policy": "ws://127.0.0.1:8765", "note": "evaluated by a served LeRobot ACT"}
    write_json(out / "study.json", m)

    r = subprocess.run([sys.executable, "-m", "stereopatch.cli", "study", "run", str(spec), "--out", str(out),
                        "--resume", "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["cells"] == 1 and summary["skipped"] == 1 and summary["ray"] is None  # the spec's one cell

    after = read_json(out / "study.json")
    assert after["cells"] == [own["key"], LEROBOT_KEY]
    assert after["lerobot_act"] == m["lerobot_act"]
    assert after["name"] == "rq2_one" and after["spec"]["study"]["variants"] == ["stereopatch"]
    assert read_json(out / "cells" / LEROBOT_KEY / "cell.json") == read_json(RQ2 / "cells" / LEROBOT_KEY / "cell.json")

    rep = build_report(out)
    names = [c["name"] for c in rep["cells"]]
    assert names == ["stereopatch-act-9x2-s0", "lerobot_act-act-9x5-s0"] and not rep["damaged"]
    lerobot = rep["cells"][1]
    assert lerobot["splits"]["heldout"]["episodes"] == 40  # its 80 episodes read, not just listed
    assert study_status(out)["counts"] == {"done": 2}

    # a second resume changes nothing (no key twice)
    run_study(load_spec(spec), out, resume=True, progress=False)
    assert read_json(out / "study.json") == after


def test_merged_manifest_takes_the_specs_own_keys_and_keeps_the_rest():
    old = {"name": "old", "retries": 0, "spec": {"study": {}}, "cells": ["bbb", "aaa", "ccc", "ccc"], "extra": [1]}
    ours = {"name": "new", "retries": 2, "spec": {"study": {"task": "t"}}, "cells": ["aaa", "ddd"]}
    assert merged_manifest(old, ours) == {"name": "new", "retries": 2, "spec": {"study": {"task": "t"}},
                                          "cells": ["aaa", "ddd", "bbb", "ccc"], "extra": [1]}
    assert merged_manifest({}, ours) == ours
    assert merged_manifest({"cells": "not a list"}, ours)["cells"] == ["aaa", "ddd"]
