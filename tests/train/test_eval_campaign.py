"""Evaluation campaigns end to end in the real simulator: the ``stereopatch eval`` CLI on pick_place
(seen and heldout splits, 1 and 2 workers, JSON and markdown) and stack_extract, a campaign killed
with SIGKILL and resumed, a reporting failure after the last episode, ``--report-only``."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from stereopatch.evaluation.evaluate import eval_cli, evaluate

ROOT = Path(__file__).resolve().parents[2]
BUNDLED = ROOT / "sample_data" / "policies"
SEED = 555000
VOLATILE = {"wall_s", "episodes_per_min", "episode_wall_s", "results_file", "episodes_run", "episodes_resumed"}


def stable(summary):
    """A summary without what depends on timing or paths (for comparing runs)."""
    out = {k: v for k, v in summary.items() if k not in VOLATILE}
    out["results"] = [{k: v for k, v in r.items() if k not in ("wall_s", "finished")} for r in summary["results"]]
    return out


def episode_lines(path):
    return [json.loads(x) for x in Path(path).read_text().splitlines()[1:]]


def test_pick_place_cli_campaign_with_json_markdown_and_splits(tmp_path, capsys):
    out = tmp_path / "out" / "pp.json"
    assert eval_cli(policy="expert", task="pick_place", episodes=4, seed=SEED, json_out=str(out),
                    markdown=str(tmp_path / "pp.md"), quiet=True) == 0
    s = json.loads(out.read_text())
    res_file = tmp_path / "out" / "pp.results.jsonl"
    # paths in the summary are relative to it (the folder moves whole)
    assert s["results_file"] == "pp.results.jsonl" and res_file.is_file()
    assert s["policy"] == "expert" and s["task"] == "pick_place" and s["seed"] == SEED and s["complete"]
    rs = s["results"]
    assert [r["seed"] for r in rs] == [SEED + i for i in range(4)]
    assert [r["split"] for r in rs] == ["seen", "heldout", "seen", "heldout"]
    assert [r["kind"] == "seen" for r in rs] == [True, False, True, False]
    assert all(r["kind"] in ("between", "beyond") for r in rs[1::2])
    # the summary agrees with its own episodes, split by split
    assert s["successes"] == sum(r["success"] for r in rs) and s["episodes"] == 4
    for split in ("seen", "heldout"):
        sub = [r for r in rs if r["split"] == split]
        b = s["splits"][split]
        assert b["episodes"] == len(sub) == 2 and b["successes"] == sum(r["success"] for r in sub)
        assert b["milestones"]["place"] == sum(all(r["milestones"].values()) for r in sub)
    kinds = s["splits"]["heldout"]["kinds"]
    assert set(kinds) == {r["kind"] for r in rs[1::2]} and sum(k["episodes"] for k in kinds.values()) == 2
    assert "seen" not in s["splits"]["seen"].get("kinds", {})
    md = (tmp_path / "pp.md").read_text()
    assert md.startswith(f"**expert on pick_place (seeds {SEED}..{SEED + 3})**")
    assert f"| seen | {s['splits']['seen']['success_str']} |" in md
    assert f"| heldout | {s['splits']['heldout']['success_str']} |" in md
    assert md.strip() in capsys.readouterr().out
    # the same campaign with two workers gives the same episodes (results arrive in any order)
    s2 = evaluate("expert", "pick_place", 4, seed=SEED, workers=2, progress=False,
                  results=tmp_path / "w2.results.jsonl")
    assert stable(s2) == stable(s)
    # and a fresh run without --resume refuses to overwrite the results file
    with pytest.raises(SystemExit, match="already exists.*pass --resume"):
        eval_cli(policy="expert", task="pick_place", episodes=4, seed=SEED, json_out=str(out), quiet=True)


def test_a_bundled_policy_on_pick_place_and_stack_extract(tmp_path):
    """A real policy through the chunk executor: it was trained on stack_extract, so on pick_place
    it fails; the failure classes and milestones come out per split, consistent with the episodes."""
    pol = str(BUNDLED / "patch_mlp_act")
    s = evaluate(pol, "pick_place", 2, seed=SEED, progress=False, results=tmp_path / "pp.jsonl")
    assert [r["split"] for r in s["results"]] == ["seen", "heldout"]
    assert s["failures"] == {f: sum(r["failure"] == f for r in s["results"]) for f in s["failures"]}
    assert sum(s["failures"].values()) == 2 - s["successes"]
    assert s["splits"]["seen"]["episodes"] == s["splits"]["heldout"]["episodes"] == 1
    md = tmp_path / "se.md"
    assert eval_cli(policy="expert", task="stack_extract", episodes=2, seed=3, markdown=str(md), quiet=True) == 0
    r = episode_lines(tmp_path / "se.results.jsonl")
    assert [e["split"] for e in r] == [None, None] and all(e["success"] for e in r)
    text = md.read_text()
    assert "| all | 2/2 (100.0%) |" in text and "| seen |" not in text and "| reach | grasp | lift |" in text


def _children(pid):
    try:
        return [int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _alive(pid):
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def test_killed_campaign_resumes_without_redoing_finished_episodes(tmp_path):
    """SIGKILL a two-worker CLI campaign mid-way; its workers go too; resuming it (here in one
    process) runs only the missing episodes and gives the summary of an uninterrupted run."""
    n = 14  # killed after 3 of them: a loaded machine must not finish the other 11 before the kill lands
    res = tmp_path / "killed.results.jsonl"
    cmd = [sys.executable, "-m", "stereopatch.cli", "eval", "--policy", "expert", "--task", "pick_place",
           "--episodes", str(n), "--seed", str(SEED), "--workers", "2", "--results", str(res), "--quiet"]
    p = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    workers = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and p.poll() is None:
            if res.exists() and res.read_text().count("\n") >= 1 + 3:
                break
            time.sleep(0.005)
        assert p.poll() is None, f"the campaign ended before it could be killed: {p.stderr.read().decode()}"
        workers = [c for c in _children(p.pid) if _alive(c)]
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == -signal.SIGKILL
    deadline = time.monotonic() + 20
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(w) for w in workers), "worker processes outlived the killed campaign"
    before = res.read_bytes()
    done = [e["index"] for e in episode_lines(res)]
    assert 3 <= len(done) < n and len(set(done)) == len(done)
    s = evaluate("expert", "pick_place", n, seed=SEED, progress=False, results=res, resume=True)
    assert s["episodes_resumed"] == len(done) and s["episodes_run"] == n - len(done) and s["complete"]
    after = res.read_bytes()
    assert after.startswith(before)  # nothing finished before the kill was rewritten
    idx = [e["index"] for e in episode_lines(res)]
    assert sorted(idx) == list(range(n)) and idx[:len(done)] == done  # each episode exactly once
    assert idx[len(done):] == sorted(set(range(n)) - set(done))
    # the same final summary as an uninterrupted run
    ref = evaluate("expert", "pick_place", n, seed=SEED, progress=False, results=tmp_path / "ref.results.jsonl")
    assert stable(s) == stable(ref)
    # resuming a complete campaign runs nothing; resuming with other settings is refused clearly
    again = evaluate("expert", "pick_place", n, seed=SEED, progress=False, results=res, resume=True)
    assert again["episodes_run"] == 0 and res.read_bytes() == after
    with pytest.raises(SystemExit, match=r"belongs to another campaign.*seed: the file has 555000, this campaign 1"):
        eval_cli(policy="expert", task="pick_place", episodes=n, seed=1, results=str(res), resume=True, quiet=True)
    with pytest.raises(SystemExit, match=r"another campaign.*policy_id: the file has 'expert'"):
        eval_cli(policy=str(BUNDLED / "patch_mlp_act"), task="pick_place", episodes=n, seed=SEED,
                 results=str(res), resume=True, quiet=True)


@pytest.mark.parametrize("where", ["campaign_summary", "markdown_table"])
def test_a_reporting_failure_after_the_last_episode_loses_nothing(tmp_path, monkeypatch, capsys, where):
    import stereopatch.evaluation.evaluate as ev

    def broken(*a, **k):
        raise RuntimeError("injected reporting failure")

    monkeypatch.setattr(ev, where, broken)
    out = tmp_path / "c.json"
    with pytest.raises(RuntimeError, match="injected"):
        eval_cli(policy="expert", task="pick_place", episodes=3, seed=SEED, json_out=str(out), quiet=True)
    assert not out.exists()
    res = tmp_path / "c.results.jsonl"
    eps = episode_lines(res)
    assert [e["index"] for e in eps] == [0, 1, 2] and res.read_text().endswith("\n")
    monkeypatch.undo()
    capsys.readouterr()
    # the report redone from the file alone
    assert eval_cli(report_only=str(res), json_out=str(out), markdown=str(tmp_path / "c.md")) == 0
    s = json.loads(out.read_text())
    assert s["complete"] and s["episodes"] == 3 and [r["seed"] for r in s["results"]] == [SEED, SEED + 1, SEED + 2]
    assert s["successes"] == sum(e["success"] for e in eps)
    assert (tmp_path / "c.md").read_text().strip() in capsys.readouterr().out


def test_report_only_on_a_partial_file_and_on_an_older_summary(tmp_path, capsys):
    res = tmp_path / "p.results.jsonl"
    evaluate("expert", "pick_place", 2, seed=SEED, progress=False, results=res)
    header, *lines = res.read_text().splitlines(keepends=True)
    h = json.loads(header)
    h["campaign"]["episodes"] = 5  # as if killed after two of five episodes
    res.write_text(json.dumps(h) + "\n" + "".join(lines))
    assert eval_cli(report_only=str(res)) == 0
    cap = capsys.readouterr()
    assert "incomplete: 2 of 5 episodes" in cap.out and "3 episode(s) missing (indices [2, 3, 4])" in cap.err
    # a summary JSON as written before results files existed (raw milestone counts under "milestones",
    # no milestones_raw / campaign header) is reported again with cumulative milestones
    cur = json.loads((BUNDLED / "stereopatch_act" / "eval.json").read_text())
    old = {k: v for k, v in cur.items() if k not in ("complete", "episode_wall_s", "episodes_planned",
                                                "episodes_resumed", "episodes_run", "milestone_order",
                                                "milestones_raw", "missing", "results_file")}
    old["milestones"] = {m: sum(bool(r["milestones"].get(m)) for r in cur["results"]) for m in cur["milestones"]}
    old["results"] = [{k: v for k, v in r.items() if k not in ("kind", "finished")} for r in cur["results"]]
    (tmp_path / "older.json").write_text(json.dumps(old))
    assert eval_cli(report_only=str(tmp_path / "older.json"), json_out=str(tmp_path / "o.json")) == 0
    s = json.loads((tmp_path / "o.json").read_text())
    assert s["success_str"] == cur["success_str"] and s["milestones_raw"] == old["milestones"]
    assert s["milestones"] == cur["milestones"]
    m = [s["milestones"][k] for k in ("reach", "grasp", "lift")]
    assert m == sorted(m, reverse=True) and m[0] == old["milestones"]["reach"]
    with pytest.raises(SystemExit, match="does not exist"):
        eval_cli(report_only=str(tmp_path / "missing.jsonl"))
    with pytest.raises(SystemExit, match="--policy is required"):
        eval_cli(task="pick_place")


def test_eval_help_documents_the_new_flags():
    out = subprocess.run([sys.executable, "-m", "stereopatch.cli", "eval", "--help"], capture_output=True,
                         text=True, check=True).stdout
    for flag in ("--results", "--resume", "--report-only", "--json", "--markdown", "--workers"):
        assert flag in out
    assert "Milestones are cumulative" in out and "without --resume it is refused" in " ".join(out.split())


def test_env_split_vocabulary():
    from stereopatch.envs import make_env
    from stereopatch.envs.tasks import canonical_split, split_of

    assert canonical_split("held_out") == "heldout" and split_of("beyond") == "heldout" and split_of("seen") == "seen"
    with pytest.raises(ValueError, match="split must be one of.*'seen', 'heldout'.*got 'unseen'"):
        canonical_split("unseen")
    env = make_env("pick_place", render=False, split="held_out")
    try:
        assert env.spec.extras["splits"] == ["seen", "heldout"]
        assert env.spec.extras["position_kinds"] == ["seen", "between", "beyond"]
        kinds = set()
        for seed in range(6):
            env.reset(seed=seed)
            st = env.task_state()
            assert st["split"] == "heldout"
            kinds.add(st["position_kind"])
        assert kinds == {"between", "beyond"}
        env.reset(seed=0, options={"split": "beyond"})
        assert (env.task_state()["split"], env.task_state()["position_kind"]) == ("heldout", "beyond")
        env.reset(seed=0, options={"split": "seen"})
        _, info = env.step(env.spec.action_low * 0 + [0.1, 0.0, 0.2, 0.0])
        assert info.extras["split"] == "seen" and info.extras["position_kind"] == "seen"
    finally:
        env.close()
