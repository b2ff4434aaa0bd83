"""The safety filter on crafted actions, the latched e-stop."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from workbench.rollout.safety import EStop, SafetyConfig, SafetyFilter
from rollout_helpers import fake_spec

# fake_spec: action bounds x [-0.3, 0.25], y [-0.15, 0.15], z [0.01, 0.25], gripper [0, 1];
# workspace box x [-0.2, 0.2], y [-0.1, 0.1], z [0.02, 0.2]


def rules(ivs):
    return {v.rule: v.dims for v in ivs}


def test_inside_everything_passes_unchanged():
    f = SafetyFilter(fake_spec(), SafetyConfig(max_step_m=1.0))
    a = np.array([0.05, -0.02, 0.1, 0.7], np.float32)
    out, ivs = f.filter(a)
    assert ivs == [] and np.array_equal(out, a)


def test_bounds_then_workspace_clip():
    f = SafetyFilter(fake_spec(), SafetyConfig(max_step_m=10.0))
    out, ivs = f.filter(np.array([0.5, -0.5, 0.15, 3.0]))
    # x beyond both the bound (0.25) and the box (0.2): the box wins; y likewise; gripper to its bound
    assert np.allclose(out, [0.2, -0.1, 0.15, 1.0])
    assert rules(ivs) == {"bounds": [0, 1, 3], "workspace": [0, 1]}
    f.reset()
    out, ivs = f.filter(np.array([0.22, 0.0, 0.005, -1.0]))
    assert np.allclose(out, [0.2, 0.0, 0.02, 0.0])
    assert rules(ivs) == {"bounds": [2, 3], "workspace": [0, 2]}


def test_max_delta_from_state_then_from_last_action():
    f = SafetyFilter(fake_spec(), SafetyConfig(max_step_m=0.01))
    f.reset(state=np.array([0.0, 0.0, 0.1, 0.09]))  # x y z measured; gripper has no state counterpart
    out, ivs = f.filter(np.array([0.1, -0.005, 0.1, 1.0]))
    assert np.allclose(out, [0.01, -0.005, 0.1, 1.0]) and rules(ivs) == {"max_delta": [0]}
    out, ivs = f.filter(np.array([0.1, -0.1, 0.1, 0.0]))  # the gripper is not rate limited by default
    assert np.allclose(out, [0.02, -0.015, 0.1, 0.0]) and rules(ivs) == {"max_delta": [0, 1]}
    custom = SafetyFilter(fake_spec(), SafetyConfig(max_delta=np.array([1, 1, 1, 0.25])))
    custom.filter(np.array([0, 0, 0.1, 0.0]))
    out, _ = custom.filter(np.array([0, 0, 0.1, 1.0]))
    assert out[3] == pytest.approx(0.25)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_action_is_a_hold(bad):
    f = SafetyFilter(fake_spec())
    out, ivs = f.filter(np.array([0.0, bad, 0.1, 0.0]))
    assert out is None and rules(ivs) == {"non_finite": [1]}


def test_wrong_size_and_bad_config_raise():
    f = SafetyFilter(fake_spec())
    with pytest.raises(ValueError, match="expected 4"):
        f.filter(np.zeros(3))
    with pytest.raises(ValueError):
        SafetyFilter(fake_spec(), SafetyConfig(action_low=np.ones(4), action_high=np.zeros(4)))
    with pytest.raises(ValueError):
        SafetyFilter(fake_spec(), SafetyConfig(max_delta=np.zeros(4)))


def test_estop_latches_until_cleared_and_calls_back_once():
    e = EStop()
    calls = []
    e.on_trigger(lambda src: calls.append((src, threading.current_thread().name)))
    t = e.trigger("ui")
    e.trigger("api")  # already latched: keeps the first source, no second callback
    assert e.is_set and e.source == "ui" and e.t_trigger == t and calls == [("ui", threading.current_thread().name)]
    assert e.is_set  # nothing clears it implicitly
    e.clear()
    assert not e.is_set and e.source is None
    e.trigger("key")
    assert e.is_set and e.count == 2 and len(calls) == 2
