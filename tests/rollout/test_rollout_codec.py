"""The bridge's wire encoding: arrays with explicit dtype/shape/bytes, a dtype whitelist, no pickle."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from stereopatch.envs.base import StepInfo
from workbench.rollout.codec import (DTYPES, CodecError, decode_info, decode_observation, encode_array, encode_info,
                                     encode_observation, pack, unpack)
from rollout_helpers import FakeDriver


@pytest.mark.parametrize("dtype", sorted(DTYPES))
def test_array_roundtrip_every_allowed_dtype(dtype):
    a = (np.arange(24) % 7).astype(dtype).reshape(2, 3, 4)
    b = unpack(pack({"type": "x", "a": a}))["a"]
    assert b.dtype == a.dtype and b.shape == a.shape and np.array_equal(a, b)
    assert b.flags.writeable and b.flags.c_contiguous


def test_array_edge_cases():
    for a in (np.array(3.5, np.float32), np.zeros((0, 3), np.uint8), np.arange(10.0)[::2],
              np.arange(6, dtype=">f4").reshape(2, 3), np.asfortranarray(np.arange(6.0).reshape(2, 3))):
        b = unpack(pack({"type": "x", "a": a}))["a"]
        assert np.array_equal(a, b) and b.shape == a.shape and b.dtype.isnative
    # the wire form is explicit: dtype name, shape, little-endian C-order bytes
    d = encode_array(np.array([[1, 2]], dtype=">i4"))
    assert d == {"__nd__": "int32", "shape": [1, 2], "data": b"\x01\x00\x00\x00\x02\x00\x00\x00"}


@pytest.mark.parametrize("bad", [np.array(["a", "b"]), np.array([object()], dtype=object),
                                 np.zeros(2, dtype=[("a", "f4")]), np.zeros(2, np.complex64)])
def test_encoder_refuses_non_numeric_arrays(bad):
    with pytest.raises(CodecError):
        pack({"type": "x", "a": bad})


def test_encoder_refuses_arbitrary_objects():
    with pytest.raises(CodecError):
        pack({"type": "x", "a": object()})
    with pytest.raises(CodecError):
        pack({"no": "type"})


def raw(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


@pytest.mark.parametrize("frame", [
    b"\xc1garbage",  # 0xc1 is never valid msgpack
    b"",
    raw([1, 2, 3]),  # not a map
    raw({"type": 3}),  # type not a string
    raw({"type": "x", "a": {"__nd__": "object", "shape": [1], "data": b"\0" * 8}}),
    raw({"type": "x", "a": {"__nd__": "float32", "shape": [4], "data": b"\0" * 15}}),  # wrong byte count
    raw({"type": "x", "a": {"__nd__": "float32", "shape": [-1], "data": b""}}),
    raw({"type": "x", "a": {"__nd__": "float32", "shape": [1] * 9, "data": b"\0" * 4}}),
    raw({"type": "x", "a": {"__nd__": "float32", "shape": [1], "data": b"\0" * 4, "extra": 1}}),
    raw({"type": "x", "a": {"__nd__": "float32", "shape": [1], "data": "text"}}),
    raw({"type": "x", 1: 2}),  # non-string key
    msgpack.packb({"type": "x", "t": msgpack.Timestamp(1, 0)}),  # msgpack ext types are not protocol
    msgpack.packb({"type": "x", "e": msgpack.ExtType(5, b"pickle?")}),
])
def test_decoder_rejects_malformed_frames(frame):
    with pytest.raises(CodecError):
        unpack(frame)


def test_decoder_limits_text_and_size_and_depth():
    with pytest.raises(CodecError, match="text"):
        unpack("hello")
    with pytest.raises(CodecError, match="exceeds"):
        unpack(pack({"type": "x", "a": np.zeros(1000, np.uint8)}), max_bytes=500)
    deep: dict = {"type": "x"}
    cur = deep
    for _ in range(40):
        cur["n"] = {}
        cur = cur["n"]
    with pytest.raises(CodecError, match="deeper"):
        unpack(raw(deep))


def test_observation_and_info_roundtrip():
    drv = FakeDriver()
    obs, _ = drv.reset()
    obs.rgb_right = obs.rgb.copy()
    obs.extras.update(camera_wrist=drv.cameras()["left"], step=3, depth_range=(0.1, 2.0), skipped=object())
    back = decode_observation(unpack(pack({"type": "obs", "obs": encode_observation(obs)}))["obs"])
    for k in ("rgb", "depth", "wrist", "state", "rgb_right"):
        a, b = getattr(obs, k), getattr(back, k)
        assert a.dtype == b.dtype and np.array_equal(a, b)
    assert np.array_equal(back.camera.K, obs.camera.K)
    assert np.array_equal(back.extras["camera_wrist"].T_world_from_cam, np.eye(4))
    assert back.extras["step"] == 3 and back.extras["depth_range"] == [0.1, 2.0] and "skipped" not in back.extras
    info = StepInfo(success=True, milestones={"reach": True}, failure=None, done=True, step=7,
                    extras={"lift_m": np.array([0.01, 0.06])})
    b = decode_info(unpack(pack({"type": "obs", "info": encode_info(info)}))["info"])
    assert b.success and b.done and b.step == 7 and b.milestones == {"reach": True}
    assert np.allclose(b.extras["lift_m"], [0.01, 0.06])


def test_decode_observation_validates_shapes():
    drv = FakeDriver()
    obs, _ = drv.reset()
    d = unpack(pack({"type": "obs", "obs": encode_observation(obs)}))["obs"]
    d["depth"] = d["depth"][:4]
    with pytest.raises(CodecError, match="depth"):
        decode_observation(d)
