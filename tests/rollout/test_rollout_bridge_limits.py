"""Action limits enforced by the bridge server (float64, before any cast), and every malformed
frame answered with an error frame: targeted cases plus bounded hypothesis fuzzing of the codec
and of a live server on 127.0.0.1."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from workbench.rollout.bridge import BridgeEnv, BridgeRequestError, BridgeServer
from workbench.rollout.codec import DTYPES, MAX_NDIM, CodecError, decode_array, pack, unpack
from rollout_helpers import FakeDriver, RawBridge, wait_for

LOW = np.array([-0.3, -0.15, 0.01, 0.0], np.float32)  # FakeDriver's declared action space
HIGH = np.array([0.25, 0.15, 0.25, 1.0], np.float32)
OK = np.array([0.0, 0.0, 0.1, 0.0], np.float32)


def released(srv) -> None:
    """Wait until the server has dropped the last controlling client (it learns of a close on its
    own thread, so a client that connects at once can still find the robot controlled)."""
    assert wait_for(lambda: srv.status()["controller"] is None, timeout=5)


@pytest.fixture
def server():
    drv = FakeDriver()
    with BridgeServer(drv, deadman_s=30.0) as srv:
        yield srv, drv


def test_welcome_announces_the_enforced_limits(server):
    srv, _ = server
    with RawBridge(srv.url) as c:
        lim = c.welcome["action_limits"]
        assert lim["policy"] == "reject" and lim["names"] == ["x", "y", "z", "gripper"]
        assert lim["low"] == [float(v) for v in LOW] and lim["high"] == [float(v) for v in HIGH]
    released(srv)
    with BridgeEnv(srv.url) as env:
        assert env.action_limits == lim


@pytest.mark.parametrize("value, code", [(1e39, "out_of_bounds"), (1e30, "out_of_bounds"), (-1e39, "out_of_bounds"),
                                         (float(HIGH[0]) + 1e-6, "out_of_bounds"), (np.inf, "bad_request"),
                                         (np.nan, "bad_request")])
def test_out_of_range_float64_actions_never_reach_the_driver(server, value, code):
    srv, drv = server
    with RawBridge(srv.url) as c:
        c.call({"type": "reset", "id": 1})
        a = np.array([value, 0.0, 0.1, 0.0], np.float64)
        r = c.call({"type": "step", "id": 2, "action": a})
        assert r["type"] == "error" and r["code"] == code and "stopped" in r["message"], r
        if code == "out_of_bounds":
            assert r["dims"] == ["x"] and "x" in r["message"] and "0.25" in r["message"]
        assert drv.actions == [] and srv.stops[-1]["reason"] in ("out_of_bounds", "bad_action")
        # refused actions stop and hold the robot like a stop: release before moving again
        assert c.call({"type": "step", "id": 3, "action": OK})["code"] == "held"
        c.call({"type": "release", "id": 4})
        assert c.call({"type": "step", "id": 5, "action": OK})["type"] == "obs"
        assert len(drv.actions) == 1


def test_actions_on_the_bounds_pass_exactly_and_other_float_types_are_cast_after_the_check(server):
    srv, drv = server
    with RawBridge(srv.url) as c:
        c.call({"type": "reset", "id": 1})
        for i, a in enumerate((LOW, HIGH, LOW.astype(np.float64), np.array([0.0, 0.0, 0.125, 0.5], np.float16),
                               np.array([0.1, 0.1, 0.1, 0.5], np.float64))):
            assert c.call({"type": "step", "id": 10 + i, "action": a})["type"] == "obs"
        got = np.stack(drv.actions)
        assert got.dtype == np.float32 and (got >= LOW).all() and (got <= HIGH).all()
        assert np.array_equal(got[0], LOW) and np.array_equal(got[1], HIGH) and np.array_equal(got[2], LOW)
        # one float32 step past the bound is outside
        r = c.call({"type": "step", "id": 20, "action": np.nextafter(HIGH, np.float32(2.0))})
        assert r["code"] == "out_of_bounds" and r["dims"] == ["x", "y", "z", "gripper"]
        assert len(drv.actions) == 5


def test_bridge_env_surfaces_the_refusal(server):
    srv, drv = server
    with BridgeEnv(srv.url) as env:
        env.reset()
        with pytest.raises(BridgeRequestError) as e:
            env.step(np.array([1e30, 0.0, 0.1, 0.0]))  # float64 goes on the wire as it is
        assert e.value.code == "out_of_bounds" and "x" in str(e.value)
        assert drv.actions == []


def test_zero_size_array_with_huge_dims_gets_an_error_frame(server):
    srv, _ = server
    bad = {"__nd__": "float32", "shape": [0, 2 ** 40, 2 ** 40], "data": b""}
    with pytest.raises(CodecError, match="shape"):
        decode_array(bad)
    with RawBridge(srv.url) as c:
        c.send({"type": "step", "id": 1, "action": bad})
        r = c.recv()
        assert r["type"] == "error" and r["code"] == "bad_frame" and r["fatal"] and "shape" in r["message"]
        assert c.close_code() == 1007
    released(srv)
    with RawBridge(srv.url) as c:  # the server is fine
        assert c.call({"type": "status", "id": 1})["type"] == "status"


class EarlyDriver(FakeDriver):
    """A driver that has no observation before its first reset (like SimDriver)."""

    def __init__(self):
        super().__init__()
        self.ready = False

    def reset(self, seed=None, options=None):
        self.ready = True
        return super().reset(seed, options)

    def get_observation(self):
        if not self.ready:
            raise RuntimeError("no observation before the first reset")
        return super().get_observation()


def test_requests_the_driver_cannot_serve_are_answered():
    with BridgeServer(EarlyDriver(), deadman_s=30.0) as srv, RawBridge(srv.url, role="observe") as o:
        r = o.call({"type": "observe", "id": 1})
        assert r["type"] == "error" and r["code"] == "driver" and "first reset" in r["message"]
        with RawBridge(srv.url) as c:
            for m, code in (({"type": "reset", "id": 2, "seed": -1}, "bad_request"),
                            ({"type": "reset", "id": 3, "options": [1]}, "bad_request"),
                            ({"type": "step", "id": 4, "action": np.zeros((2, 2), np.float32)}, "bad_request"),
                            ({"type": "step", "id": 5, "action": np.zeros(4, np.int32)}, "bad_request"),
                            ({"type": "release", "id": 6, "estop": "yes"}, "bad_request")):
                r = c.call(m)
                assert r["type"] == "error" and r["code"] == code, (m, r)
        assert srv.internal_errors == 0


# ---------------------------------------------------------------------------------- fuzzing

# plain msgpack values, tagged arrays that may be malformed, and real numpy arrays
_scalars = (st.none() | st.booleans() | st.integers(-(2 ** 63), 2 ** 64 - 1) | st.floats() | st.text(max_size=8)
            | st.binary(max_size=16))
_tagged = st.fixed_dictionaries({"__nd__": st.sampled_from([*DTYPES, "object", "complex64", ">f4"]) | _scalars,
                                 "shape": st.lists(st.integers(0, 2 ** 64 - 1) | st.sampled_from([0, 1, 4]),
                                                   max_size=4) | _scalars,
                                 "data": st.binary(max_size=32) | _scalars})
_arrays = hnp.arrays(st.sampled_from([np.float16, np.float32, np.float64, np.int32, np.uint8, np.bool_]),
                     st.sampled_from([(4,), (4,), (3,), (), (0,), (2, 2), (0, 5)]))
_in_bounds = hnp.arrays(st.sampled_from([np.float32, np.float64]), (4,), elements=st.floats(0.015625, 0.125, width=32))
_values = st.recursive(_scalars | _tagged | _arrays,
                       lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=6), c, max_size=3),
                       max_leaves=8)
_types = st.sampled_from(["reset", "step", "observe", "stop", "estop", "release", "status", "ping", "hello",
                          "bye", "nope"])
_frames = (st.fixed_dictionaries({"type": st.just("step"), "id": st.integers(0, 2 ** 64 - 1),
                                  "action": _in_bounds | _arrays | _tagged | _values})
           | st.fixed_dictionaries({"type": _types}, optional={
               "id": st.integers(0, 2 ** 64 - 1) | _values, "action": _in_bounds | _arrays | _tagged | _values,
               "seed": _values, "options": _values, "estop": _values, "t": _values}))


def _encode(v):
    if isinstance(v, np.ndarray):
        return {"__nd__": v.dtype.name, "shape": list(v.shape), "data": v.astype(v.dtype.newbyteorder("<")).tobytes()}
    if isinstance(v, dict):
        return {k: _encode(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_encode(x) for x in v]
    return v


@settings(max_examples=300, deadline=None, database=None)
@given(st.binary(max_size=200) | _values.map(lambda v: msgpack.packb(_encode({"type": "x", "v": v}))))
def test_codec_raises_only_codec_errors(data):
    try:
        msg = unpack(data, max_bytes=1 << 16)
    except CodecError:
        return
    assert isinstance(msg, dict) and isinstance(msg["type"], str)
    pack(msg)  # whatever decodes encodes again


_dims = st.sampled_from([0, 1, 4, 2 ** 31, 2 ** 40, 2 ** 62, 2 ** 64 - 1]) | st.integers(0, 2 ** 64 - 1)
_array_maps = st.fixed_dictionaries({"__nd__": st.sampled_from([*DTYPES, "object", ">f4"]),
                                     "shape": st.lists(_dims, max_size=MAX_NDIM + 1),
                                     "data": st.binary(max_size=32)}) | _tagged


@settings(max_examples=300, deadline=None, database=None)
@given(_array_maps)
def test_array_decoder_raises_only_codec_errors(d):
    try:
        a = decode_array(d, max_bytes=1 << 16)
    except CodecError:
        return
    assert isinstance(a, np.ndarray) and a.nbytes == len(d["data"])


class RecordingDriver(FakeDriver):
    """FakeDriver that also keeps every command across resets (``sent``)."""

    def __init__(self):
        super().__init__()
        self.sent: list[np.ndarray] = []

    def send_action(self, action):
        self.sent.append(action)
        return super().send_action(action)


@pytest.fixture(scope="module")
def fuzz_server():
    drv = RecordingDriver()
    with BridgeServer(drv, deadman_s=30.0, max_clients=4) as srv:
        yield srv, drv


def _connect(url: str) -> RawBridge:
    box: dict = {}

    def ok() -> bool:  # the previous example's controller may still be leaving
        c = RawBridge(url)
        if c.welcome["type"] == "welcome":
            box["c"] = c
            return True
        c.close()
        return False

    assert wait_for(ok, timeout=10, every=0.02)
    return box["c"]


_MOVES = [{"type": "step", "id": i, "action": np.full(4, 0.015625 * (i + 1), np.float32)} for i in range(4)]


@settings(max_examples=150, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(reset_first=st.booleans(), frames=st.lists(_frames, min_size=1, max_size=4))
# valid moves among the junk whatever hypothesis draws (how many it draws itself varies from run to run)
@example(reset_first=True, frames=_MOVES)
@example(reset_first=True, frames=[_MOVES[0], {"type": "nope", "id": 9}, _MOVES[1], {"type": "stop", "id": 10}])
@example(reset_first=True, frames=[_MOVES[2], {"type": "step", "id": 11, "action": np.zeros(4)}, _MOVES[3]])
@example(reset_first=True, frames=_MOVES[::-1])
def test_fuzzed_frames_are_answered_and_only_valid_actions_move_the_robot(fuzz_server, reset_first, frames):
    from websockets.exceptions import ConnectionClosed

    srv, drv = fuzz_server
    c = _connect(srv.url)
    try:
        if reset_first:
            c.call({"type": "reset", "id": 0})
            c.call({"type": "release", "id": 0, "estop": True})
        for f in frames:
            good_id = "id" not in f or f["id"] is None or (isinstance(f["id"], int) and not isinstance(f["id"], bool))
            c.ws.send(msgpack.packb(_encode(f)))
            try:
                r = c.recv(timeout=10)
                while r["type"] == "event":
                    r = c.recv(timeout=10)
            except ConnectionClosed as e:
                # only a well-formed bye closes without a word
                assert f["type"] == "bye" and good_id and e.rcvd is not None and e.rcvd.code == 1000, f
                break
            if r["type"] == "error" and r["fatal"]:
                assert c.close_code() in (1002, 1007, 1008)
                break
            assert good_id and f["type"] != "bye", (f, r)
            if f.get("id") is not None:
                assert r.get("id") == f["id"], (f, r)
    finally:
        c.close()
    for a in drv.sent:
        assert isinstance(a, np.ndarray) and a.dtype == np.float32 and a.shape == (4,) and np.isfinite(a).all()
        assert (a >= LOW).all() and (a <= HIGH).all(), a
    assert srv.internal_errors == 0


def test_fuzzing_left_the_server_serving(fuzz_server):
    srv, drv = fuzz_server
    assert len(drv.sent) >= 10  # the fuzzer did get valid actions through
    with RawBridge(srv.url) as c:
        c.call({"type": "release", "id": 1, "estop": True})
        c.call({"type": "reset", "id": 2})
        assert c.call({"type": "step", "id": 3, "action": OK})["type"] == "obs"
    assert wait_for(lambda: srv.status()["clients"] == 0, timeout=5)
