"""Property-based fuzzing of a running ``workbench serve`` against its own OpenAPI document
(schemathesis's engine, the one behind ``schemathesis run``), with every check schemathesis has
(``--checks all``): no server error, documented status codes, content types, headers and bodies,
invalid requests rejected (``negative_data_rejection``), valid ones accepted
(``positive_data_acceptance``), ``Allow`` on ``OPTIONS`` and 405 answers, auth not ignored. Once
without a token and once with one (sent as ``Authorization: Bearer``; the document then declares it).

Phases: the schema's examples, the coverage phase (each constraint's boundaries and their violations,
undeclared methods) and the fuzzing phase (random valid and invalid inputs); no stateful phase.
Bounded: a fixed number of examples per operation, deterministic (the same cases every run), and the
work a valid case may ask for is capped (profile repetitions, probe sizes, rollout length). Names drawn
at random rarely exist; a hook swaps most of them for real policies, episodes, recordings and studies
so that the successful answers (and their schemas) are covered too.

A schema-valid request may still be refused for a rule the schema cannot state: a limit that depends
on the data (a frame past the episode's end, a patch outside the policy's grid, a policy without
attention) or a relation between two values (a box's corners, a frame range). Such an answer passes
only with a documented 4xx status and a message naming one of the rules in :data:`UNSTATABLE`; any
other refusal of a valid request fails the run.
"""

from __future__ import annotations

import json
import re
import time
from collections import Counter

import httpx
import pytest
import schemathesis
from schemathesis.config import SchemathesisConfig
from schemathesis.engine import events, from_schema
from schemathesis.engine.recorder import ScenarioRecorder
from servers import Served

pytestmark = pytest.mark.slow
TOKEN = "fuzz-token-7f3a9c21"
EXAMPLES = 5  # per operation in the fuzzing phase (valid and invalid inputs together)
POLICIES = ["tiny_sp", "tiny_sp_g2", "tiny_mlp"]
EPISODES = ["stack_extract:ep0", "stack_extract:ep1", "stack_extract:ep2"]
# no 2xx possible in this set-up: no rollout runs between cases (each is 3 steps), and the sample
# study (if any) has no finished cell to plot and no policy to open
NO_SUCCESS_HERE = {f"POST /api/rollout/{c}" for c in ("pause", "resume", "step", "stop")} | {
    "GET /api/studies/{name}/plot.png", "POST /api/studies/{name}/cells/{key}/episodes/{index}/open",
    # the one probe started here (one episode per arm) has finished before the fuzzing reaches it, and
    # a finished probe is not resumed (409)
    "POST /api/closed-loop/{probe_id}/resume"}
# what a schema-valid request may be refused for (400 / 422 with this in its message): the rules the
# schema cannot state, because they depend on the data or relate two values
UNSTATABLE = {
    # also every frame of an empty episode: a rollout a case started paused and another stopped before its
    # first step is recorded with 0 frames, and the fuzzing draws its id from the answers it has seen
    "frame past the episode's end": r"frame \d+ is out of range for episode .* with \d+ frames",
    "patch outside the policy's grid": r"patch \(\d+, \d+\) is outside the \d+x\d+ patch grid",
    # a recording of a rollout stopped before its first step has no frames: comparing it is data-dependent too
    "an empty recording in a comparison": r"one of the two episodes has no frames",
    "pixel outside the image": r"pixel \(.*\) is outside the \d+x\d+ image",
    "block or head beyond the policy's": r"(block|head) \d+ does not exist",
    "a policy without cross-attention": r"has no cross-attention",
    "3-D points of an uncalibrated episode": r"uncalibrated|no 3-D points",
    "a folder that holds no checkpoint": r"is not a readable policy checkpoint",
    "box corners (u1 > u0, v1 > v0)": r"box must have u1 > u0 and v1 > v0",
    "a frame range start < stop": r"empty frame range",
    "automatic swap pairs that exist": r"no (automatic )?(swap )?pairs",
    "k_max within the policy's grid cells": r"k_max must be in 1\.\.\d+ \(the cells of the",
    "a region inside the policy's grid": r"region .* is (empty|outside the \d+x\d+ patch grid)",
    "a probe's work (episodes x frames x edits)": r"would evaluate .* inputs; at most \d+ per request",
    "a path the file system can hold": r"path .* cannot be used: File name too long",
    "a support box inside the frame's image": r"box .* lies outside the \d+x\d+ image",
    "an intervention's own parameters (occlude: a patch set)": r"occlude needs a patch set",
    "swap pairs of episodes with images of one size": r"swap pair .* differ in size",
    "a patch set's corners (R0 <= R1, C0 <= C1)": r"patch set .* is empty: need R0 <= R1 and C0 <= C1",
    "a policy whose features fit the environment (the contract check)": r"does not match sim:\S+ \(task ",
    "chunk reuse within the policy's chunk": r"n_action_steps must be in 1\.\.\d+ \(the policy's chunk length is \d+\)",
    "chunk reuse for a policy, not the scripted expert": r"n_action_steps is for a policy",
    # two fields together: the scripted expert exists for some tasks only (robosuite's Square has none)
    "a scripted expert for the environment's task": r"no scripted expert for task '[^']+'; known: ",
}


def _refusal(response) -> str:
    """The message of a 4xx answer (``detail`` text, or a validation answer's ``message``)."""
    try:
        body = response.json()
    except (ValueError, json.JSONDecodeError):
        return response.text
    if isinstance(body, dict):
        return str(body.get("message") or body.get("detail"))
    return str(body)


@schemathesis.check
def refuses_valid_data_only_for_unstatable_rules(ctx, response, case):
    """A schema-valid request answered 400/422 must name a rule the schema cannot state."""
    meta = case.meta
    if meta is None or not meta.generation.mode.is_positive or response.status_code not in (400, 422):
        return None
    if case.method.upper() == "OPTIONS" or response.request.method == "OPTIONS":
        return None
    text = _refusal(response)
    if not any(re.search(p, text) for p in UNSTATABLE.values()):
        raise AssertionError(f"a schema-valid request got {response.status_code} for a rule the schema could state "
                             f"(put it into the schema): {text[:300]}")
    return None


@pytest.fixture(scope="module")
def campaign(app_data):
    """A one-episode recorded campaign inside the data root (the scripted expert: seconds), for the
    gallery routes to list, draw, open and register."""
    from stereopatch.evaluation.evaluate import eval_cli

    out = app_data["root"] / "campaign"
    out.mkdir(exist_ok=True)
    results = out / "expert.results.jsonl"
    if not results.is_file():
        assert eval_cli(policy="expert", task="stack_extract", episodes=1, seed=100000, results=str(results),
                        json_out=str(out / "expert.json"), record=str(out / "episodes"), quiet=True) == 0
    return results


@pytest.fixture(scope="module", params=[False, True], ids=["no-token", "token"])
def served(request, app_data, campaign, tmp_path_factory):
    pols = app_data["policies"]
    args = ["--policy", *(str(pols / p) for p in POLICIES), "--episodes", str(app_data["stack"]),
            "--data-root", str(app_data["root"]), "--no-warm"]
    headers = {}
    if request.param:
        tf = tmp_path_factory.mktemp("token") / "token"
        tf.write_text(TOKEN + "\n")
        tf.chmod(0o600)
        args += ["--token-file", str(tf)]
        headers = {"Authorization": f"Bearer {TOKEN}"}
    with Served(args) as s:
        s.headers, s.token = headers, bool(request.param)
        assert s.info["token_required"] is bool(request.param)
        rec = httpx.post(s.api + "/api/recordings", json={"policy": "tiny_sp", "episode": EPISODES[0], "stop": 2},
                         headers=headers, timeout=120)
        assert rec.status_code == 201, rec.text
        s.recording = rec.json()["id"]
        studies = httpx.get(s.api + "/api/studies", headers=headers, timeout=60).json()["studies"]
        s.studies = [x["name"] for x in studies] or ["none"]
        s.campaign = str(campaign)
        added = httpx.post(s.api + "/api/gallery/sources", json={"path": str(campaign), "name": "fuzzcampaign"},
                           headers=headers, timeout=60)
        assert added.status_code == 201, added.text
        ids = [x["id"] for x in httpx.get(s.api + "/api/gallery", headers=headers, timeout=60).json()["sources"]]
        # mostly the sources whose episodes can be drawn and opened here (the bundled study's cells ship
        # no policies: their Open is a 409), and one study cell
        s.sources = [i for i in ids if not i.startswith("study:")] * 2 + [i for i in ids if i.startswith("study:")][:1]
        probe = httpx.post(s.api + "/api/closed-loop", json={"policy": "expert", "intervention": "occlude",
                                                             "cells": "0,0,0,0", "episodes": 1},
                           headers=headers, timeout=60)
        assert probe.status_code == 202, probe.text
        s.probes = [probe.json()["id"]]
        s.cells = {}  # each study's cell keys: a drawn key is made one of the drawn study's own
        for name in s.studies if studies else []:
            rep = httpx.get(f"{s.api}/api/studies/{name}", headers=headers, timeout=60).json()
            s.cells[name] = [c["key"] for c in rep.get("cells", []) + rep.get("unfinished", [])]
        yield s


def _real(value, names: list[str]):
    """Most drawn strings become a real name (which one depends on the string), a third stay as drawn."""
    if isinstance(value, str) and len(value) % 3:
        return names[len(value) % len(names)]
    return value


def _int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _wait_for_probes(served, limit_s: float = 120.0) -> None:
    t_end = time.monotonic() + limit_s
    while time.monotonic() < t_end:
        probes = httpx.get(served.api + "/api/closed-loop", headers=served.headers, timeout=30).json()["probes"]
        if not any(p.get("state") == "running" for p in probes):
            return
        time.sleep(0.5)


def _map_case(served, case):
    """Real names for most drawn ones, and bounded work (schemathesis re-checks whether the changed case
    is still valid or invalid before it judges the answer)."""
    path = case.operation.path
    if case.meta is not None and case.meta.generation.mode.is_negative:
        return case  # invalid cases stay as drawn: an edit here could make them valid
    if isinstance(case.path_parameters, dict):
        pp = case.path_parameters
        if "episode_id" in pp:
            pp["episode_id"] = _real(pp["episode_id"], EPISODES)
        if _int(pp.get("t")) and pp["t"] % 3:
            pp["t"] = pp["t"] % 4
        if "rid" in pp:
            pp["rid"] = _real(pp["rid"], [served.recording])
        if "name" in pp and path.startswith("/api/studies"):
            pp["name"] = _real(pp["name"], served.studies)
        if "key" in pp:
            pp["key"] = _real(pp["key"], served.cells.get(pp.get("name")) or ["00000000"])
        if _int(pp.get("index")) and pp["index"] % 3:
            pp["index"] = pp["index"] % 4
        if "probe_id" in pp:
            pp["probe_id"] = _real(pp["probe_id"], served.probes)
    if isinstance(case.query, dict) and "policy" in case.query:
        case.query["policy"] = _real(case.query["policy"], POLICIES)
    if isinstance(case.query, dict) and path.startswith("/api/gallery"):
        if "source" in case.query:
            case.query["source"] = _real(case.query["source"], served.sources)
        if _int(case.query.get("index")) and case.query["index"] % 3:
            case.query["index"] = 0
        if _int(case.query.get("frame")) and case.query["frame"] % 3:
            case.query["frame"] = case.query["frame"] % 4
    b = case.body
    if not isinstance(b, dict):
        return case
    if "policy" in b:
        b["policy"] = _real(b["policy"], POLICIES if "rollout" not in path else ["expert", *POLICIES])
    pl = b.get("policies")
    if isinstance(pl, list) and len(pl) % 3:  # most lists: real names only
        b["policies"] = [POLICIES[i % len(POLICIES)] for i in range(len(pl))]
    if "episode" in b:
        b["episode"] = _real(b["episode"], EPISODES)
    el = b.get("episodes")
    if isinstance(el, list) and path.startswith("/api/diagnostics") and len(el) % 3:  # mostly real ids
        b["episodes"] = [EPISODES[i % len(EPISODES)] for i in range(len(el))]
    for ref in ("base", "donor"):
        if isinstance(b.get(ref), dict) and "episode" in b[ref]:
            b[ref]["episode"] = _real(b[ref]["episode"], EPISODES)
    if _int(b.get("frame")) and b["frame"] % 3:
        b["frame"] = b["frame"] % 4
    if path == "/api/closed-loop" and _int(b.get("episodes")):
        b["episodes"] = 1  # bounded work: one start state per arm
    if path == "/api/gallery/open":
        _wait_for_probes(served)  # a probe the fuzzing started holds the session's one long job (409)
        if "source" in b:
            b["source"] = _real(b["source"], served.sources)
        if isinstance(b.get("compare"), str) and len(b["compare"]) % 3:  # mostly itself: the same seeds
            b["compare"] = b["source"]
        if _int(b.get("index")) and b["index"] % 3:
            b["index"] = 0
    if path == "/api/gallery/sources" and "path" in b:
        b["path"] = _real(b["path"], [served.campaign])
        if isinstance(b.get("name"), str) and len(b["name"]) % 3:
            b.pop("name")
    if "path" in b and path in ("/api/policies", "/api/episodes"):
        b["path"] = _real(b["path"], ["policies/tiny_sp"] if path == "/api/policies" else ["episodes/stack_extract"])
    box = b.get("box")
    if isinstance(box, list) and len(box) == 4 and all(isinstance(x, (int, float)) for x in box) \
            and int(abs(sum(box))) % 3 != 1:  # most boxes made well-formed (u0 < u1, v0 < v1)
        u0, u1 = sorted(abs(x) % 100 for x in box[0::2])  # inside the 128x64 images
        v0, v1 = sorted(abs(x) % 50 for x in box[1::2])
        b["box"] = [u0, v0, u1 + 1, v1 + 1]
    # bounded work: short profiles, small probes, short rollouts
    if path == "/api/diagnostics/profile":
        for key, cap in (("reps", 3), ("warmup", 1)):
            if _int(b.get(key)) and b[key] > cap:
                b[key] = cap
    if path in ("/api/diagnostics/depth-edit", "/api/diagnostics/deletion"):
        if isinstance(b.get("h_mm"), list) and len(b["h_mm"]) > 4:
            b["h_mm"] = b["h_mm"][:4]
        for key, cap in (("k_max", 4), ("n_random", 2), ("n_boot", 100), ("per_episode", 2)):
            if _int(b.get(key)) and b[key] > cap:
                b[key] = cap
        if isinstance(b.get("frames"), list):
            b["frames"] = [t % 4 if _int(t) and t % 3 else t for t in b["frames"][:3]]
        if isinstance(b.get("episodes"), list):
            b["episodes"] = b["episodes"][:3]
    if path == "/api/diagnostics/swap" and _int(b.get("max_pairs")) and b["max_pairs"] > 4:
        b["max_pairs"] = 4
    if path == "/api/rollout/start":
        b["episodes"], b["max_steps"], b["rate"] = 1, 3, 0
        # an estop case drawn earlier leaves the server's e-stop latched, which refuses every start (409)
        httpx.post(served.api + "/api/rollout/clear_estop", headers=served.headers, timeout=30)
    return case


def _config(served) -> SchemathesisConfig:
    # with the token: the valid inputs only (what the token changes is the gate in front of the
    # validation, and ignored_auth re-sends each accepted request without it and with a wrong one)
    mode = "positive" if served.token else "all"
    return SchemathesisConfig.from_dict({
        "workers": 1, "request-timeout": 120, "suppress-health-check": ["all"], "headers": dict(served.headers),
        "generation": {"deterministic": True, "max-examples": EXAMPLES, "database": "none", "mode": mode},
        "phases": {"examples": {"enabled": True}, "fuzzing": {"enabled": True}, "stateful": {"enabled": False},
                   # undeclared methods: OPTIONS (405, Allow must list the path's methods; test_openapi.py
                   # asks every path with OPTIONS, DELETE and PUT)
                   "coverage": {"enabled": True, "unexpected-methods": ["options"]}},
        # 400 / 422 to a valid request: judged by refuses_valid_data_only_for_unstatable_rules instead
        "checks": {"positive_data_acceptance": {
            "expected-statuses": ["2xx", "3xx", "400", "401", "403", "404", "409", "422", "429"]}},
    })


def test_every_answer_is_documented_and_no_server_error(served):
    """Each operation, every phase, valid and invalid inputs: all checks pass on every answer."""
    cfg = _config(served)
    schema = schemathesis.openapi.from_url(served.api + "/openapi.json", config=cfg, headers=dict(served.headers),
                                           timeout=60)

    @schema.hook
    def map_case(context, case):
        return _map_case(served, case)

    failures: list[str] = []
    errors: list[str] = []
    seen: dict[str, Counter] = {}
    spent: Counter = Counter()  # seconds the server took, per operation
    t0 = time.monotonic()
    phases: dict[str, float] = {}
    for ev in from_schema(schema).execute():
        if isinstance(ev, events.PhaseStarted):
            phases[ev.phase.name.value] = time.monotonic()
        if isinstance(ev, events.PhaseFinished):
            phases[ev.phase.name.value] = time.monotonic() - phases.get(ev.phase.name.value, time.monotonic())
        rec = getattr(ev, "recorder", None)
        if isinstance(rec, ScenarioRecorder):
            for case_id, inter in rec.interactions.items():
                if inter.response is not None:
                    seen.setdefault(rec.label, Counter())[inter.response.status_code] += 1
                    spent[rec.label] += inter.response.elapsed
            for case_id, checks in rec.checks.items():
                for c in checks:
                    if c.failure_info is not None:
                        f = c.failure_info.failure
                        failures.append(f"{rec.label} [{c.name}] {f.title}: {f.message}\n    "
                                        f"{c.failure_info.code_sample}"[:1500])
        if isinstance(ev, (events.NonFatalError, events.FatalError)):
            errors.append(f"{getattr(ev, 'label', '')}: {getattr(ev, 'value', getattr(ev, 'exception', ev))!r}"[:1500])
        if isinstance(ev, events.EngineFinished):
            failures += [f"{f.operation} {f.title}: {f.message}"[:1500] for f in ev.failures]
    took = time.monotonic() - t0
    print(f"\nfuzz ({'token' if served.token else 'no token'}): {took:.0f} s "
          f"({', '.join(f'{k} {v:.0f} s' for k, v in phases.items())}), "
          f"{sum(sum(v.values()) for v in seen.values())} requests; slowest: "
          f"{', '.join(f'{k} {v:.0f} s' for k, v in spent.most_common(5))}; answers per operation:",
          {k: dict(v) for k, v in seen.items()})
    assert not errors, "\n\n".join(errors)
    assert not failures, f"{len(set(failures))} failures:\n\n" + "\n\n".join(sorted(set(failures)))
    ops = [r.ok() for r in schema.get_all_operations()]
    assert len(ops) >= 26 and len(seen) >= len(ops), sorted(seen)
    # not vacuous: the valid cases reached the successful answer of every operation that can give one here
    ok = {k for k, v in seen.items() if any(200 <= c < 300 for c in v)}
    assert set(seen) - ok <= NO_SUCCESS_HERE, sorted(set(seen) - ok - NO_SUCCESS_HERE)
