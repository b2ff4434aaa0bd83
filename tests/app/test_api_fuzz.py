"""Property-based fuzzing of a running ``workbench serve`` against its own OpenAPI document
(schemathesis): every operation, valid and invalid inputs, and for every answer: no server error,
a documented status code, a documented content type, a body that matches the documented schema.

Bounded: a fixed number of examples per operation, derandomised (the same cases every run), and the
work a valid case may ask for is capped (profile repetitions, rollout length), so the whole run
takes a minute or two. Names drawn at random rarely exist; a hook swaps most of them for real
policies, episodes and recordings so that the successful answers (and their schemas) are covered too.
"""

from __future__ import annotations

from collections import Counter

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)
from servers import Served

pytestmark = pytest.mark.slow
EXAMPLES = 10  # per operation and mode (valid / invalid inputs)
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]
# no 2xx possible in this set-up: no rollout runs between cases (each is 3 steps), and the sample
# study (if any) has no finished cell to plot and no policy to open
NO_SUCCESS_HERE = {f"POST /api/rollout/{c}" for c in ("pause", "resume", "step", "stop", "clear_estop")} | {
    "GET /api/studies/{name}/plot.png", "POST /api/studies/{name}/cells/{key}/episodes/{index}/open"}
POLICIES = ["tiny_sp", "tiny_sp_g2", "tiny_mlp"]
EPISODES = ["stack_extract:ep0", "stack_extract:ep1", "stack_extract:ep2"]


@pytest.fixture(scope="module")
def served(app_data):
    pols = app_data["policies"]
    with Served(["--policy", *(str(pols / p) for p in POLICIES), "--episodes", str(app_data["stack"]),
                 "--data-root", str(app_data["root"]), "--no-warm"]) as s:
        rec = httpx.post(s.api + "/api/recordings", json={"policy": "tiny_sp", "episode": EPISODES[0], "stop": 2},
                         timeout=120)
        assert rec.status_code == 201, rec.text
        s.recording = rec.json()["id"]
        studies = httpx.get(s.api + "/api/studies", timeout=60).json()["studies"]  # sample_data's, if any
        s.studies = [x["name"] for x in studies] or ["none"]
        s.cells = {}  # each study's cell keys: a drawn key is made one of the drawn study's own
        for name in s.studies if studies else []:
            rep = httpx.get(f"{s.api}/api/studies/{name}", timeout=60).json()
            s.cells[name] = [c["key"] for c in rep.get("cells", []) + rep.get("unfinished", [])]
        yield s


def _real(value, names: list[str]):
    """Most drawn strings become a real name (which one depends on the string), a third stay as drawn."""
    if isinstance(value, str) and len(value) % 3:
        return names[len(value) % len(names)]
    return value


@pytest.fixture(scope="module")
def api_schema(served):
    schema = schemathesis.openapi.from_url(served.api + "/openapi.json")

    @schema.hook
    def map_case(context, case):
        path = case.operation.path
        if isinstance(case.path_parameters, dict):
            pp = case.path_parameters
            if "episode_id" in pp:
                pp["episode_id"] = _real(pp["episode_id"], EPISODES)
            if isinstance(pp.get("t"), int) and pp["t"] % 3:
                pp["t"] = pp["t"] % 4
            if "rid" in pp:
                pp["rid"] = _real(pp["rid"], [served.recording])
            if "name" in pp and path.startswith("/api/studies"):
                pp["name"] = _real(pp["name"], served.studies)
            if "key" in pp:
                pp["key"] = _real(pp["key"], served.cells.get(pp.get("name")) or ["00000000"])
            if isinstance(pp.get("index"), int) and pp["index"] % 3:
                pp["index"] = pp["index"] % 4
        if isinstance(case.query, dict) and "policy" in case.query:
            case.query["policy"] = _real(case.query["policy"], POLICIES)
        b = case.body
        if isinstance(b, dict):
            if "policy" in b:
                b["policy"] = _real(b["policy"], POLICIES if "rollout" not in path else ["expert", *POLICIES])
            pl = b.get("policies")
            if isinstance(pl, list) and len(pl) % 3:  # most lists: real names only
                b["policies"] = [POLICIES[i % len(POLICIES)] for i in range(len(pl))]
            for key in ("episode",):
                if key in b:
                    b[key] = _real(b[key], EPISODES)
            el = b.get("episodes")
            if isinstance(el, list) and path.startswith("/api/diagnostics") and len(el) % 3:  # mostly real ids
                b["episodes"] = [EPISODES[i % len(EPISODES)] for i in range(len(el))]
            for ref in ("base", "donor"):
                if isinstance(b.get(ref), dict) and "episode" in b[ref]:
                    b[ref]["episode"] = _real(b[ref]["episode"], EPISODES)
            if isinstance(b.get("frame"), int) and b["frame"] % 3:
                b["frame"] = b["frame"] % 4
            if "path" in b and path in ("/api/policies", "/api/episodes"):
                b["path"] = _real(b["path"], ["policies/tiny_sp"] if path == "/api/policies"
                                  else ["episodes/stack_extract"])
            box = b.get("box")
            if isinstance(box, list) and len(box) == 4 and all(isinstance(x, (int, float)) for x in box) \
                    and int(abs(sum(box))) % 3:  # most boxes made well-formed (u0 < u1, v0 < v1)
                u0, u1 = sorted(abs(x) % 100 for x in box[0::2])  # inside the 128x64 images
                v0, v1 = sorted(abs(x) % 50 for x in box[1::2])
                b["box"] = [u0, v0, u1 + 1, v1 + 1]
            # bounded work: short profiles, short rollouts
            if path == "/api/diagnostics/profile":
                for key, cap in (("reps", 3), ("warmup", 1)):
                    if isinstance(b.get(key), int) and b[key] > cap:
                        b[key] = cap
            if path in ("/api/diagnostics/depth-edit", "/api/diagnostics/deletion"):  # small probes
                if isinstance(b.get("h_mm"), list) and len(b["h_mm"]) > 4:
                    b["h_mm"] = b["h_mm"][:4]
                for key, cap in (("k_max", 4), ("n_random", 2), ("n_boot", 100), ("per_episode", 2)):
                    if isinstance(b.get(key), int) and not isinstance(b[key], bool) and b[key] > cap:
                        b[key] = cap
                if isinstance(b.get("frames"), list):
                    b["frames"] = [t % 4 if isinstance(t, int) and not isinstance(t, bool) and t % 3 else t
                                   for t in b["frames"][:3]]
            if path == "/api/rollout/start":
                b["episodes"], b["max_steps"], b["rate"] = 1, 3, 0
                # an estop case drawn earlier leaves the server's e-stop latched, which refuses every start (409)
                httpx.post(served.api + "/api/rollout/clear_estop", timeout=30)
        return case

    return schema


def test_every_answer_is_documented_and_no_server_error(api_schema):
    """Each operation, valid and invalid inputs: all four checks pass on every answer."""
    from schemathesis.generation import GenerationMode

    failures: list[str] = []
    seen: dict[str, Counter] = {}
    ops = [r.ok() for r in api_schema.get_all_operations()]
    assert len(ops) >= 26
    for op in ops:
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
                      suppress_health_check=list(HealthCheck), phases=[Phase.generate])
            @given(case=op.as_strategy(generation_mode=mode, hooks=api_schema.hooks))
            def run(case) -> None:
                r = case.call_and_validate(checks=CHECKS, timeout=120)
                seen.setdefault(f"{op.method.upper()} {op.path}", Counter())[r.status_code] += 1

            try:
                run()
            except Unsatisfiable:
                assert mode == GenerationMode.NEGATIVE  # nothing of this operation can be made invalid
            except Exception as e:  # noqa: BLE001 - collect every operation's failure, report all
                failures.append(f"{op.method.upper()} {op.path} ({mode.value}): {type(e).__name__}: {e}"[:2000])
    assert not failures, "\n\n".join(failures)
    print("answers per operation:", {k: dict(v) for k, v in seen.items()})
    # not vacuous: the valid cases reached the successful answer of every operation that can give one here
    ok = {k for k, v in seen.items() if any(200 <= c < 300 for c in v)}
    assert set(seen) - ok <= NO_SUCCESS_HERE, sorted(set(seen) - ok - NO_SUCCESS_HERE)
