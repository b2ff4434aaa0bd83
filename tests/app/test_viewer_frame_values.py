"""What a viewer frame change shows (``Session.prediction``, read by every panel on screen) equals the
unoptimised frame analysis (the fusion's capture path, every attention weight kept) within 1e-5:
actions, the attention maps, statistics and attended points of the selected patch, and the whole
weights when a panel asks for them; the head's bfloat16 opt-in of ``workbench serve``
(``--head-precision bfloat16``, ``Session(head_precision=...)``) changes the actions within its bound
and nothing else, and a precision it does not know is refused in one line."""

import numpy as np
import pytest

from workbench.cli import main
from workbench.diagnostics.stereopatch_paths import stereopatch_analyze
from workbench.session import Session

EID = "stack_extract:ep1"
TOL = 1e-5


def _session(app_data, **kw) -> Session:
    return Session([app_data["policies"] / "tiny_sp"], [app_data["stack"]], data_roots=[app_data["root"]], **kw)


def _unoptimised(s: Session, t: int):
    pol = s.policy("tiny_sp")
    return stereopatch_analyze(pol, s.observation(EID, t), saliency=False, rows=False)


def test_a_frame_change_shows_the_unoptimised_values(app_data):
    s = _session(app_data)
    for t in (0, 2):
        shown = s.prediction("tiny_sp", EID, t)
        ref = _unoptimised(s, t)
        np.testing.assert_allclose(shown.actions, ref.actions, rtol=0, atol=TOL)
        np.testing.assert_allclose(shown.actions_normalized, ref.actions_normalized, rtol=0, atol=TOL)
        a, b = shown.attention, ref.attention
        assert not a.computed  # a frame change computes the shown patch's rows, not every weight
        for r, c in ((1, 3), (0, 7)):
            np.testing.assert_allclose(a.maps(r, c), b.maps(r, c), rtol=0, atol=TOL)
            for x, y in zip(a.head_stats(r, c), b.head_stats(r, c)):
                assert x.entropy == pytest.approx(y.entropy, abs=TOL)
                assert x.mean_distance == pytest.approx(y.mean_distance, abs=TOL)
            pa, pb = a.points(r, c, block=0), b.points(r, c, block=0)
            np.testing.assert_array_equal(pa.cells, pb.cells)
            np.testing.assert_allclose(pa.weights, pb.weights, rtol=0, atol=TOL)
        np.testing.assert_allclose(a.alpha, b.alpha, rtol=0, atol=TOL)
    # the full analysis (saliency read by a panel) keeps the prediction's actions and attention
    full = s.analysis("tiny_sp", EID, 2)
    np.testing.assert_allclose(full.actions, s.prediction("tiny_sp", EID, 2).actions, rtol=0, atol=TOL)
    np.testing.assert_allclose(full.attention.alpha, _unoptimised(s, 2).attention.alpha, rtol=0, atol=TOL)


def test_head_bfloat16_opt_in_changes_the_actions_within_bound_only(app_data):
    ref, low = _session(app_data), _session(app_data, head_precision="bfloat16")
    assert ref.policy("tiny_sp").head_precision == "float32"
    assert low.policy("tiny_sp").head_precision == "bfloat16"
    a, b = low.prediction("tiny_sp", EID, 1), ref.prediction("tiny_sp", EID, 1)
    rel = np.linalg.norm(a.actions_normalized - b.actions_normalized) / np.linalg.norm(b.actions_normalized)
    assert 0 < rel < 0.03
    np.testing.assert_array_equal(a.attention.maps(2, 2), b.attention.maps(2, 2))
    full = low.analysis("tiny_sp", EID, 1)  # the saliency's pass is float32
    np.testing.assert_allclose(full.actions, b.actions, rtol=0, atol=TOL)


def test_serve_refuses_an_unknown_head_precision(capsys):
    assert main(["serve", "--head-precision", "float16", "--port", "0", "--viewer-port", "0"]) == 2
    err = capsys.readouterr().err
    assert "--head-precision must be float32 or bfloat16 (got 'float16')" in err
