"""Study reports against hand-computed numbers: Wilson intervals, cumulative milestones, splits,
failure classes, pooled seeds, markdown and plots."""

import json

import pytest

from stereopatch.study.cells import write_json
from stereopatch.study.report import aggregate, build_report, cumulative_milestones, markdown_report, wilson

ORDER = ["reach", "grasp", "lift", "place"]


def ep(i, split, success, ms, failure=None, kind=None):
    return {"type": "episode", "index": i, "seed": 100 + i, "split": split, "success": success,
            "milestones": {m: (m in ms) for m in ORDER}, "failure": failure, "steps": 10, "kind": kind}


def test_wilson_against_hand_computed_values():
    # p = 32/40 = 0.8, z = 1.96: centre = (0.8 + z^2/80) / (1 + z^2/40) = 0.77371,
    # half width = z sqrt(0.8*0.2/40 + z^2/6400) / (1 + z^2/40) = 0.12129
    lo, hi = wilson(32, 40)
    assert lo == pytest.approx(0.65242, abs=2e-4) and hi == pytest.approx(0.89500, abs=2e-4)
    # k = 0: lower bound 0, upper z^2/n / (1 + z^2/n) = 3.8415/40 / 1.09604 = 0.08762
    assert wilson(0, 40) == pytest.approx((0.0, 0.08762), abs=2e-4)
    assert wilson(40, 40)[1] == pytest.approx(1.0) and wilson(40, 40)[0] == pytest.approx(0.91238, abs=2e-4)


def test_milestones_are_cumulative_along_the_chain():
    eps = [ep(0, "seen", True, ORDER), ep(1, "seen", False, ["reach", "grasp", "lift"], "timeout"),
           ep(2, "seen", False, ["grasp", "lift"], "dropped"),  # grasped without a recorded reach
           ep(3, "seen", False, ["reach", "lift"], "empty"),  # lift without grasp: counts for reach only
           ep(4, "seen", False, [], None)]
    assert cumulative_milestones(eps, ORDER) == {"reach": 3, "grasp": 2, "lift": 2, "place": 1}
    # not cumulative, the raw counts would have been reach 3, grasp 3, lift 4, place 1
    a = aggregate(eps, ORDER)
    assert a["successes"] == 1 and a["episodes"] == 5
    assert a["failures"] == {"dropped": 1, "empty": 1, "timeout": 2}  # no class -> timeout
    vals = list(a["milestones"].values())
    assert vals == sorted(vals, reverse=True)


def _study(tmp_path, cells):
    """A study folder with finished cells: cells = [(variant, seed, [episodes])]."""
    keys = []
    for i, (variant, seed, eps) in enumerate(cells):
        key = f"k{i}"
        cov = {"anchors": list(range(9)), "n_anchors": 9, "demos_per_anchor": 2, "demos": 18, "label": "9x2"}
        cell = {"key": key, "name": f"{variant}-act-9x2-s{seed}", "task": "pick_place", "variant": variant,
                "head": "act", "seed": seed, "coverage": cov, "eval": {"seed": 100000, "seen": 2, "heldout": 2},
                "train": {"steps": 1}}
        write_json(tmp_path / "cells" / key / "cell.json", cell)
        header = {"type": "campaign", "campaign": {}}
        (tmp_path / "cells" / key / "eval.results.jsonl").write_text(
            "\n".join(json.dumps(x) for x in [header, *eps]) + "\n{\"type\": \"episode\", \"ind")  # torn last line
        write_json(tmp_path / "cells" / key / "eval.json", {"episodes": len(eps)})
        keys.append(key)
    write_json(tmp_path / "study.json", {"name": "demo", "cells": keys + ["pending1"]})
    write_json(tmp_path / "cells" / "pending1" / "cell.json", {**cell, "key": "pending1", "variant": "geometry",
                                                                "name": "geometry-act-9x2-s0"})
    return tmp_path


def test_report_splits_pooling_and_markdown(tmp_path):
    sp0 = [ep(0, "seen", True, ORDER), ep(1, "heldout", True, ORDER, kind="between"),
           ep(2, "seen", True, ORDER), ep(3, "heldout", False, ["reach"], "empty", kind="beyond")]
    sp1 = [ep(0, "seen", True, ORDER), ep(1, "heldout", False, [], "empty", kind="between"),
           ep(2, "seen", False, ["reach", "grasp", "lift"], "timeout"), ep(3, "heldout", True, ORDER, kind="beyond")]
    pm0 = [ep(0, "seen", False, ["reach", "grasp"], "timeout"), ep(1, "held_out", False, [], "empty", kind="beyond"),
           ep(2, "seen", True, ORDER), ep(3, "heldout", False, ["reach"], "empty", kind="between")]
    rep = build_report(_study(tmp_path, [("stereopatch", 0, sp0), ("stereopatch", 1, sp1), ("patch_mlp", 0, pm0)]))
    assert [c["variant"] for c in rep["cells"]] == ["stereopatch", "stereopatch", "patch_mlp"]
    c0 = rep["cells"][0]
    assert c0["splits"]["seen"]["successes"] == 2 and c0["splits"]["seen"]["episodes"] == 2
    assert c0["splits"]["heldout"] == {**c0["splits"]["heldout"], "successes": 1, "episodes": 2}
    assert c0["splits"]["heldout"]["kinds"] == {"between": {"successes": 1, "episodes": 1},
                                                "beyond": {"successes": 0, "episodes": 1}}
    assert c0["milestones"] == {"reach": 4, "grasp": 3, "lift": 3, "place": 3}
    assert c0["failures"] == {"empty": 1}
    pm = rep["cells"][2]
    assert pm["splits"]["heldout"]["episodes"] == 2  # the older name held_out maps to heldout
    groups = {g["variant"]: g for g in rep["groups"]}
    sp = groups["stereopatch"]
    assert sp["seeds"] == 2
    assert (sp["splits"]["seen"]["successes"], sp["splits"]["seen"]["episodes"]) == (3, 4)
    assert (sp["splits"]["heldout"]["successes"], sp["splits"]["heldout"]["episodes"]) == (2, 4)
    assert sp["splits"]["all"]["ci95"] == pytest.approx(list(wilson(5, 8)))
    assert rep["unfinished"] == [{"name": "geometry-act-9x2-s0", "key": "pending1", "status": "pending"}]
    md = markdown_report(rep)
    # seeds pooled with their spread (seed_interval): seen rates 2/2 and 1/2 spread more than binomial
    # noise allows: s^2 = 0.125 against p(1-p)/n = 0.75*0.25/2 = 0.09375, design effect 4/3, so the
    # interval is Wilson(3 / (4/3), 4 / (4/3)) = Wilson(2.25, 3) = [26-96]; held-out 1/2 and 1/2 do not
    # spread (D = 1); all: 3/4 and 2/4, s^2 = 0.03125 < 0.625*0.375/4, D = 1
    seen = sp["splits"]["seen"]
    assert seen["seed_rates"] == [1.0, 0.5] and seen["seed_spread"] == [0.5, 1.0]
    assert seen["design_effect"] == pytest.approx(4 / 3)
    assert seen["ci95_seeds"] == pytest.approx(list(wilson(2.25, 3)))
    assert sp["splits"]["heldout"]["design_effect"] == 1.0
    assert sp["splits"]["all"]["ci95_seeds"] == pytest.approx(sp["splits"]["all"]["ci95"])
    assert groups["patch_mlp"]["splits"]["all"]["design_effect"] == 1.0  # one seed: plain Wilson
    assert ("| stereopatch | 2 | 3/4 (75.0%) [26-96] seeds 50-100% | 2/4 (50.0%) [15-85] seeds 50-50% "
            "| 5/8 (62.5%) [31-86] seeds 50-75% |") in md
    assert "| patch_mlp | heldout (between 0/1, beyond 0/1) | 1/2 | 0/2 | 0/2 | 0/2 | empty 2 |" in md
    assert "Unfinished cells: geometry-act-9x2-s0 (pending)" in md


def test_plots_png_and_svg(tmp_path):
    pytest.importorskip("matplotlib")
    from stereopatch.study.plots import save_plots

    eps = [ep(0, "seen", True, ORDER), ep(1, "heldout", False, [], "empty")]
    rep = build_report(_study(tmp_path / "s", [("stereopatch", 0, eps), ("patch_mlp", 0, eps)]))
    png = save_plots(rep, tmp_path / "p.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    svg = save_plots(rep, tmp_path / "p.svg").read_text()
    assert svg.lstrip().startswith("<?xml") and "<svg" in svg
    with pytest.raises(ValueError, match="must end in .png or .svg"):
        save_plots(rep, tmp_path / "p.pdf")
