"""A policy behind a real policy server (the server package's command line serving a sample
checkpoint in a subprocess) against the same checkpoint loaded here: actions, attention through the
diagnostics contract, the chunk executor, errors, reconnects, who may connect."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

import remote_helpers as H

from stereopatch.remote import describe, is_remote, open_policy, policy_label
from stereopatch.remote.client import RemoteError, RemotePolicy, parse_url


def test_remote_actions_equal_local_ones(server, local_act):
    obs = H.frames(3)
    with open_policy(server.url) as rp:
        assert (rp.chunk, rp.action_dim, rp.state_dim, rp.n_obs_steps) == (10, 4, 4, 1)
        assert (rp.cfg.head, rp.cfg.n_action_steps, rp.cfg.temporal_ensemble) == ("act", 5, 0.01)
        batch = rp.infer(obs)
        one = rp.infer(obs[1])
    ref = local_act.infer(obs)
    assert batch.actions.shape == (3, 10, 4) and one.actions.shape == (10, 4)
    assert np.abs(batch.actions - ref.actions).max() <= 1e-5
    assert np.abs(batch.actions_normalized - ref.actions_normalized).max() <= 1e-5
    assert np.abs(one.actions - ref.actions[1]).max() <= 1e-5
    assert one.timing["total"] >= one.timing["server"] > 0


def test_chunk_executor_over_the_protocol_equals_local(server, local_act):
    """ACT temporal ensembling on the client side: the same actions step for step."""
    from stereopatch.core.executor import ChunkExecutor

    obs = H.frames(6, start=0, step=3)
    with open_policy(server.url) as rp:
        remote = ChunkExecutor(rp)
        local = ChunkExecutor(local_act)
        assert remote.mode == local.mode == "ensemble"
        a = np.stack([remote.step(o) for o in obs])
        b = np.stack([local.step(o) for o in obs])
    assert np.abs(a - b).max() <= 1e-5


def test_attention_through_the_diagnostics_contract(server, local_act):
    from workbench.diagnostics.adapter import as_diagnosable
    from workbench.diagnostics.contract import Capability
    from workbench.diagnostics.engine import analyze_frame, frame_attention

    o = H.frames(1, start=20)[0]
    with open_policy(server.url) as rp:
        d = as_diagnosable(rp)
        assert as_diagnosable(rp) is d
        caps = d.capabilities()
        assert {Capability.ATTENTION, Capability.BATCHED, Capability.DEPTH_INPUT, Capability.LATENCY} <= caps
        assert Capability.SALIENCY not in caps
        assert d.token_layout().counts()["camera_cell"] == 200
        assert d.observation_spec().grid == (10, 20)
        remote = frame_attention(rp, o)
        fa = analyze_frame(rp, o, saliency=False)
        # a missing capability is one line naming it (the native server offers no input saliency)
        with pytest.raises(Exception) as ei:
            analyze_frame(rp, o, saliency=True)
    local = frame_attention(local_act, o)
    assert remote.alpha.shape == local.alpha.shape == (2, 4, 200, 200)
    assert np.abs(remote.alpha - local.alpha).max() <= 1e-5
    assert np.allclose(remote.alpha.sum(-1), 1.0, atol=1e-4)  # every query's weights sum to 1
    assert np.abs(remote.maps(3, 7) - local.maps(3, 7)).max() <= 1e-5
    assert np.abs(fa.actions - local_act.infer(o).actions).max() <= 1e-5
    assert type(ei.value).__name__ == "MissingCapability"
    assert "lacks input saliency" in str(ei.value) and "\n" not in str(ei.value)


def test_batched_predictor_and_profile(server, local_act):
    from workbench.diagnostics.adapter import as_diagnosable
    from workbench.diagnostics.engine import profile_policy

    obs = H.frames(4)
    with open_policy(server.url) as rp:
        An, A = as_diagnosable(rp).predictor()(obs, None)
        budgets = profile_policy(rp, obs[0], reps=2, warmup=0)
    An_l, A_l = as_diagnosable(local_act).predictor()(obs, None)
    assert np.abs(A - A_l).max() <= 1e-5 and np.abs(An - An_l).max() <= 1e-5
    (b,) = budgets
    assert [s.name for s in b.stages] == ["rgb_encoder", "depth_encoder", "fusion", "wrist", "head"]
    assert b.extras["round_trip_p50_ms"] > 0 and all(s.p50_ms >= 0 for s in b.stages)


def test_features_and_describe(server):
    info = describe(server.url)
    assert info["name"] == "stereopatch_act" and info["problems"] == []
    assert (info["head"], info["chunk"], info["state_dim"], info["action_dim"]) == ("act", 10, 4, 4)
    assert info["perception"] == {"variant": "stereopatch", "grid": [10, 20], "image_size": [160, 320]}
    with open_policy(server.url) as rp:
        f = rp.features()
    assert {x.key: x.shape for x in f.inputs} == {"rgb": (160, 320, 3), "depth": (160, 320), "wrist": (64, 64, 3),
                                                   "state": (4,)}
    assert f.stats_mode == "meanstd" and f.stats_problems() == []


def test_server_killed_mid_analysis_one_error_then_reconnect(local_act):
    """The server dies during a long request: that call fails with one RemoteError; once a server
    is back on the port, the next call reconnects (a new hello) and answers."""
    srv = H.start_server(H.ACT)
    o = H.frames(1)[0]
    try:
        rp = open_policy(srv.url)
        got: list[BaseException] = []

        def long_call():
            try:
                rp.profile_stages(o, repeats=100)  # seconds of work on the server
            except BaseException as e:  # noqa: BLE001 - the test inspects it
                got.append(e)

        t = threading.Thread(target=long_call)
        t.start()
        assert H.wait_for(lambda: rp.in_flight == "profile", 10)
        time.sleep(0.5)  # the server is inside the profile now
        srv.kill()
        t.join(30)
        assert not t.is_alive() and len(got) == 1
        e = got[0]
        assert isinstance(e, RemoteError) and e.code == "connection_lost"
        assert str(e).startswith(f"policy server {srv.url}: connection_lost:") and "\n" not in str(e)
        assert not rp.connected
        with pytest.raises(RemoteError) as ei:  # nobody on the port: one clear error, no hang
            rp.infer(o)
        assert ei.value.code == "unreachable"
        srv2 = H.start_server(H.ACT, port=srv.port)
        try:
            out = rp.infer(o)
            assert rp.connected and rp.reconnects == 2
            assert np.abs(out.actions - local_act.infer(o).actions).max() <= 1e-5
        finally:
            rp.close()
            srv2.stop()
    finally:
        srv.stop()


def test_protocol_version_mismatch(server, monkeypatch):
    from stereopatch_policy_server import protocol

    monkeypatch.setattr(protocol, "PROTOCOL_VERSION", protocol.PROTOCOL_VERSION + 1)
    with pytest.raises(RemoteError) as ei:
        RemotePolicy(server.url)
    assert ei.value.code == "version_mismatch"
    assert "protocol 1" in str(ei.value) and "\n" not in str(ei.value)


def test_token_rules(tmp_path):
    srv = H.start_server(H.ACT, token=True, timeout_s=120)
    try:
        assert srv.info["token_file"]  # generated and written to the port's default file
        with open_policy(srv.url) as rp:  # a loopback client finds it there
            assert rp.name == "stereopatch_act"
        bad = tmp_path / "wrong.token"
        bad.write_text("not-the-token-at-all\n")
        with pytest.raises(RemoteError) as ei:
            open_policy(f"{srv.url}?token-file={bad}")
        assert ei.value.code == "unauthorized"
        good = tmp_path / "good.token"
        good.write_text(open(srv.info["token_file"]).read())
        with open_policy(f"{srv.url}/?token-file={good}") as rp:
            assert rp.chunk == 10
    finally:
        srv.stop()


@pytest.mark.parametrize("spec, problem", [
    ("ws://10.1.2.3:8765", "only loopback policy servers are allowed"),
    ("ws://127.0.0.1", "expected ws://HOST:PORT"),
    ("http://127.0.0.1:8765", "expected ws://HOST:PORT"),
    ("ws://127.0.0.1:8765/policy", "nothing but an optional '/'"),
    ("ws://user@127.0.0.1:8765", "nothing but an optional '/'"),
    ("ws://127.0.0.1:8765?token=abc", "unknown query token"),
])
def test_urls_refused_before_connecting(spec, problem):
    with pytest.raises(ValueError, match=problem):
        parse_url(spec)
    with pytest.raises(RemoteError) as ei:
        RemotePolicy(spec)
    assert ei.value.code == "refused" and problem in str(ei.value)


def test_off_loopback_needs_the_allow_list_and_a_token(monkeypatch):
    monkeypatch.delenv("STEREOPATCH_POLICY_TOKEN", raising=False)
    assert parse_url("ws://10.1.2.3:8765", allow=["10.1.2.3:8765"]) == ("ws://10.1.2.3:8765", None)
    with pytest.raises(ValueError, match="not in the allowed policy servers"):
        parse_url("ws://127.0.0.1:8765", allow=["10.1.2.3:8765"])  # with a list, only the listed ones
    with pytest.raises(RemoteError, match="a token is required off loopback"):
        RemotePolicy("ws://10.1.2.3:8765", allow=["10.1.2.3:8765"])  # refused before any connection


def test_spec_helpers():
    assert is_remote("ws://127.0.0.1:1") and is_remote(" WSS://h:1") and not is_remote("sample_data/policies/x")
    assert policy_label("ws://127.0.0.1:8765") == "remote_127.0.0.1_8765"
    assert policy_label(H.ACT) == "stereopatch_act"
