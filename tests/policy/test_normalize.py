"""Normalisation from dataset statistics: both schemes, degenerate dimensions, JSON round trip."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stereopatch.core.normalize import NormStats, Normalizer, resolve_mode


def test_minmax_maps_the_range_to_plus_minus_one_and_back():
    rng = np.random.default_rng(0)
    a = rng.uniform([-2.0, 0.0, 5.0], [1.0, 10.0, 5.0], (200, 3))  # the last dim is constant
    st = NormStats.from_arrays(rng.normal(size=(200, 2)), a)
    n = Normalizer(st, "minmax")
    x = torch.tensor(a, dtype=torch.float32)
    y = n.normalize_action(x)
    assert float(y[:, :2].min()) == pytest.approx(-1, abs=1e-5) and float(y[:, :2].max()) == pytest.approx(1, abs=1e-5)
    assert float(y[:, 2].abs().max()) < 1e-5  # constant dimension -> 0, no blow-up
    torch.testing.assert_close(n.unnormalize_action(y), x, atol=1e-4, rtol=1e-5)


def test_meanstd_standardises_with_a_floor_on_std():
    rng = np.random.default_rng(1)
    a = np.stack([rng.normal(3.0, 2.0, 500), np.full(500, 1.0)], 1)
    n = Normalizer(NormStats.from_arrays(a[:, :1], a), "meanstd")
    y = n.normalize_action(torch.tensor(a, dtype=torch.float32))
    assert float(y[:, 0].mean()) == pytest.approx(0, abs=1e-4) and float(y[:, 0].std()) == pytest.approx(1, abs=1e-2)
    assert torch.isfinite(y).all() and float(y[:, 1].abs().max()) < 1e-4


def test_stats_json_round_trip_and_errors(tmp_path):
    st = NormStats.from_arrays(np.arange(12.0).reshape(4, 3), np.ones((2, 5, 2)))
    assert st.n_samples == 4 and st.action.dim == 2
    st.save(tmp_path / "stats.json")
    assert NormStats.load(tmp_path / "stats.json") == st
    with pytest.raises(ValueError, match="schema"):
        NormStats.from_dict({"schema": 7, "state": {}, "action": {}})
    with pytest.raises(ValueError, match="NaN"):
        NormStats.from_arrays(np.array([[np.nan]]), np.zeros((1, 1)))
    assert resolve_mode("auto", "act") == "meanstd" and resolve_mode("auto", "dp") == "minmax"
    with pytest.raises(ValueError):
        resolve_mode("zscore", "act")


def _stats_dict(**action):
    st = NormStats.from_arrays(np.arange(12.0).reshape(4, 3), np.array([[0.0, 2.0], [1.0, 2.0], [3.0, 2.0]]))
    d = st.to_dict()
    d["action"].update(action)
    return d


def test_constant_dimensions_have_std_zero_and_nothing_else_may():
    st = NormStats.from_dict(_stats_dict())  # action dim 1 never varies: min == max, std 0
    assert st.action.std[1] == 0.0
    StatsError = ValueError  # stereopatch.core.normalize.StatsError (checked below)
    cases = {
        "action.std[0]: std is 0 but min 0.0 < max 3.0: only a constant dimension": dict(std=[0.0, 0.0]),
        r"action.std[0]: a standard deviation must be >= 0, got -1.0": dict(std=[-1.0, 0.0]),
        "action.std[1]: std is 0.5 but min == max == 2.0: a constant dimension has std 0": dict(std=[1.0, 0.5]),
        "action.std[0]: must be finite, got inf": dict(std=[float("inf"), 0.0]),
        "action.mean[0]: must be finite, got nan": dict(mean=[float("nan"), 2.0]),
        "action.min[0]: min 4.0 is above max 3.0": dict(min=[4.0, 2.0]),
        "action.mean[0]: mean 9.0 lies outside [min, max] = [0.0, 3.0]": dict(mean=[9.0, 2.0]),
        "action.std[1]: expected a number, got 'x' (a string)": dict(std=[1.0, "x"]),
        "action: mean/std/min/max must have one length": dict(std=[1.0]),
    }
    for msg, edit in cases.items():
        with pytest.raises(StatsError) as ei:
            NormStats.from_dict(_stats_dict(**edit))
        assert str(ei.value).startswith(msg), (msg, str(ei.value))
    for n, msg in ((float("inf"), "n_samples: expected an integer, got inf"), (-1, "n_samples: must be >= 0, got -1"),
                   (True, "n_samples: expected an integer, got True")):
        with pytest.raises(StatsError, match=f"^{msg}"):
            NormStats.from_dict({**_stats_dict(), "n_samples": n})
    with pytest.raises(StatsError, match=r"^state: missing 'std', 'min', 'max'"):
        NormStats.from_dict({**_stats_dict(), "state": {"mean": [0.0]}})
    with pytest.raises(StatsError, match="std"):  # built in code: validated the same way
        NormStats(st.state, st.action.__class__((0.0,), (-1.0,), (0.0,), (0.0,)))
    from stereopatch.core.normalize import StatsError as SE

    with pytest.raises(SE):
        NormStats.from_dict(_stats_dict(std=[-1.0, 0.0]))
    assert st.action.constant == (False, True)
