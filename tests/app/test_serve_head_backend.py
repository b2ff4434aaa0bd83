"""``workbench serve --head-backend aten|onednn`` and ``Session(head_backend=...)``: every policy the
session loads runs its fusion and ACT head linear layers on the chosen backend (the frame change's
actions and attention equal ``aten``'s within 1e-5); a bad name and a Diffusion Policy named with
``--policy`` are refused in one line before anything starts (exit 2)."""

from pathlib import Path

import numpy as np
import pytest

from stereopatch.core.linear import onednn_available
from workbench.cli import main
from workbench.session import Session

EID = "stack_extract:ep1"
TOL = 1e-5
DP = str(Path(__file__).resolve().parents[2] / "sample_data" / "policies" / "stereopatch_dp")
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
    (["--head-backend", "mkl"], "workbench serve: --head-backend must be aten or onednn (got 'mkl')"),
    (["--head-backend", "onednn", "--policy", DP],
     f"workbench serve: --head-backend onednn: policy {DP!r}: head backend 'onednn' is for ACT heads; "
     "this policy's head is 'dp' (known: aten)"),
])
def test_serve_refuses_in_one_line(capsys, args, msg):
    assert main(["serve", *args, "--port", "0", "--viewer-port", "0"]) == 2
    err = capsys.readouterr().err
    assert msg in err and len(err.strip().splitlines()) == 1
