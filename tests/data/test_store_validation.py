"""Damaged or hand-edited episodes: every manifest field is checked when an episode opens, and every
file an episode reads (manifest, events, array metadata, each chunk) must resolve inside the episode
folder, so a symlinked array or chunk cannot lead out of it."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from stereopatch.data.store import (CorruptChunkError, EpisodeMeta, EpisodeWriter, ManifestError, PathEscapeError,
                                    episode_summary, open_episode)
from stereopatch.core.validation import DataError


def _write(path, frames=3):
    rng = np.random.default_rng(0)
    with EpisodeWriter(path, EpisodeMeta(fps=10.0, task="t"), fsync=False) as w:
        for _ in range(frames):
            w.append({"rgb": rng.integers(0, 256, (8, 12, 3), dtype=np.uint8),
                      "state": rng.standard_normal(3).astype(np.float32)})
    return path


def _edit_manifest(path, fn):
    m = json.loads((path / "manifest.json").read_text())
    fn(m)
    (path / "manifest.json").write_text(json.dumps(m))


MALFORMED = {
    "chunk_frames_zero": (lambda m: m["arrays"]["state"].update(chunk_frames=0),
                          "arrays.state.chunk_frames: must be >= 1, got 0"),
    "chunk_frames_text": (lambda m: m["arrays"]["state"].update(chunk_frames="8"),
                          "arrays.state.chunk_frames: expected an integer, got '8' (a string)"),
    "frames_boolean": (lambda m: m.update(frames=True), "frames: expected an integer, got True (a boolean)"),
    "frames_negative": (lambda m: m.update(frames=-1), "frames: must be >= 0, got -1"),
    "fps_zero": (lambda m: m.update(fps=0), "fps: must be > 0, got 0.0"),
    "fps_text": (lambda m: m.update(fps="fast"), "fps: expected a number, got 'fast' (a string)"),
    "shape_negative": (lambda m: m["arrays"]["rgb"].update(shape=[8, -12, 3]),
                       r"arrays.rgb.shape[1]: must be >= 0, got -12"),
    "dtype_text": (lambda m: m["arrays"]["rgb"].update(dtype="<U4"),
                   "arrays.rgb.dtype: '<U4' is not a numeric dtype"),
    "dtype_unknown": (lambda m: m["arrays"]["rgb"].update(dtype="pixels"),
                      "arrays.rgb.dtype: 'pixels' is not a numpy dtype"),
    "array_key_escapes": (lambda m: m["arrays"].update({"../x": m["arrays"]["rgb"]}),
                          "arrays: '../x' is not a valid array key"),
    "arrays_list": (lambda m: m.update(arrays=[]), "arrays: expected an object, got [] (a list)"),
    "outcome_list": (lambda m: m.update(outcome=["ok"]), "outcome: expected an object, got ['ok'] (a list)"),
    "units_list": (lambda m: m.update(units=["m"]), "units: expected an object"),
    "state_names_number": (lambda m: m.update(state_names=[1, 2]), "state_names[0]: expected a string, got 1"),
    "complete_text": (lambda m: m.update(complete="yes"), "complete: expected true or false, got 'yes'"),
    "no_schema_version": (lambda m: m.pop("schema_version"), "schema_version: expected an integer, got None"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_manifest_fields_are_named(tmp_path, case):
    edit, msg = MALFORMED[case]
    path = _write(tmp_path / "ep")
    _edit_manifest(path, edit)
    with pytest.raises(ManifestError) as ei:
        open_episode(path)
    assert str(ei.value) == f"episode {path}: manifest.json is malformed: {msg}" or \
        str(ei.value).startswith(f"episode {path}: manifest.json is malformed: {msg}"), str(ei.value)
    assert ei.value.kind == "invalid" and isinstance(ei.value, DataError)
    assert "manifest.json is malformed" in episode_summary(path)["error"]


def test_manifest_that_disagrees_with_the_stored_array(tmp_path):
    path = _write(tmp_path / "ep")
    _edit_manifest(path, lambda m: m["arrays"]["state"].update(chunk_frames=2))  # the array holds 1024
    ep = open_episode(path)
    with pytest.raises(CorruptChunkError, match=r"array 'state' is stored as frames \(3,\) float32 in chunks "
                                                r"\(1024, 3\), but manifest.json says \(3,\) float32 in chunks \(2, 3\)"):
        ep.array("state")
    _edit_manifest(path, lambda m: m["arrays"]["state"].update(chunk_frames=1024, shape=[4]))
    with pytest.raises(CorruptChunkError, match=r"says \(4,\)"):
        open_episode(path).frame(0)


def _outside(tmp_path, src):
    out = tmp_path / "outside" / src.name
    out.parent.mkdir(exist_ok=True)
    shutil.move(str(src), out)
    return out


def test_a_symlinked_array_leading_out_of_the_episode_is_refused(tmp_path):
    path = _write(tmp_path / "root" / "ep")
    out = _outside(tmp_path, path / "data" / "rgb")
    os.symlink(out, path / "data" / "rgb")
    ep = open_episode(path)
    with pytest.raises(PathEscapeError) as ei:
        ep.frame(1)
    assert str(ei.value).startswith(f"episode {path.resolve()}: data/rgb/zarr.json resolves to {out / 'zarr.json'}, "
                                    f"outside {path.resolve()}")
    assert ei.value.kind == "not_allowed"
    assert ep.frame(1, keys=["state"])["state"].shape == (3,)  # the other arrays stay readable


def test_a_symlinked_data_folder_or_chunk_is_refused(tmp_path):
    a = _write(tmp_path / "a")
    out = _outside(tmp_path, a / "data")
    os.symlink(out, a / "data")
    with pytest.raises(PathEscapeError, match="data/state/zarr.json resolves to"):
        open_episode(a).array("state")
    b = _write(tmp_path / "b")
    chunk = b / "data" / "state" / "c.0.0"
    out = _outside(tmp_path, chunk)
    os.symlink(out, chunk)
    with pytest.raises(PathEscapeError, match=r"data/state/c\.0\.0 resolves to .*outside"):
        open_episode(b).array("state")
    # a symlink that stays inside the episode folder is fine
    c = _write(tmp_path / "c")
    (c / "data" / "state").rename(c / "state_elsewhere")
    os.symlink(c / "state_elsewhere", c / "data" / "state")
    assert open_episode(c).array("state").shape == (3, 3)


def test_symlinked_manifest_and_events_are_refused(tmp_path):
    a = _write(tmp_path / "a")
    out = _outside(tmp_path, a / "manifest.json")
    os.symlink(out, a / "manifest.json")
    with pytest.raises(PathEscapeError, match="manifest.json resolves to"):
        open_episode(a)
    assert "resolves to" in episode_summary(a)["error"]
    b = _write(tmp_path / "b")
    out = _outside(tmp_path, b / "events.jsonl")
    os.symlink(out, b / "events.jsonl")
    with pytest.raises(PathEscapeError, match="events.jsonl resolves to"):
        open_episode(b).events()
