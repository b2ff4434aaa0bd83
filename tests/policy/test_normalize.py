"""Normalisation from dataset statistics: both schemes, degenerate dimensions, JSON round trip."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stereopatch.normalize import NormStats, Normalizer, resolve_mode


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
