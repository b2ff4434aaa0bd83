"""``workbench serve --head-backend auto|aten|onednn`` and ``Session(head_backend=...)``: every policy the
session loads runs its fusion and ACT head linear layers on the chosen backend (the frame change's
actions and attention equal ``aten``'s within 1e-5); ``auto``, serve's default, puts an ACT policy on
the CPU on ``onednn`` and keeps a Diffusion Policy on ``aten`` without a word; ``/api/health`` and the
startup output say what was resolved; a bad name and a Diffusion Policy named with ``--policy`` under
``onednn`` are refused in one line before anything starts (exit 2)."""

import time
from pathlib import Path

import numpy as np
import pytest

from stereopatch.core.linear import onednn_available
from workbench.backends import describe_head_backend, resolve_head_backend
from workbench.cli import main
from workbench.session import Session

EID = "stack_extract:ep1"
TOL = 1e-5
SAMPLE = Path(__file__).resolve().parents[2] / "sample_data"
DP = str(SAMPLE / "policies" / "stereopatch_dp")
ACT = str(SAMPLE / "policies" / "stereopatch_act")
EPISODE = SAMPLE / "episodes" / "stack_extract" / "episode_000000"
pytestmark = pytest.mark.skipif(not onednn_available(), reason="this torch has no oneDNN")


def _session(app_data, **kw) -> Session:
    pols = [app_data["policies"] / n for n in ("tiny_sp", "tiny_mlp")]
    return Session(pols, [app_data["stack"]], data_roots=[app_data["root"]], **kw)


def test_session_backend_reaches_every_policy_and_keeps_the_numbers(app_data):
    ref, one = _session(app_data), _session(app_data, head_backend="onednn")
    for name in ("tiny_sp", "tiny_mlp"):
        p = one.policy(name)
        assert p.head_backend == "onednn" and p.fusion_backend == "onednn" and p.head.linear_backend == "onednn"
        assert ref.policy(name).head_backend == "aten" and ref.policy(name).fusion_backend == "aten"
    assert one.policy("tiny_sp").perception.fusion.linear_backend == "onednn"
    for t in (0, 2):
        a, b = one.prediction("tiny_sp", EID, t), ref.prediction("tiny_sp", EID, t)
        np.testing.assert_allclose(a.actions_normalized, b.actions_normalized, rtol=0, atol=TOL)
        np.testing.assert_allclose(a.attention.maps(1, 3), b.attention.maps(1, 3), rtol=0, atol=TOL)
    full = one.analysis("tiny_sp", EID, 2)  # saliency (autograd) keeps F.linear; its actions are the same
    np.testing.assert_allclose(full.actions, ref.prediction("tiny_sp", EID, 2).actions, rtol=0, atol=TOL)


def test_session_keeps_a_dp_head_on_aten_and_its_fusion_follows():
    s = Session([DP], [], head_backend="onednn")
    p = s.policy("stereopatch_dp")
    assert p.head_backend == "aten" and p.fusion_backend == "onednn"


@pytest.mark.parametrize("args,msg", [
    (["--head-backend", "mkl"], "workbench serve: --head-backend must be auto, aten or onednn (got 'mkl')"),
    (["--head-backend", "onednn", "--policy", DP],
     f"workbench serve: --head-backend onednn: policy {DP!r}: head backend 'onednn' is for ACT heads; "
     "this policy's head is 'dp' (known: aten)"),
])
def test_serve_refuses_in_one_line(capsys, args, msg):
    assert main(["serve", *args, "--port", "0", "--viewer-port", "0"]) == 2
    err = capsys.readouterr().err
    assert msg in err and len(err.strip().splitlines()) == 1


def test_auto_resolves_by_head_and_device():
    assert resolve_head_backend("auto", "act", "cpu") == "onednn"  # this torch's oneDNN works (module skip)
    assert resolve_head_backend("auto", "dp", "cpu") == "aten"
    assert resolve_head_backend("auto", "act", "cuda:0") == "aten" and resolve_head_backend("auto", "act", "mps") == "aten"
    for b in ("aten", "onednn"):  # named: as given, for any head (the session's strict=False keeps a DP head aten)
        assert resolve_head_backend(b, "act", "cpu") == b and resolve_head_backend(b, "dp", "cpu") == b
    with pytest.raises(ValueError, match="unknown head backend 'mkl'; known: auto, aten, onednn"):
        resolve_head_backend("mkl", "act")
    assert describe_head_backend("auto", "cpu").startswith("auto: onednn for ACT policies")
    assert describe_head_backend("auto", "cuda:0") == "auto: aten (a cuda device)"


def _sample_session(backend: str, pols=(ACT,)) -> Session:
    return Session(list(pols), [EPISODE], head_backend=backend)


def test_auto_puts_a_sample_act_policy_on_onednn_with_the_aten_numbers():
    auto, ref = _sample_session("auto"), _sample_session("aten")
    (eid,) = auto.episode_ids()
    p, q = auto.policy("stereopatch_act"), ref.policy("stereopatch_act")
    assert (p.head_backend, p.fusion_backend) == ("onednn", "onednn")
    assert (q.head_backend, q.fusion_backend) == ("aten", "aten")
    for t in (0, 3):  # the viewer's frame change: Session.prediction (forward with attention capture)
        a, b = auto.prediction("stereopatch_act", eid, t), ref.prediction("stereopatch_act", eid, t)
        np.testing.assert_allclose(a.actions, b.actions, rtol=0, atol=TOL)
        np.testing.assert_allclose(a.actions_normalized, b.actions_normalized, rtol=0, atol=TOL)
        np.testing.assert_allclose(a.attention.maps(2, 5), b.attention.maps(2, 5), rtol=0, atol=TOL)


def test_auto_keeps_a_dp_policy_on_aten_head_and_fusion():
    p = _sample_session("auto", (DP,)).policy("stereopatch_dp")
    assert (p.head_backend, p.fusion_backend) == ("aten", "aten")


def _health_backend(s, name: str) -> dict:
    import httpx

    end = time.monotonic() + 120
    while time.monotonic() < end:  # a request or --warm (the first policy, in the background) loads it
        h = httpx.get(s.api + "/api/health", timeout=30).json()["head_backend"]
        if name in h["policies"]:
            return h
        time.sleep(0.5)
    raise AssertionError(f"{name} did not load: {h}")


@pytest.mark.slow
def test_serve_defaults_to_auto_and_reports_it(tmp_path):
    import httpx
    from servers import Served

    args = ["--policy", ACT, str(SAMPLE / "policies" / "patch_mlp_act"), "--episodes", str(EPISODE),
            "--data-root", str(SAMPLE)]
    with Served(args, quiet=False) as d, Served([*args, "--head-backend", "aten"]) as a:
        assert d.info["head_backend"] == {"requested": "auto", "act": "onednn"}
        assert a.info["head_backend"] == {"requested": "aten", "act": "aten"}
        assert any(ln.startswith("  head backend        auto: onednn for ACT policies") for ln in d.lines)
        assert not any("warning" in ln.lower() for ln in d.lines)
        eid = httpx.get(d.api + "/api/episodes", timeout=30).json()["episodes"][0]["id"]
        for t in (1, 4):  # the frame analysis each server answers: the same numbers within 1e-5
            url = f"/api/episodes/{eid}/frames/{t}"
            pd, pa = (httpx.get(s.api + url, params={"policy": "stereopatch_act"}, timeout=120).json()["prediction"]
                      for s in (d, a))
            np.testing.assert_allclose(pd["actions"], pa["actions"], rtol=0, atol=TOL)
            body = {"policy": "stereopatch_act", "episode": eid, "frame": t, "maps": True}
            md, ma = (httpx.post(s.api + "/api/diagnostics/attention", json=body, timeout=120).json() for s in (d, a))
            np.testing.assert_allclose(np.asarray(md["maps"], float), np.asarray(ma["maps"], float), rtol=0, atol=TOL)
        hd, ha = _health_backend(d, "stereopatch_act"), _health_backend(a, "stereopatch_act")  # loaded by now
        assert hd["requested"] == "auto" and hd["policies"]["stereopatch_act"] == {"head": "onednn", "fusion": "onednn"}
        assert ha["policies"]["stereopatch_act"] == {"head": "aten", "fusion": "aten"}


@pytest.mark.slow
def test_serve_auto_keeps_a_named_dp_policy_without_a_warning():
    from servers import Served

    with Served(["--policy", DP, "--episodes", str(EPISODE), "--data-root", str(SAMPLE)], quiet=False) as s:
        assert s.info["head_backend"]["requested"] == "auto"
        assert _health_backend(s, "stereopatch_dp")["policies"]["stereopatch_dp"] == {"head": "aten", "fusion": "aten"}
        assert not any("warning" in ln.lower() for ln in s.lines)
