"""One-frame reads keep their decoded chunk (``episode.CHUNKS``): the chunk's other frames are served
from it, equal to a read that decodes; a rewritten or damaged chunk file is read and checked afresh;
a chunk file changed within the racy window is not kept; callers get copies; the bound holds."""

from __future__ import annotations

import time

import numpy as np
import pytest

from stereopatch.data import episode as E
from stereopatch.data.episode_format import _IMAGE_CHUNK_FRAMES as F
from stereopatch.data.store import CorruptChunkError, EpisodeWriter, open_episode

from test_store import _assert_frame_equal, _frame, _meta  # noqa: E402 - the store tests' frames

RACY = 0.2  # the tests' racy window (the default is 2 s): long enough to exceed any file-time tick


@pytest.fixture
def chunks(monkeypatch):
    c = E._ChunkCache(64 << 20)
    monkeypatch.setattr(E, "CHUNKS", c)
    monkeypatch.setattr(E._ChunkCache, "RACY_S", RACY)
    return c


def _write(path, n, flush_every=3):
    with EpisodeWriter(path, _meta(), flush_every=flush_every, fsync=False) as w:
        for t in range(n):
            w.append(_frame(t))


def test_frames_of_a_kept_chunk_equal_a_decoding_read(tmp_path, chunks):
    path = tmp_path / "ep"
    _write(path, 2 * F + 3)
    time.sleep(RACY + 0.05)
    ep = open_episode(path)
    _assert_frame_equal(ep.frame(1), _frame(1))
    misses = chunks.stats["misses"]
    assert len(chunks.data) == len(ep.keys) and chunks.bytes == sum(b.nbytes for b in chunks.data.values())
    for t in range(F):  # chunk 0 of every key is kept: no further decoding
        _assert_frame_equal(ep.frame(t), _frame(t))
    assert chunks.stats["misses"] == misses
    for t in (F, 2 * F + 2, 5):  # other chunks (images), the same chunk (vectors: one chunk for all frames)
        _assert_frame_equal(ep.frame(t), _frame(t))
        _assert_frame_equal(open_episode(path).frame(t, ep.keys), _frame(t))
    sub = ep.frame(3, ["depth", "state"])
    assert set(sub) == {"depth", "state"}
    np.testing.assert_array_equal(sub["depth"], _frame(3)["depth"])


def test_callers_get_copies(tmp_path, chunks):
    path = tmp_path / "ep"
    _write(path, F)
    time.sleep(RACY + 0.05)
    ep = open_episode(path)
    a = ep.frame(2)
    a["rgb"][:] = 0
    a["state"][:] = 7.0
    _assert_frame_equal(ep.frame(2), _frame(2))
    assert all(not b.flags.writeable for b in chunks.data.values())


def test_a_chunk_changed_in_place_is_checked_again(tmp_path, chunks):
    path = tmp_path / "ep"
    _write(path, 2 * F)
    time.sleep(RACY + 0.05)
    ep = open_episode(path)
    _assert_frame_equal(ep.frame(F + 1), _frame(F + 1))  # chunk 1 kept
    chunk = path / "data" / "rgb" / "c.1.0.0.0"
    raw = bytearray(chunk.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    chunk.write_bytes(bytes(raw))  # same size, same inode: only its times change
    with pytest.raises(CorruptChunkError, match=rf"'rgb' \(frames {F}-{2 * F - 1}\)"):
        ep.frame(F + 2)
    _assert_frame_equal(ep.frame(1), _frame(1))  # the rest stays readable
    chunk.unlink()
    with pytest.raises(CorruptChunkError, match="is missing"):
        ep.frame(F + 1)


def test_a_chunk_file_changed_within_the_racy_window_is_not_kept(tmp_path, chunks):
    path = tmp_path / "ep"
    _write(path, 4)
    ep = open_episode(path)
    _assert_frame_equal(ep.frame(1), _frame(1))
    assert len(chunks.data) == 0
    time.sleep(RACY + 0.05)
    ep.frame(1)
    assert len(chunks.data) == len(ep.keys)


def test_an_episode_being_written_shows_its_new_frames(tmp_path, chunks):
    path = tmp_path / "live"
    w = EpisodeWriter(path, _meta(), flush_every=100, fsync=False)
    for t in range(3):
        w.append(_frame(t))
    w.flush()
    time.sleep(RACY + 0.05)
    ep = open_episode(path)
    _assert_frame_equal(ep.frame(2), _frame(2))  # chunk 0 (frames 0-2 so far) kept
    for t in range(3, F + 2):
        w.append(_frame(t))
    w.flush()  # chunk 0 rewritten through a new file, chunk 1 started
    time.sleep(RACY + 0.05)
    assert ep.refresh() == F - 1
    for t in (1, 3, F - 1, F + 1):
        _assert_frame_equal(ep.frame(t), _frame(t))
    w.close()


def test_the_bound_holds_and_zero_turns_it_off(tmp_path, monkeypatch):
    monkeypatch.setattr(E._ChunkCache, "RACY_S", RACY)
    path = tmp_path / "ep"
    _write(path, 3 * F)
    time.sleep(RACY + 0.05)
    rgb_chunk = F * 24 * 32 * 3
    small = E._ChunkCache(2 * rgb_chunk)
    monkeypatch.setattr(E, "CHUNKS", small)
    ep = open_episode(path)
    for t in range(0, 3 * F, 2):
        _assert_frame_equal(ep.frame(t, ["rgb"]), {"rgb": _frame(t)["rgb"]})
        assert small.bytes <= small.max_bytes and len(small.data) <= 2
    off = E._ChunkCache(0)
    monkeypatch.setattr(E, "CHUNKS", off)
    for t in range(F):
        _assert_frame_equal(ep.frame(t), _frame(t))
    assert len(off.data) == 0
