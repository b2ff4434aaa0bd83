"""The study cell state machine (stereopatch/study/states.py): the on-disk spellings, the table of
moves (exactly these, every other one refused naming both states), and the states of real study
folders read back as members."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import pytest

from stereopatch.core.jsonsafe import dumps
from stereopatch.study.runner import cell_state
from stereopatch.study.states import FINISHED_STATES, TRANSITIONS, CellState, IllegalTransition, transition
from stereopatch.study.status import load_cells, study_status

ROOT = Path(__file__).resolve().parents[2]

# the moves, spelled as state.json spells the states (the contract the table must equal)
FINISHED = ("collect done", "train done", "done")
LEGAL = {
    "pending": {"collect", "queued", "eval", "failed", *FINISHED},
    "collect": {"collect", "queued", "eval", "failed", *FINISHED},
    "queued": {"train"},
    "train": {"train", "eval", "failed", "train done", "done"},
    "eval": {"eval", "failed", "done"},
    "collect done": set(),
    "train done": set(),
    "done": set(),
    "failed": set(),
    "damaged": set(),
}


def test_the_on_disk_spellings_are_the_contract():
    assert [s.value for s in CellState] == ["pending", "collect", "queued", "train", "eval", "collect done",
                                            "train done", "done", "failed", "damaged"]
    for s in CellState:
        assert CellState.parse(s.value) is s and s == s.value  # a str: compares equal to its spelling
        assert str(s) == f"{s}" == s.value
        assert json.dumps(s) == json.dumps(s.value) == dumps(s)
        assert type(json.loads(dumps({"status": s}))["status"]) is str


def test_the_legal_moves_are_exactly_the_table():
    table = {old.value: {new.value for new in news} for old, news in TRANSITIONS.items()}
    assert table == LEGAL
    assert set(TRANSITIONS) == set(CellState)
    assert {s for s in CellState if s.terminal} == {*FINISHED_STATES, CellState.FAILED, CellState.DAMAGED}
    # nothing ever moves into pending or damaged: a run starts each cell pending, status reads damaged
    assert not any({CellState.PENDING, CellState.DAMAGED} & news for news in TRANSITIONS.values())


@pytest.mark.parametrize("old, new", list(itertools.product(CellState, CellState)),
                         ids=lambda s: s.value.replace(" ", "_"))
def test_every_move_outside_the_table_raises_naming_both(old, new):
    if new.value in LEGAL[old.value]:
        assert transition(old, new) is new
        return
    with pytest.raises(IllegalTransition) as e:
        transition(old, new, "cell a-b-c")
    msg = str(e.value)
    assert msg.startswith(f"cell a-b-c: no move from {old.value!r} to {new.value!r} (allowed from {old.value!r}: ")
    assert msg.endswith(", ".join(sorted(repr(s) for s in LEGAL[old.value])) + ")" if LEGAL[old.value]
                        else "none)")
    assert "\n" not in msg


def test_stage_states():
    assert [CellState.running(s) for s in ("collect", "train", "eval")] == \
        [CellState.COLLECTING, CellState.TRAINING, CellState.EVALUATING]
    assert [CellState.finished(s).value for s in ("collect", "train", "eval")] == list(FINISHED)
    # a stage's state goes to the next stage's (training through the queue) and to its own finish
    assert CellState.QUEUED in TRANSITIONS[CellState.running("collect")]
    assert CellState.running("train") in TRANSITIONS[CellState.QUEUED]
    assert CellState.running("eval") in TRANSITIONS[CellState.running("train")]
    for s in ("collect", "train", "eval"):
        assert CellState.finished(s) in TRANSITIONS[CellState.running(s)]
        assert CellState.running(s) in TRANSITIONS[CellState.running(s)]  # a retry


def test_an_unknown_status_is_refused_naming_it():
    with pytest.raises(ValueError, match=r"^unknown cell status 'training' \(known: 'pending', 'collect', "):
        CellState.parse("training")
    with pytest.raises(ValueError, match=r"^unknown cell status None "):
        CellState.parse(None)


@pytest.mark.parametrize("study", sorted(str(p.parent.relative_to(ROOT / "sample_data" / "studies"))
                                         for pattern in ("*/study.json", "*/*/study.json")
                                         for p in (ROOT / "sample_data" / "studies").glob(pattern)))
def test_the_bundled_studies_states_read_as_members(study):
    # a bundled study is finished or resumable: an evaluated cell reads as done, the others as waiting
    # (never a running state that no process owns, never a spelling the machine does not know)
    out = ROOT / "sample_data" / "studies" / study
    _, cells = load_cells(out)
    assert cells
    waiting = {CellState.PENDING, CellState.QUEUED}
    for c in cells:
        d = out / "cells" / c["key"]
        want = {CellState.DONE} if (d / "eval.json").is_file() else waiting
        on_disk = json.loads((d / "state.json").read_text())["status"]
        assert CellState.parse(on_disk) in want, (c["key"], on_disk)
        assert CellState.parse(cell_state(out, c)["status"]) in want  # what a --resume reads
    assert {CellState.parse(r["status"]) for r in study_status(out)["cells"]} <= waiting | {CellState.DONE}
