"""A real policy server on 127.0.0.1 (the torch example adapter and a numpy adapter): handshake,
typed errors that leave the server serving, batched inference, attention, saliency, pings during a
long inference, who may connect."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest
import torch
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from stereopatch_policy_server import protocol as P
from stereopatch_policy_server.client import PolicyClient
from stereopatch_policy_server.server import PolicyServer, serve
from stereopatch_policy_server.torch_module import example
from policy_server_helpers import A, T, LinearAdapter, obs

TOKEN = "test-token-0123456789"


@pytest.fixture(scope="module")
def torch_server():
    torch.set_num_threads(1)
    srv = serve(example(image_hw=(32, 48), seed=3), token=TOKEN)
    yield srv
    srv.close()


def _torch_obs(rng, n=1):
    return [P.observation({"front": rng.integers(0, 256, (32, 48, 3), dtype=np.uint8),
                           "wrist": rng.integers(0, 256, (32, 48, 3), dtype=np.uint8)}, rng.normal(size=7),
                          depth={"front": rng.uniform(0.3, 2.0, (32, 48))}) for _ in range(n)]


def _raw(url, token=TOKEN, version=P.PROTOCOL_VERSION):
    ws = connect(url, compression=None, max_size=None)
    ws.send(P.pack({**P.hello(token), "protocol": version}))
    return ws, P.unpack(ws.recv(timeout=10))


def test_hello_announces_spec_capabilities_layout_and_limits(torch_server):
    with PolicyClient(torch_server.url, token=TOKEN) as c:
        assert c.policy == "torch-example" and c.hello["protocol"] == 1
        assert c.hello["server"].startswith("stereopatch-policy-server/")
        assert set(c.capabilities) == {"attention", "batched", "depth_input", "normalized_actions", "profile", "reset",
                                       "saliency"}
        assert [(cam["name"], cam["image_shape"], cam["has_depth"]) for cam in c.spec["cameras"]] == \
            [("front", [32, 48, 3], True), ("wrist", [32, 48, 3], False)]
        assert (c.spec["state_dim"], c.spec["action_dim"], c.spec["chunk"], c.spec["grid"]) == (7, 7, 8, [4, 6])
        lay = c.token_layout
        assert lay["length"] == 2 + 2 * 24 and lay["counts"] == {"camera_cell": 48, "state": 1, "latent": 1,
                                                                  "wrist": 0, "other": 0}
        assert lay["slots"][2 + 24 + 7] == {"kind": "camera_cell", "camera": "wrist", "cell": [1, 1], "stream": None,
                                            "step": 0}
        assert c.limits == P.Limits()


def test_batched_infer_equals_the_module_called_directly(torch_server, rng):
    ad = torch_server.adapter
    batch = _torch_obs(rng, 5)
    with PolicyClient(torch_server.url, token=TOKEN) as c:
        a, a_n = c.infer(batch)
    imgs = {k: torch.from_numpy(np.stack([o["images"][k] for o in batch])).permute(0, 3, 1, 2).float() / 255.0
            for k in ("front", "wrist")}
    dep = {"front": torch.from_numpy(np.stack([o["depth"]["front"] for o in batch]))[:, None]}
    st = torch.from_numpy(np.stack([o["state"] for o in batch]))
    with torch.inference_mode():
        ref = ad.module(imgs, dep, st).numpy()
    assert a.shape == (5, 8, 7) and a_n.dtype == np.float32
    # the same computation; the server's thread count may differ from this process's, and a matmul's
    # blocking (so its float32 rounding) follows the thread count: equal to rounding, not bit for bit
    np.testing.assert_allclose(a_n, ref, rtol=0, atol=2e-6)
    np.testing.assert_allclose(a, a_n * 0.5, rtol=0, atol=1e-7)  # robot units: std 0.5, mean 0
    for i in (0, 3):  # one at a time: the same chunk to float32 rounding of the batched matmuls
        with PolicyClient(torch_server.url, token=TOKEN) as c:
            np.testing.assert_allclose(c.infer([batch[i]])[1][0], ref[i], rtol=0, atol=2e-6)


def test_capture_is_per_head_and_averages_to_what_multihead_attention_returns(torch_server, rng):
    ad = torch_server.adapter
    o = _torch_obs(rng)[0]
    with PolicyClient(torch_server.url, token=TOKEN) as c:
        cap = c.capture(o)
        a_plain, _ = c.infer([o])
    assert [(la["name"], la["kind"], la["weights"].shape) for la in cap["layers"]] == \
        [("decoder.0.cross", "cross", (4, 8, 50)), ("decoder.1.cross", "cross", (4, 8, 50))]
    for la in cap["layers"]:
        np.testing.assert_allclose(la["weights"].sum(-1), 1.0, atol=1e-5)
    # the first layer's head-averaged weights equal nn.MultiheadAttention's own averaged output
    m = ad.module
    x = ad._tensors([o])
    with torch.inference_mode():
        mem = [m.latent, m.state(x[2])[:, None]]
        for name in m.cams:
            im = x[0][name] if name not in x[1] else torch.cat([x[0][name], x[1][name]], 1)
            mem.append(m.embed[name](im).flatten(2).transpose(1, 2))
        mem = torch.cat(mem, 1)
        _, avg = m.cross[0](m.queries, mem, mem, need_weights=True, average_attn_weights=True)
    np.testing.assert_allclose(cap["layers"][0]["weights"].mean(0), avg[0].numpy(), atol=1e-6)
    np.testing.assert_allclose(cap["actions"], a_plain, atol=1e-5)  # capture changes no action


def test_saliency_gradients_match_finite_differences(torch_server, rng):
    o = _torch_obs(rng)[0]
    with PolicyClient(torch_server.url, token=TOKEN) as c:
        s = c.saliency(o)
        assert s["images"]["front"].shape == (32, 48, 3) and s["depth"]["front"].shape == (32, 48)
        assert set(s["depth"]) == {"front"} and s["state"].shape == (7,)

        def objective(state):
            _, a_n = c.infer([{**o, "state": state.astype(np.float32)}])
            return 0.5 * float((a_n.astype(np.float64) ** 2).sum())

        assert s["objective"] == pytest.approx(objective(o["state"]), rel=1e-5)
        for i in (0, 4):
            eps = 1e-2
            up, dn = o["state"].copy(), o["state"].copy()
            up[i] += eps
            dn[i] -= eps
            fd = (objective(up) - objective(dn)) / (2 * eps)
            assert s["state"][i] == pytest.approx(fd, rel=2e-2, abs=1e-4)
        raw = c.saliency(o, units="raw")
        assert raw["objective"] == pytest.approx(0.25 * s["objective"], rel=1e-5)  # robot units = 0.5 * normalised


def test_profile_and_reset(torch_server, rng):
    with PolicyClient(torch_server.url, token=TOKEN) as c:
        p = c.profile(_torch_obs(rng)[0], repeats=3)
        assert [st["name"] for st in p["stages"]] == ["preprocess", "forward", "postprocess"]
        assert all(st["ms"] > 0 for st in p["stages"]) and p["total_ms"] == pytest.approx(
            sum(st["ms"] for st in p["stages"]))
        c.reset()


def test_version_mismatch_and_bad_token_are_fatal_typed_errors(torch_server):
    ws, r = _raw(torch_server.url, version=2)
    assert (r["code"], r["fatal"]) == ("version_mismatch", True) and "speaks protocol 1" in r["message"]
    with pytest.raises(ConnectionClosed):
        ws.recv(timeout=5)
    assert ws.close_code == P.CLOSE_PROTOCOL
    for tok in ("wrong-token-xxxxxx", None):
        with pytest.raises(P.ProtocolError) as e:
            PolicyClient(torch_server.url, token=tok)
        assert e.value.code == "unauthorized" and "wrong token" in e.value.message
    ws = connect(torch_server.url)
    ws.send(P.pack(P.reset(1)))  # anything but hello first
    r = P.unpack(ws.recv(timeout=5))
    assert r["code"] == "unauthorized" and "first message must be hello" in r["message"]
    with PolicyClient(torch_server.url, token=TOKEN) as c:  # the server keeps serving
        c.reset()


def test_bad_messages_get_typed_errors_and_the_connection_keeps_serving(rng):
    ad = LinearAdapter(batched=False)
    with serve(ad, limits=P.Limits(max_message_bytes=50_000, max_batch=4)) as srv:
        ws, hello = _raw(srv.url, token=None)
        assert hello["type"] == "hello" and hello["limits"]["max_message_bytes"] == 50_000
        big = P.pack({"type": "reset", "id": 1, "pad": b"x" * 60_000})
        cases = [(big, "too_large", "exceeds the limit of 50000"),
                 (b"\xc1 not msgpack", "malformed", "not valid msgpack"),
                 ("a text frame", "malformed", "text frames"),
                 (P.pack({"type": "teleport", "id": 2}), "unknown_type", "unknown message type 'teleport'"),
                 (P.pack(P.infer(3, [obs(rng) for _ in range(5)])), "too_large", "batch of 5"),
                 (P.pack(P.capture(4, obs(rng))), "capability_missing", "lacks 'attention'"),
                 (P.pack(P.infer(5, [{**obs(rng), "state": np.zeros(2, np.float32)}])), "malformed",
                  "the policy reads 5")]
        for data, code, words in cases:
            ws.send(data)
            r = P.unpack(ws.recv(timeout=10))
            assert (r["type"], r["code"], r["fatal"]) == ("error", code, False) and words in r["message"], r
        ws.send(P.pack(P.infer(6, [obs(rng), obs(rng), obs(rng)])))  # still serving, looped: 3 calls of one
        r = P.check_reply(P.unpack(ws.recv(timeout=10)), "infer", 6)
        assert r["actions"].shape == (3, T, 3) and ad.calls == [1, 1, 1]
        # far above the limit: the WebSocket layer cuts the connection off (1009), the server lives on
        ws.send(b"\0" * (50_000 * P.HARD_LIMIT_FACTOR + 1))
        with pytest.raises(ConnectionClosed):
            ws.recv(timeout=10)
        assert ws.protocol.close_rcvd is not None and ws.protocol.close_rcvd.code == P.CLOSE_TOO_BIG
        with PolicyClient(srv.url) as c:
            assert c.infer([obs(rng)])[0].shape == (1, T, 3)


def test_looped_and_batched_servers_agree(rng):
    batch = [obs(rng) for _ in range(4)]
    with serve(LinearAdapter(batched=True)) as s1, serve(LinearAdapter(batched=False)) as s2:
        with PolicyClient(s1.url) as c1, PolicyClient(s2.url) as c2:
            a1, n1 = c1.infer(batch)
            a2, n2 = c2.infer(batch)
        assert s1.adapter.calls == [4] and s2.adapter.calls == [1, 1, 1, 1]
    np.testing.assert_allclose(a1, a2, atol=1e-6)
    ref = LinearAdapter().infer_batch(batch)
    assert np.array_equal(a1, ref[0]) and np.array_equal(n1, ref[1])


class HistoryAdapter(LinearAdapter):
    """Conditions on the mean features of [history..., observation] (offers ``history``)."""

    def __init__(self, batched: bool = True):
        super().__init__(batched=batched)
        self.capabilities = self.capabilities | {"history"}
        self.seen: list[list[int]] = []  # the history length of every observation inferred

    def features_with(self, o, h):
        return np.mean([self.features(x) for x in [*(h or []), o]], axis=0)

    def infer_batch(self, observations, seed=None, history=None):
        hist = history or [[] for _ in observations]
        self.calls.append(len(observations))
        self.seen.append([len(h) for h in hist])
        a_n = np.tanh(np.stack([self.features_with(o, h) for o, h in zip(observations, hist)]) @ self.M)
        a_n = a_n.reshape(-1, T, A)
        return 2.0 * a_n + 1.0, a_n


def test_history_reaches_an_adapter_that_reads_it_and_no_other(rng):
    """A request's history goes to a ``history`` adapter per observation (batched or looped by the
    server); the server stores none; an adapter without ``history`` is called as before."""
    batch, past = [obs(rng) for _ in range(2)], [obs(rng) for _ in range(3)]
    for batched in (True, False):
        ad = HistoryAdapter(batched=batched)
        with serve(ad) as srv, PolicyClient(srv.url) as c:
            a, _ = c.infer(batch, history=[past[:1], past])
            ref = HistoryAdapter().infer_batch(batch, history=[past[:1], past])[0]
            np.testing.assert_allclose(a, ref, atol=1e-6)
            a0, _ = c.infer(batch)  # no history: nothing kept from the last request
            np.testing.assert_allclose(a0, HistoryAdapter().infer_batch(batch)[0], atol=1e-6)
        assert ad.seen == ([[1, 3], [0, 0]] if batched else [[1], [3], [0], [0]])
    with serve(LinearAdapter()) as srv, PolicyClient(srv.url) as c:  # infer_batch(observations, seed) only
        a, _ = c.infer(batch, history=[past, past])
        np.testing.assert_array_equal(a, LinearAdapter().infer_batch(batch)[0].astype(np.float32))


def test_nan_actions_and_adapter_failures_are_typed_errors(rng):
    with serve(LinearAdapter(nan_at=1)) as srv, PolicyClient(srv.url) as c:
        with pytest.raises(P.ProtocolError) as e:
            c.infer([obs(rng), obs(rng), obs(rng)])
        assert e.value.code == "nan_output" and "observation(s) [1]" in e.value.message
        with pytest.raises(P.ProtocolError) as e:
            c.saliency(obs(rng))
        assert e.value.code == "capability_missing"
        c.reset()  # the connection is still usable
        assert srv.adapter.resets == 1
    for how, words in (("infer", "the policy is not loaded (told to fail)"),
                       ("crash", "infer failed: RuntimeError: cuda out of memory (simulated)")):
        with serve(LinearAdapter(raise_on=how)) as srv, PolicyClient(srv.url) as c:
            for _ in range(2):
                with pytest.raises(P.ProtocolError) as e:
                    c.infer([obs(rng)])
                assert e.value.code == "policy_error" and e.value.message == words


def test_pings_flow_while_a_long_inference_runs(rng):
    with serve(LinearAdapter(delay_s=1.5)) as srv, PolicyClient(srv.url) as c:
        out: dict = {}
        t = threading.Thread(target=lambda: out.update(r=c.infer([obs(rng)])))
        t0 = time.monotonic()
        t.start()
        time.sleep(0.3)
        assert c.ws.ping().wait(1.0)  # answered by the event loop while the worker thread infers
        assert time.monotonic() - t0 < 1.4 and t.is_alive()
        t.join(10)
        assert out["r"][0].shape == (1, T, 3)


def _http(port: int, headers: dict[str, str]) -> tuple[int, str]:
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        req = "GET / HTTP/1.1\r\n" + "".join(f"{k}: {v}\r\n" for k, v in headers.items()) + \
              "Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n" \
              "Sec-WebSocket-Version: 13\r\n\r\n"
        s.sendall(req.encode())
        data = b""
        while b"\r\n\r\n" not in data:
            chunk = s.recv(4096)
            if not chunk:
                break
            data += chunk
        if not data.startswith(b"HTTP/1.1 101"):  # a refusal: its body follows (then the server closes)
            s.settimeout(2)
            try:
                while chunk := s.recv(4096):
                    data += chunk
            except TimeoutError:
                pass
    text = data.decode(errors="replace")
    return int(text.split()[1]), text


def test_origin_and_host_allow_list():
    with serve(LinearAdapter(), allow_origins=["http://notebook.local:8888"], allow_hosts=["policy.lan"]) as srv:
        port = srv.port
        for origin in ("http://evil.example", "null", f"http://127.0.0.1:{port + 1}"):
            with pytest.raises(InvalidStatus) as e:
                connect(srv.url, origin=origin)
            assert e.value.response.status_code == 403
        assert b"cross-origin connection" in e.value.response.body or b"refused" in e.value.response.body
        for origin in (f"http://127.0.0.1:{port}", "http://notebook.local:8888"):
            ws = connect(srv.url, origin=origin)  # the server's own origin, an allowed one
            ws.close()
        status, text = _http(port, {"Host": "evil.example"})
        assert status == 400 and "DNS rebinding" in text
        status, text = _http(port, {"Host": f"127.0.0.1:{port}", "Origin": "http://a", "origin": "http://b"})
        assert status == 400 and "repeated Origin" in text
        assert _http(port, {"Host": f"policy.lan:{port}"})[0] == 101
        assert srv.rejected >= 5


def test_binding_off_loopback_needs_a_token():
    with pytest.raises(ValueError, match="requires a token"):
        PolicyServer(LinearAdapter(), host="0.0.0.0")
    with pytest.raises(ValueError, match="at least 8 characters"):
        PolicyServer(LinearAdapter(), token="short")


def test_connections_share_one_worker_and_each_gets_its_own_replies(rng):
    ad = LinearAdapter(delay_s=0.3)
    batches = [[obs(rng)], [obs(rng), obs(rng)], [obs(rng)]]
    out: dict = {}
    with serve(ad) as srv:
        def run(i):
            with PolicyClient(srv.url) as c:
                out[i] = c.infer(batches[i])

        threads = [threading.Thread(target=run, args=(i,)) for i in range(3)]
        t0 = time.monotonic()
        for t in threads:
            t.start()
        for t in threads:
            t.join(20)
        elapsed = time.monotonic() - t0
    assert elapsed >= 0.85  # one at a time through the adapter: 3 x 0.3 s
    ref = LinearAdapter()
    for i, b in enumerate(batches):
        assert np.array_equal(out[i][0], ref.infer_batch(b)[0])
    assert sorted(ad.calls) == [1, 1, 2]
