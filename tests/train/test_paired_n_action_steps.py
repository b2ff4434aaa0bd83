"""Chunk reuse in closed-loop probes (``workbench closed-loop-probe --n-action-steps N``, as
``stereopatch eval``): both arms infer once every N steps, N is recorded in both arms' results files
and the summary, a resume with another N is refused, and bad values are refused as eval refuses them.
The bundled ``patch_mlp_act`` (chunk 10) on 12-step episodes. Counts within one run only (no
closed-loop trajectory compared across kernels)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest

from stereopatch.evaluation.evaluate import SerialExecutor
from stereopatch.evaluation.paired import (ProbeError, ProbeRunner, arm_paths, build_paired, format_summary,
                                           run_paired)
from stereopatch.evaluation.results import ResultsFileError, read_results

ROOT = Path(__file__).resolve().parents[2]
POLICY = str(ROOT / "sample_data" / "policies" / "patch_mlp_act")
STEPS = 12  # the episodes' step limit (a timeout: every episode runs all of them)


class CountingRunner(ProbeRunner):
    """The probe's own runner, with the policy's real inferences counted per episode (in ``extras``)."""

    def run(self, i):
        pol, calls = self.ctrl.policy, [0]
        inner = pol.infer

        def counted(*a, **k):
            calls[0] += 1
            return inner(*a, **k)

        pol.infer = counted
        try:
            r = super().run(i)
        finally:
            del pol.infer
        r.extras["inferences"] = calls[0]
        return r


def _paired(n):
    p = build_paired(POLICY, "stack_extract", "depth-edit", 1, 100000, n_action_steps=n)
    return dataclasses.replace(p, env_kw={"max_steps": STEPS})


def test_both_arms_infer_once_every_n_steps_and_record_n(tmp_path):
    out = tmp_path / "probe.json"
    s = run_paired(_paired(4), out, executor=SerialExecutor(CountingRunner), fsync=False)
    assert s["n_action_steps"] == 4 and "4 actions per inference" in format_summary(s)
    for arm, path in arm_paths(out).items():
        rf = read_results(path)
        assert rf.campaign["n_action_steps"] == 4 and rf.campaign["probe"]["arm"] == arm
        (r,) = rf.episodes
        assert r.steps == STEPS and r.extras["inferences"] == math.ceil(STEPS / 4)
    # a resume with another N is refused before anything runs, naming the difference
    with pytest.raises(ResultsFileError, match="n_action_steps: the file has 4, this campaign 6"):
        run_paired(_paired(6), out, resume=True, executor=SerialExecutor(CountingRunner), fsync=False)
    # without N the policy's own execution (temporal ensembling): an inference every step, no N recorded
    plain = tmp_path / "plain.json"
    s = run_paired(_paired(None), plain, executor=SerialExecutor(CountingRunner), fsync=False)
    assert s["n_action_steps"] is None
    rc = read_results(arm_paths(plain)["control"])
    assert "n_action_steps" not in rc.campaign and rc.episodes[0].extras["inferences"] == STEPS


@pytest.mark.parametrize("policy, n, message", [
    (POLICY, 11, "--n-action-steps must be in 1..10 (the policy's chunk length is 10), got 11"),
    (POLICY, 0, "--n-action-steps must be in >= 1, got 0"),
    ("expert", 2, "--n-action-steps is for a policy: the scripted expert predicts no chunks"),
])
def test_bad_n_is_refused_as_eval_refuses_it(tmp_path, capsys, policy, n, message):
    from workbench.cli import main

    with pytest.raises(ProbeError) as e:
        build_paired(policy, "stack_extract", "depth-edit", 1, 100000, n_action_steps=n)
    assert str(e.value) == message
    rc = main(["closed-loop-probe", "--policy", policy, "--episodes", "1", "--n-action-steps", str(n),
               "--out", str(tmp_path / "p.json"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.strip() == f"workbench closed-loop-probe: {message}"
    assert not list(tmp_path.iterdir())  # nothing ran, nothing written


def test_a_probe_job_records_n_in_its_settings(tmp_path):
    """The workbench's probe folders (settings.json, what resume_probe rebuilds the probe from) keep N."""
    from stereopatch.evaluation.paired import ProbeJob

    job = ProbeJob(_paired(5), tmp_path / "job")
    job.thread.join(timeout=300)
    assert job.state == "finished", job.error
    assert json.loads((tmp_path / "job" / "settings.json").read_text())["n_action_steps"] == 5
    assert job.summary["n_action_steps"] == 5
