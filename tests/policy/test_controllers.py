"""One controller protocol for evaluation and live rollouts (stereopatch/evaluation/controllers.py)."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from stereopatch.evaluation import controllers as C

ROOT = Path(__file__).resolve().parents[2]
POLICY = ROOT / "sample_data" / "policies" / "stereopatch_act"


def test_evaluation_and_the_workbench_share_the_factory_and_classes():
    import stereopatch.evaluation.evaluate as E
    import workbench.rollout.controllers as W

    assert E.make_controller is C.make_controller and E.Controller is C.Controller
    assert W.PolicyController is C.PolicyController and W.ExpertController is C.ExpertController
    assert W.Decision is C.Decision


def test_policy_controller_checks_sizes_and_reports_its_decision():
    from stereopatch.checkpoint.store import load_policy

    pol = load_policy(POLICY)
    ctrl = C.PolicyController(pol, name="sp")
    wrong = SimpleNamespace(action_dim=pol.action_dim + 1, state_dim=pol.state_dim, action_names=["x"],
                            state_names=["y"])
    with pytest.raises(ValueError, match=f"policy sp has action_dim {pol.action_dim}"):
        ctrl.check(wrong)


def test_expert_controller_refuses_an_unknown_task_and_a_blind_env():
    env = SimpleNamespace(spec=SimpleNamespace(task="juggling"))
    with pytest.raises(ValueError, match="no scripted expert for task 'juggling'; known: "):
        C.ExpertController(env)
    env = SimpleNamespace(spec=SimpleNamespace(task="stack_extract"))
    with pytest.raises(ValueError, match="needs the simulator's state"):
        C.ExpertController(env)


def test_the_expert_through_the_protocol_passes_the_step_info_in_evaluation():
    from stereopatch.envs import make_env
    from stereopatch.evaluation.evaluate import run_episode

    env = make_env("stack_extract")
    try:
        ctrl = C.make_controller("expert", env)
        seen = []
        inner = ctrl.expert.act
        ctrl.expert.act = lambda obs, info=None: seen.append(info) or inner(obs, info)
        r = run_episode(env, ctrl, seed=3)
        assert r.steps == len(seen) and seen[0] is None and all(i is not None for i in seen[1:])
        assert isinstance(ctrl.last, C.Decision) and ctrl.last.chunk is None and ctrl.chunk_shape is None
        assert np.isfinite(ctrl.last.action).all()
    finally:
        env.close()
