"""Closed-loop chunk execution: the queue pops n_action_steps, temporal ensembling matches a hand-computed
example (weights exp(-k i), i = 0 for the oldest prediction)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from policy_toys import obs_list, tiny_policy

from stereopatch.core.executor import ChunkExecutor, ensemble
from stereopatch.core.types import PolicyOutput


class ScriptedPolicy:
    """Returns chunk ``c[t] = [100 t + j]`` for its t-th call (j = chunk index), A = 1."""

    def __init__(self, chunk=3, temporal_ensemble=None, n_action_steps=2, n_obs_steps=1):
        self.cfg = SimpleNamespace(temporal_ensemble=temporal_ensemble, n_action_steps=n_action_steps)
        self.chunk, self.n_obs_steps = chunk, n_obs_steps
        self.calls = 0
        self.histories = []

    def reset(self):
        pass

    def sample_noise(self, n, generator=None, steps=None):
        return None

    def infer(self, obs, noise=None, steps=None, history=None):
        self.histories.append(history)
        B = len(obs)
        a = np.array([100.0 * self.calls + j for j in range(self.chunk)], dtype=np.float32)
        self.calls += 1
        return PolicyOutput(actions=np.broadcast_to(a[None, :, None], (B, self.chunk, 1)).copy())


def test_temporal_ensembling_matches_hand_computed_weights():
    k = 0.5
    ex = ChunkExecutor(ScriptedPolicy(chunk=3), mode="ensemble", k=k)
    o = obs_list(1)[0]
    got = [float(ex.step(o)[0]) for _ in range(4)]
    w0, w1, w2 = 1.0, math.exp(-k), math.exp(-2 * k)
    # t=0: only chunk 0 -> c0[0] = 0
    # t=1: c0[1] = 1 (oldest, weight 1), c1[0] = 100 (weight e^-k)
    # t=2: c0[2] = 2, c1[1] = 101, c2[0] = 200
    # t=3: chunk 0 has run out: c1[2] = 102 (oldest), c2[1] = 201, c3[0] = 300
    want = [0.0,
            (w0 * 1 + w1 * 100) / (w0 + w1),
            (w0 * 2 + w1 * 101 + w2 * 200) / (w0 + w1 + w2),
            (w0 * 102 + w1 * 201 + w2 * 300) / (w0 + w1 + w2)]
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert ex.replanned


def test_ensemble_helper_and_k_zero_is_a_plain_mean():
    preds = [np.array([[1.0, 2.0]]), np.array([[3.0, 6.0]])]
    np.testing.assert_allclose(ensemble(preds, 0.0), [[2.0, 4.0]])
    np.testing.assert_allclose(ensemble(preds, 0.01), [[(1 + 3 * math.exp(-0.01)) / (1 + math.exp(-0.01)),
                                                        (2 + 6 * math.exp(-0.01)) / (1 + math.exp(-0.01))]], rtol=1e-6)


def test_queue_pops_n_action_steps_then_replans():
    pol = ScriptedPolicy(chunk=3, n_action_steps=2)
    ex = ChunkExecutor(pol)  # temporal_ensemble None -> queue
    assert ex.mode == "queue"
    o = obs_list(1)[0]
    got = [float(ex.step(o)[0]) for _ in range(5)]
    assert got == [0.0, 1.0, 100.0, 101.0, 200.0]
    assert pol.calls == 3
    ex.reset()
    assert float(ex.step(o)[0]) == 300.0  # a new chunk after reset


def test_executor_batches_and_passes_history():
    pol = ScriptedPolicy(chunk=3, n_action_steps=1, n_obs_steps=3)
    ex = ChunkExecutor(pol, mode="queue")
    obs = obs_list(2)
    a = ex.step(obs)
    assert a.shape == (2, 1)
    ex.step(obs)
    ex.step(obs)
    assert [len(h) for h in pol.histories] == [0, 1, 2]


@pytest.mark.parametrize("head", ["act", "dp"])
def test_executor_runs_a_real_tiny_policy(head):
    p = tiny_policy(head)
    ex = ChunkExecutor(p, seed=0)
    obs = obs_list(6, seed=3)
    acts = np.stack([ex.step(o) for o in obs])
    assert acts.shape == (6, p.action_dim) and np.isfinite(acts).all()
    assert ex.mode == ("ensemble" if head == "act" else "queue")
    ex2 = ChunkExecutor(p, seed=0)  # same seed: the same rollout actions
    np.testing.assert_allclose(np.stack([ex2.step(o) for o in obs]), acts, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="mode"):
        ChunkExecutor(p, mode="bogus")
