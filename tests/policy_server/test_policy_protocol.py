"""The policy server protocol's encoding and validation (both sides use them)."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from stereopatch_policy_server import protocol as P
from policy_server_helpers import A, H, S, T, W, LinearAdapter, obs


def _rt(x):
    return P.unpack(P.pack({"type": "t", "x": x}))["x"]


@pytest.mark.parametrize("dtype", list(P.DTYPES))
def test_arrays_round_trip_bit_exact_for_every_dtype(dtype, rng):
    a = (rng.normal(size=(3, 4, 2)) * 100).astype(dtype)
    b = _rt(a)
    assert b.dtype == np.dtype(dtype) and b.shape == a.shape and b.tobytes() == a.tobytes()
    assert b.flags.writeable and b.flags.c_contiguous


def test_float_specials_zero_d_empty_non_contiguous_and_big_endian():
    f = np.array([np.nan, -0.0, np.inf, -np.inf, 1e-45], np.float32)
    f.view(np.uint32)[0] = 0x7FC00123  # a NaN payload survives
    assert _rt(f).tobytes() == f.tobytes()
    assert _rt(np.float64(2.5)) == 2.5  # numpy scalars travel as plain numbers
    z = _rt(np.array(3.0, np.float32))
    assert z.shape == () and z == 3.0
    e = _rt(np.zeros((0, 7), np.int16))
    assert e.shape == (0, 7) and e.dtype == np.int16
    nc = np.arange(24, dtype=np.int32).reshape(4, 6)[:, ::2]
    assert np.array_equal(_rt(nc), nc)
    be = np.arange(5, dtype=">f8")
    out = _rt(be)
    assert out.dtype == np.float64 and out.dtype.byteorder in "=<" and np.array_equal(out, be)


@pytest.mark.parametrize("bad", [np.array(["a"]), np.array([object()], dtype=object), np.array([1j]),
                                 np.zeros(2, dtype=[("a", "i4")])])
def test_object_string_complex_and_structured_arrays_never_travel(bad):
    with pytest.raises(P.ProtocolError) as e:
        P.pack({"type": "t", "x": bad})
    assert e.value.code == "malformed" and "cannot travel" in e.value.message


def _raw(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


@pytest.mark.parametrize("frame, words", [
    ({"type": "t", "x": {"__nd__": "float32", "shape": [2], "data": b"\0" * 7}}, "needs 8 bytes"),
    ({"type": "t", "x": {"__nd__": "object", "shape": [1], "data": b"\0" * 8}}, "not allowed"),
    ({"type": "t", "x": {"__nd__": "uint8", "shape": [1] * 9, "data": b"\0"}}, "at most 8"),
    ({"type": "t", "x": {"__nd__": "uint8", "shape": [-1], "data": b""}}, "ints in"),
    ({"type": "t", "x": {"__nd__": "uint8", "shape": [2 ** 30, 2 ** 30, 0], "data": b""}}, "too large"),
    ({"type": "t", "x": {"__nd__": "uint8", "shape": [1], "data": b"\0", "extra": 1}}, "exactly the keys"),
    ({"type": 3}, "string 'type'"),
    ([1, 2], "string 'type'"),
    ({"type": "t", 1: 2}, "keys must be strings"),
])
def test_malformed_messages_are_refused_with_a_reason(frame, words):
    with pytest.raises(P.ProtocolError) as e:
        P.unpack(_raw(frame))
    assert e.value.code == "malformed" and words in e.value.message


def test_garbage_text_ext_types_and_deep_nesting_are_malformed():
    for data, words in [(b"\xc1\xc1", "not valid msgpack"), ("{}", "text frames"),
                        (msgpack.packb({"type": "t", "x": msgpack.ExtType(5, b"x")}), "ext type 5")]:
        with pytest.raises(P.ProtocolError) as e:
            P.unpack(data)
        assert e.value.code == "malformed" and words in e.value.message
    deep: dict = {"type": "t"}
    cur = deep
    for _ in range(40):
        cur["x"] = {}
        cur = cur["x"]
    with pytest.raises(P.ProtocolError, match="deeper than 32"):
        P.unpack(_raw(deep))


def test_size_limit_is_checked_before_decoding():
    data = b"\xc1" * 101  # not msgpack at all: the size is what is refused
    with pytest.raises(P.ProtocolError) as e:
        P.unpack(data, max_bytes=100)
    assert e.value.code == "too_large" and "101 bytes exceeds the limit of 100" in e.value.message
    with pytest.raises(P.ProtocolError) as e:
        P.unpack(data, max_bytes=101)
    assert e.value.code == "malformed"


def test_requests_round_trip_and_are_checked_against_spec_and_limits(rng):
    ad = LinearAdapter()
    spec, limits = P.check_spec(ad.spec()), P.Limits(max_batch=3, max_image_side=24)
    batch = [obs(rng) for _ in range(3)]
    req = P.check_request(P.unpack(P.pack(P.infer(5, batch, seed=11))), spec, P.Limits(), [])
    assert req["id"] == 5 and req["seed"] == 11 and len(req["observations"]) == 3
    for a, b in zip(batch, req["observations"]):
        assert a["images"]["front"].tobytes() == b["images"]["front"].tobytes()
        assert a["depth"]["front"].tobytes() == b["depth"]["front"].tobytes()
    cases = [
        (P.infer(1, batch + [obs(rng)]), "too_large", "batch of 4 observations exceeds the limit of 3"),
        (P.infer(1, []), "malformed", "non-empty list"),
        (P.capture(2, obs(rng)), "capability_missing", "lacks 'attention'"),
        ({"type": "fly", "id": 3}, "unknown_type", "unknown message type 'fly'"),
        ({"type": "reset"}, "malformed", "id must be a non-negative int"),
        ({"type": "hello", "protocol": 1}, "malformed", "already said"),
        (P.infer(4, [{**batch[0], "state": np.zeros(S + 1, np.float32)}]), "malformed", "the policy reads 5"),
        (P.infer(4, [{**batch[0], "images": {"front": batch[0]["images"]["front"]}}]), "malformed", "the policy reads"),
        (P.infer(4, [{**batch[0], "depth": {"side": np.ones((H, W), np.float32)}}]), "malformed", "no depth from camera"),
        (P.infer(4, [{**batch[0], "depth": {"front": np.ones((H, W), np.float64)}}]), "malformed", "float32 (H, W)"),
        (P.infer(4, [{**batch[0], "images": {**batch[0]["images"], "side": np.zeros((H, W, 3), np.float32)}}]),
         "malformed", "uint8 (H, W, 3)"),
        (P.infer(4, batch[:1], seed=-1), "malformed", "seed must be nil or an int"),
        (P.profile(4, batch[0], repeats=1000), "capability_missing", "lacks 'profile'"),
        (P.infer(4, batch[:2], history=[[batch[2]]]), "malformed", "a list of 2 lists (one per observation)"),
        (P.infer(4, batch[:1], history=[[batch[2]] * 17]), "too_large", "history[0] holds 17 observations, at most 16"),
        (P.infer(4, batch[:1], history=[[{**batch[2], "state": np.zeros(2, np.float32)}]]), "malformed",
         "history[0][0].state has 2 values"),
        ({**P.infer(4, batch[:1]), "history": [batch[2]]}, "malformed", "history[0] must be a list of observations"),
    ]
    for msg, code, words in cases:
        with pytest.raises(P.ProtocolError) as e:
            P.check_request(P.unpack(P.pack(msg)), spec, limits, sorted(ad.capabilities))
        assert e.value.code == code and words in e.value.message, (msg.get("type"), e.value)
        assert e.value.id == (msg.get("id") if isinstance(msg.get("id"), int) else None)
    req = P.check_request(P.unpack(P.pack(P.infer(6, batch[:2], history=[[], batch[1:]]))), spec, limits, [])
    assert req["history"][0] == [] and req["history"][1][1]["state"].tobytes() == batch[2]["state"].tobytes()
    assert P.check_request(P.unpack(P.pack(P.infer(6, batch[:1]))), spec, limits, [])["history"] is None
    big = P.observation({"front": np.zeros((25, 4, 3), np.uint8)}, np.zeros(S))
    with pytest.raises(P.ProtocolError) as e:
        P.check_request(P.unpack(P.pack(P.infer(9, [big]))), None, limits, None)
    assert e.value.code == "too_large" and "largest image side served is 24" in e.value.message


def test_hello_checks_version_first():
    with pytest.raises(P.ProtocolError) as e:
        P.check_hello({"type": "hello", "protocol": 2, "token": "x" * 10})
    assert e.value.code == "version_mismatch" and e.value.fatal and "speaks protocol 1" in e.value.message
    with pytest.raises(P.ProtocolError) as e:
        P.check_hello({"type": "infer", "id": 1})
    assert e.value.code == "unauthorized" and e.value.fatal
    assert P.check_hello(P.hello("tok-12345678"))["token"] == "tok-12345678"


def test_actions_shape_and_nan_checks():
    spec = P.check_spec(LinearAdapter().spec())
    ok = P.check_actions(np.ones((2, T, A), np.float64), 2, spec)
    assert ok.dtype == np.float32 and ok.shape == (2, T, A)
    assert P.check_actions(np.ones((T, A)), 1, spec).shape == (1, T, A)
    with pytest.raises(P.ProtocolError) as e:
        P.check_actions(np.ones((2, T, A + 1)), 2, spec)
    assert e.value.code == "policy_error" and f"expected [2, chunk, {A}]" in e.value.message
    bad = np.ones((3, T, A))
    bad[2, 1, 0] = np.inf
    with pytest.raises(P.ProtocolError) as e:
        P.check_actions(bad, 3, spec)
    assert e.value.code == "nan_output" and "observation(s) [2]" in e.value.message
    # float64 values beyond float32's range are non-finite after the cast: refused before it
    with pytest.raises(P.ProtocolError, match="non-finite"):
        P.check_actions(np.full((1, T, A), np.nan), 1, spec)


def test_token_layout_and_spec_validation():
    lay = P.token_layout([P.token_slot("latent"), P.token_slot("state"), *P.camera_cells("front", (2, 3))],
                         {("front", None): (2, 3)})
    assert lay["length"] == 8 and lay["counts"]["camera_cell"] == 6 and lay["slots"][7]["cell"] == [1, 2]
    assert P.check_token_layout(P.unpack(P.pack({"type": "t", "l": lay}))["l"]) == lay
    for slots, words in [([{"kind": "pixel"}], "kind must be one of"),
                         ([P.token_slot("state", camera="front", cell=(0, 0))], "only a camera_cell"),
                         ([P.token_slot("camera_cell", "front", (2, 0))], "outside front's grid")]:
        with pytest.raises(P.ProtocolError, match=words):
            P.check_token_layout({"slots": slots, "grids": [{"camera": "front", "stream": None, "grid": [2, 3]}]})
    for spec, words in [({"cameras": [], "state_dim": 1, "action_dim": 0}, "action_dim must be a positive"),
                        ({"cameras": [{"name": "a", "image_shape": [4, 4, 1]}], "state_dim": 1, "action_dim": 1},
                         "image_shape must be"),
                        ({"cameras": [{"name": "a", "image_shape": [4, 4, 3]}] * 2, "state_dim": 1, "action_dim": 1},
                         "appears twice"),
                        ({"cameras": [], "state_dim": 1, "action_dim": 2, "action_names": ["x"]}, "nil or 2 strings")]:
        with pytest.raises(P.ProtocolError, match=words):
            P.check_spec(spec)


def test_check_reply_raises_the_servers_typed_error():
    with pytest.raises(P.ProtocolError) as e:
        P.check_reply(P.unpack(P.pack(P.error("nan_output", "the policy returned\nnon-finite actions", 4))), "infer", 4)
    assert (e.value.code, e.value.id, e.value.fatal) == ("nan_output", 4, False)
    assert e.value.message == "the policy returned non-finite actions"  # one line
    with pytest.raises(P.ProtocolError, match="expected infer_result"):
        P.check_reply({"type": "reset_result", "id": 1}, "infer", 1)
    with pytest.raises(P.ProtocolError, match="answers id 2, expected 1"):
        P.check_reply({"type": "reset_result", "id": 2}, "reset", 1)
    a = np.zeros((1, T, A), np.float32)
    r = P.check_reply(P.unpack(P.pack(P.infer_result(1, a, None, 1.0))), "infer", 1)
    assert r["chunk"] == [T, A] and r["actions"].dtype == np.float32
