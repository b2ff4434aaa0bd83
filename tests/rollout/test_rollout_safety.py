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


def test_a_tiny_clip_is_minor_and_an_overshoot_an_intervention():
    from workbench.rollout.safety import CLIP_TOLERANCE

    f = SafetyFilter(fake_spec(), SafetyConfig(max_step_m=10.0))
    # the gripper's range is [0, 1]: a -0.003 command is clamped to 0, a minor clip (0.003 <= 0.01)
    r = f.check(np.array([0.0, 0.0, 0.1, -0.003]))
    assert r.action[3] == 0.0 and r.interventions == [] and rules(r.minor) == {"bounds": [3]}
    out, ivs = f.filter(np.array([0.0, 0.0, 0.1, -0.003]))  # filter() lists interventions only
    assert out[3] == 0.0 and ivs == []
    # 0.5 beyond the top of the range is an intervention
    r = f.check(np.array([0.0, 0.0, 0.1, 1.5]))
    assert r.action[3] == 1.0 and rules(r.interventions) == {"bounds": [3]} and r.minor == []
    # the tolerance is a fraction of each dim's range: z in [0.01, 0.25] -> 0.0024
    assert np.allclose(f.tol, CLIP_TOLERANCE * np.array([0.55, 0.30, 0.24, 1.0]))
    r = f.check(np.array([0.0, 0.0, 0.0078, 1.0]))  # 0.0022 under z's bound: minor ...
    assert rules(r.interventions) == {"workspace": [2]} and rules(r.minor) == {"bounds": [2]}
    # ... and the workspace box (z side 0.18 -> 0.0018) then moves it by 0.01: an intervention
    assert np.isclose(r.action[2], 0.02)
    # one action, one dim far out and one just out: each reported where it belongs
    r = f.check(np.array([0.0, 0.2, 0.1, -0.004]))
    assert rules(r.interventions) == {"bounds": [1], "workspace": [1]} and rules(r.minor) == {"bounds": [3]}
    # workspace alone: x box [-0.2, 0.2] -> tolerance 0.004
    r = f.check(np.array([0.203, 0.0, 0.1, 0.5]))
    assert np.isclose(r.action[0], 0.2) and r.interventions == [] and rules(r.minor) == {"workspace": [0]}
    r = f.check(np.array([0.21, 0.0, 0.1, 0.5]))
    assert rules(r.interventions) == {"workspace": [0]} and r.minor == []


def test_clip_tolerance_can_be_off_or_absolute():
    strict = SafetyFilter(fake_spec(), SafetyConfig(max_step_m=10.0, clip_tolerance=0.0))
    r = strict.check(np.array([0.0, 0.0, 0.1, -0.003]))
    assert rules(r.interventions) == {"bounds": [3]} and r.minor == []
    absolute = SafetyFilter(fake_spec(), SafetyConfig(max_step_m=10.0, clip_tolerance_abs=np.array([0, 0, 0, 0.1])))
    r = absolute.check(np.array([0.0, 0.0, 0.1, 1.08]))
    assert r.action[3] == 1.0 and r.interventions == [] and rules(r.minor) == {"bounds": [3]}
    r = absolute.check(np.array([0.2005, 0.0, 0.1, 0.5]))  # x has no tolerance here
    assert rules(r.interventions) == {"workspace": [0]}
    assert SafetyConfig(clip_tolerance=0.02).to_dict()["clip_tolerance"] == 0.02
    with pytest.raises(ValueError, match="clip_tolerance"):
        SafetyFilter(fake_spec(), SafetyConfig(clip_tolerance=-0.1))
    with pytest.raises(ValueError, match="clip_tolerance_abs"):
        SafetyFilter(fake_spec(), SafetyConfig(clip_tolerance_abs=np.array([0, 0, -1, 0])))


def test_estop_is_one_state_machine_with_source_reason_and_time():
    import time

    e = EStop()
    assert e.TRANSITIONS == {("clear", "latch"): "latched", ("latched", "latch"): "latched",
                             ("latched", "clear"): "clear", ("clear", "clear"): "clear"}
    st = e.state()
    assert st["state"] == "clear" and not st["latched"] and st["text"] == "e-stop clear" and st["count"] == 0
    assert e.clear("api") is False and e.state()["cleared_by"] is None  # nothing to clear: nothing happens
    before = time.time() * 1e3
    e.trigger("viewer", "the cup tipped over")
    e.trigger("api", "second press")  # latched already: the first source, reason and time stay
    st = e.state()
    assert st["state"] == "latched" and st["source"] == "viewer" and st["reason"] == "the cup tipped over"
    # latched_at_ms is rounded to 0.1 ms, so it may fall up to 0.05 ms either side of the clock readings
    assert before - 0.05 <= st["latched_at_ms"] <= time.time() * 1e3 + 0.05 and st["count"] == 1
    hhmmss = time.strftime("%H:%M:%S", time.localtime(st["latched_at_ms"] / 1e3))
    assert st["text"] == f"E-STOP LATCHED (viewer) at {hhmmss}: the cup tipped over"
    assert e.clear("cli") is True
    st = e.state()
    assert (st["state"], st["source"], st["reason"], st["latched_at_ms"], st["cleared_by"]) == (
        "clear", None, None, None, "cli")
    assert st["cleared_at_ms"] is not None
    for bad in ("", "Viewer", "a b", "x" * 41):
        with pytest.raises(ValueError, match="e-stop source"):
            e.trigger(bad)
    assert not e.is_set  # a refused trigger latched nothing


def test_estop_callbacks_can_be_removed():
    e = EStop()
    got = []

    def fn(src):
        got.append(src)

    e.on_trigger(fn)
    e.trigger("api")
    e.clear()
    e.off(fn)
    e.trigger("cli")
    assert got == ["api"] and e.is_set
