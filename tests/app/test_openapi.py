"""The OpenAPI document: one version (3.0.3) and its dialect throughout, a response schema for every
operation, and every status code an operation can answer listed (the fuzz test checks the answers);
each limit of a request stated in it and enforced (422), the rules it cannot state named in the
responses; both 422 bodies documented; ``Allow`` naming every method of a path; the token declared."""

from __future__ import annotations

import re

import pytest
from fastapi.testclient import TestClient

from workbench.api import ApiConfig, create_app
from workbench.api.models import RECORDING_ID
from workbench.api.openapi import schema_30

# JSON Schema 2020-12 / OpenAPI 3.1 spellings that an OpenAPI 3.0 document must not contain
FORBIDDEN = ("const", "prefixItems", "$defs", "examples", "unevaluatedProperties", "dependentSchemas")


def _schemas(doc: dict):
    """Every schema object of the document (components, parameters, bodies, responses) with its place."""
    for name, s in doc["components"]["schemas"].items():
        yield f"components/{name}", s
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            for p in op.get("parameters", []):
                yield f"{method} {path} param {p['name']}", p["schema"]
            for where, obj in [("body", op.get("requestBody", {}))] + list(op["responses"].items()):
                for media in obj.get("content", {}).values():
                    if "schema" in media:
                        yield f"{method} {path} {where}", media["schema"]


def _walk(s, place, out):
    if isinstance(s, dict):
        for k, v in s.items():
            if k in FORBIDDEN and not place.endswith("properties"):
                out.append(f"{place}: {k}")
            if k == "type" and (isinstance(v, list) or v == "null"):
                out.append(f"{place}: type {v}")
            if k in ("exclusiveMinimum", "exclusiveMaximum") and not isinstance(v, bool):
                out.append(f"{place}: numeric {k}")
            if k == "$ref" and len(s) > 1:
                out.append(f"{place}: $ref with siblings {sorted(s)}")
            if k in ("anyOf", "oneOf") and {"type": "null"} in v:
                out.append(f"{place}: null member in {k}")
            _walk(v, f"{place}/{k}", out)
    elif isinstance(s, list):
        for i, v in enumerate(s):
            _walk(v, f"{place}[{i}]", out)


@pytest.fixture(scope="module")
def doc(session):
    with TestClient(create_app(session, ApiConfig())) as c:
        return c.get("/openapi.json").json()


def test_one_openapi_version_and_dialect(doc):
    assert doc["openapi"] == "3.0.3"
    problems: list[str] = []
    for place, s in _schemas(doc):
        _walk(s, place, problems)
    assert problems == []


def test_every_operation_has_a_response_schema_and_its_error_codes(doc):
    ops = [(m, p, op) for p, o in doc["paths"].items() for m, op in o.items()]
    assert len(ops) >= 26
    for method, path, op in ops:
        codes = set(op["responses"])
        ok = [c for c in codes if c.startswith("2")]
        assert ok, (method, path)
        for c in ok:
            content = op["responses"][c]["content"]
            schema = next(iter(content.values()))["schema"]
            assert schema not in ({}, None), (method, path, c)
            if "application/json" in content:
                assert "$ref" in schema or "allOf" in schema, (method, path, schema)
        assert {"400", "401", "403", "408", "413"} <= codes, (method, path)  # the gate in front of every route
        for c in codes - set(ok) - {"303"}:
            schema = next(iter(op["responses"][c]["content"].values()))["schema"]
            if c == "422":  # a malformed request or invalid stored data: both bodies, on every operation
                assert schema == {"anyOf": [{"$ref": "#/components/schemas/ValidationOut"},
                                            {"$ref": "#/components/schemas/ErrorOut"}]}, (method, path)
            else:
                assert schema == {"$ref": "#/components/schemas/ErrorOut"}, (method, path, c)
    by = {(m.upper(), p): set(op["responses"]) for m, p, op in ops}
    assert {"429"} <= by[("POST", "/api/diagnostics/profile")] and {"409"} <= by[("POST", "/api/rollout/start")]
    assert {"503", "303"} <= by[("GET", "/api/recordings/{rid}/viewer")]


def test_schema_30_rewrites_the_31_spellings():
    s = {"anyOf": [{"type": "integer", "exclusiveMinimum": 0}, {"type": "null"}], "title": "N", "default": None,
         "properties": {"const": {"const": 3}, "x": {"$ref": "#/a", "description": "d"}},
         "items": {"type": ["string", "null"], "examples": ["a", "b"]}}
    assert schema_30(s) == {
        "type": "integer", "exclusiveMinimum": True, "minimum": 0, "title": "N", "default": None, "nullable": True,
        "properties": {"const": {"enum": [3]}, "x": {"allOf": [{"$ref": "#/a"}], "description": "d"}},
        "items": {"type": "string", "nullable": True, "example": "a"}}


# -- the schema is the contract: each limit stated, enforced the same way ---------------------------

EP = "stack_extract:ep0"
FRAME = {"episode": EP, "frame": 0}


def _body(doc, name):
    return doc["components"]["schemas"][name]


def _param(doc, method, path, name):
    return next(p["schema"] for p in doc["paths"][path][method]["parameters"] if p["name"] == name)


# (what, where the document states it, a request breaking it, its message, the same request within it)
LIMITS = [
    ("frame >= 0 (path)", lambda d: _param(d, "get", "/api/episodes/{episode_id}/frames/{t}", "t")["minimum"] == 0,
     ("GET", f"/api/episodes/{EP}/frames/-1", None), "greater than or equal to 0",
     ("GET", f"/api/episodes/{EP}/frames/0", None)),
    ("frame >= 0 (image path)",
     lambda d: _param(d, "get", "/api/episodes/{episode_id}/frames/{t}/{image}.png", "t")["minimum"] == 0,
     ("GET", f"/api/episodes/{EP}/frames/-2/rgb.png", None), "greater than or equal to 0",
     ("GET", f"/api/episodes/{EP}/frames/1/rgb.png", None)),
    ("recording id pattern",
     lambda d: _param(d, "get", "/api/recordings/{rid}/viewer", "rid")["pattern"] == RECORDING_ID
     and _param(d, "get", "/api/recordings/{rid}.rrd", "rid")["pattern"] == RECORDING_ID,
     ("GET", "/api/recordings/.exe/viewer", None), "should match pattern",
     ("GET", "/api/recordings/no_such_recording/viewer", None)),
    ("depth-edit h_mm within +-1000 mm",
     lambda d: _body(d, "DepthEditBody")["properties"]["h_mm"]["items"] == {"type": "number", "minimum": -1000,
                                                                            "maximum": 1000},
     ("POST", "/api/diagnostics/depth-edit", {"policy": "nope", "episodes": [EP], "h_mm": [0, 5, 2000]}),
     "less than or equal to 1000",
     ("POST", "/api/diagnostics/depth-edit", {"policy": "nope", "episodes": [EP], "h_mm": [0, 5, 1000]})),
    ("depth-edit h_mm each value once", lambda d: _body(d, "DepthEditBody")["properties"]["h_mm"]["uniqueItems"],
     ("POST", "/api/diagnostics/depth-edit", {"policy": "nope", "episodes": [EP], "h_mm": [5, 5]}),
     "h_mm values must be different",
     ("POST", "/api/diagnostics/depth-edit", {"policy": "nope", "episodes": [EP], "h_mm": [5, 6]})),
    ("depth-edit frames >= 0",
     lambda d: _body(d, "DepthEditBody")["properties"]["frames"]["items"] == {"type": "integer", "minimum": 0},
     ("POST", "/api/diagnostics/depth-edit", {"policy": "nope", "episodes": [EP], "frames": [1, -1]}),
     "greater than or equal to 0",
     ("POST", "/api/diagnostics/depth-edit", {"policy": "nope", "episodes": [EP], "frames": [1, 0]})),
    ("depth-edit region: auto or four cells",
     lambda d: _body(d, "DepthEditBody")["properties"]["region"]["pattern"] == "^(auto|[0-9]+,[0-9]+,[0-9]+,[0-9]+)$",
     ("POST", "/api/diagnostics/depth-edit", {"policy": "nope", "episodes": [EP], "region": "left"}),
     "should match pattern",
     ("POST", "/api/diagnostics/depth-edit", {"policy": "nope", "episodes": [EP], "region": "0,0,1,1"})),
    ("deletion frames >= 0",
     lambda d: _body(d, "DeletionBody")["properties"]["frames"]["items"] == {"type": "integer", "minimum": 0},
     ("POST", "/api/diagnostics/deletion", {"policy": "nope", "episodes": [EP], "frames": [-3]}),
     "greater than or equal to 0",
     ("POST", "/api/diagnostics/deletion", {"policy": "nope", "episodes": [EP], "frames": [3]})),
    ("deletion query cell >= 0",
     lambda d: _body(d, "DeletionBody")["properties"]["query"]["items"] == {"type": "integer", "minimum": 0},
     ("POST", "/api/diagnostics/deletion", {"policy": "nope", "episodes": [EP], "query": [-1, 0]}),
     "greater than or equal to 0",
     ("POST", "/api/diagnostics/deletion", {"policy": "nope", "episodes": [EP], "query": [1, 0]})),
    ("deletion: a donor frame exactly with fill donor",
     lambda d: [b["properties"]["fill"] for b in _body(d, "DeletionBody")["oneOf"]] == [{"enum": ["table"]},
                                                                                      {"enum": ["donor"]}],
     ("POST", "/api/diagnostics/deletion", {"policy": "nope", "episodes": [EP], "fill": "table", "donor": FRAME}),
     "fill 'donor' needs a donor frame",
     ("POST", "/api/diagnostics/deletion", {"policy": "nope", "episodes": [EP], "fill": "donor", "donor": FRAME})),
    ("swap: auto, or base and donor",
     lambda d: [b["required"] for b in _body(d, "SwapBody")["oneOf"]] == [["auto"], ["base", "donor"]],
     ("POST", "/api/diagnostics/swap", {"policy": "nope", "base": FRAME}), "give auto=true, or both base and donor",
     ("POST", "/api/diagnostics/swap", {"policy": "nope", "base": FRAME, "donor": FRAME})),
    ("swap: auto takes no frames", lambda d: _body(d, "SwapBody")["oneOf"][0]["properties"]["base"]["enum"] == [None],
     ("POST", "/api/diagnostics/swap", {"policy": "nope", "auto": True, "donor": FRAME}), "takes no base or donor",
     ("POST", "/api/diagnostics/swap", {"policy": "nope", "auto": True, "donor": None})),
    ("attention: u with v", lambda d: _body(d, "AttentionBody")["oneOf"][0]["required"] == ["u", "v"],
     ("POST", "/api/diagnostics/attention", {"policy": "nope", "episode": EP, "u": 3.5}), "give both u and v",
     ("POST", "/api/diagnostics/attention", {"policy": "nope", "episode": EP, "u": 3.5, "v": 2})),
    ("a boolean is no integer", lambda d: _body(d, "AttentionBody")["properties"]["head"]["type"] == "integer",
     ("POST", "/api/diagnostics/attention", {"policy": "nope", "episode": EP, "head": False}),
     "valid integer", ("POST", "/api/diagnostics/attention", {"policy": "nope", "episode": EP, "head": 0})),
    ("an integer is no boolean", lambda d: _body(d, "SaliencyBody")["properties"]["maps"]["type"] == "boolean",
     ("POST", "/api/diagnostics/saliency", {"policy": "nope", "episode": EP, "maps": 0}),
     "valid boolean", ("POST", "/api/diagnostics/saliency", {"policy": "nope", "episode": EP, "maps": False})),
]


@pytest.fixture(scope="module")
def client(session):
    with TestClient(create_app(session, ApiConfig()), raise_server_exceptions=False) as c:
        yield c


@pytest.mark.parametrize("what, stated, bad, msg, good", LIMITS, ids=[x[0] for x in LIMITS])
def test_each_limit_is_in_the_schema_and_a_request_breaking_it_gets_422(doc, client, what, stated, bad, msg, good):
    assert stated(doc), what
    r = client.request(bad[0], bad[1], json=bad[2])
    assert r.status_code == 422 and msg in r.json()["message"], (what, r.status_code, r.text)
    ok = client.request(good[0], good[1], json=good[2])  # within the limit: past validation (an unknown name: 404)
    assert ok.status_code in (200, 404), (what, ok.status_code, ok.text)


def test_a_frame_past_the_end_is_a_documented_400(doc, client):
    """The one frame limit the schema cannot state (it depends on the episode): 400, named in the responses."""
    for path in ("/api/episodes/{episode_id}/frames/{t}", "/api/episodes/{episode_id}/frames/{t}/{image}.png"):
        assert "a frame past the episode's last one" in doc["paths"][path]["get"]["responses"]["400"]["description"]
    r = client.get(f"/api/episodes/{EP}/frames/4")
    assert r.status_code == 400 and r.json()["detail"] == (
        "frame 4 is out of range for episode 'stack_extract:ep0' with 4 frames (0..3)")


def _validator(doc, schema):
    import jsonschema_rs

    return jsonschema_rs.Draft4Validator({**schema, "components": doc["components"]})


def test_a_422_for_invalid_stored_data_matches_its_documented_schema(doc, client, app_data):
    """POST /api/policies on a folder that holds no checkpoint: ``{"detail": text}``, one of the two
    documented 422 bodies (a malformed body is the other)."""
    documented = doc["paths"]["/api/policies"]["post"]["responses"]["422"]["content"]["application/json"]["schema"]
    r = client.post("/api/policies", json={"path": str(app_data["stack"] / "ep0")})
    assert r.status_code == 422 and "is not a readable policy checkpoint" in r.json()["detail"]
    assert _validator(doc, documented).is_valid(r.json())
    assert not _validator(doc, {"$ref": "#/components/schemas/ValidationOut"}).is_valid(r.json())
    bad = client.post("/api/policies", json={"path": 5})
    assert bad.status_code == 422 and bad.json()["message"] == "body.path: Input should be a valid string"
    assert _validator(doc, documented).is_valid(bad.json())


def _concrete(path: str) -> str:
    for name, value in (("{t}", "0"), ("{index}", "0"), ("{image}", "rgb")):
        path = path.replace(name, value)
    return re.sub(r"\{[a-z_]+\}", "x", path)


def test_options_and_405_list_every_method_of_the_path(doc, client):
    """``OPTIONS`` (not an operation here) answers 405 with ``Allow`` naming exactly the documented
    methods of the path, also where GET and POST are two routes (/api/episodes, /api/policies,
    /api/recordings)."""
    for path, ops in doc["paths"].items():
        r = client.options(_concrete(path))
        assert r.status_code == 405, path
        allow = {m.strip() for m in r.headers["allow"].split(",")}
        assert allow - {"HEAD", "OPTIONS"} == {m.upper() for m in ops}, (path, r.headers["allow"])
    for path in ("/api/episodes", "/api/policies", "/api/recordings"):
        for method in ("OPTIONS", "DELETE", "PUT"):
            r = client.request(method, path)
            assert r.status_code == 405 and r.headers["allow"] == "GET, POST", (method, path)


def test_the_token_is_declared_only_when_the_server_has_one(session, doc):
    assert "security" not in doc and "securitySchemes" not in doc["components"]
    with TestClient(create_app(session, ApiConfig(token="s3cret-token"))) as c:
        assert c.get("/openapi.json").status_code == 401
        d = c.get("/openapi.json", headers={"Authorization": "Bearer s3cret-token"}).json()
    assert d["security"] == [{"token": []}]
    assert d["components"]["securitySchemes"]["token"]["type"] == "http"
    assert d["components"]["securitySchemes"]["token"]["scheme"] == "bearer"


def test_schema_30_lists_null_in_a_nullable_enum():
    s = {"anyOf": [{"enum": ["queue", "ensemble"], "type": "string"}, {"type": "null"}], "default": None}
    assert schema_30(s) == {"enum": ["queue", "ensemble", None], "type": "string", "nullable": True, "default": None}


def test_one_recording_id_pattern():
    from workbench.api.auth import RECORDING_PATH
    from workbench.record import ID_RE

    assert RECORDING_ID == ID_RE.pattern
    assert RECORDING_PATH.match("/api/recordings/tiny_sp-ep0.rrd").group(1) == "tiny_sp-ep0"
    assert RECORDING_PATH.match("/api/recordings/.hidden.rrd") is None


def test_rollout_env_pattern_names_the_simulator_tasks(doc, client):
    from stereopatch.envs.tasks import TASKS

    pattern = doc["components"]["schemas"]["StartBody"]["properties"]["env"]["pattern"]
    assert set(re.search(r"sim:\(([A-Za-z_/|]+)\)", pattern).group(1).split("|")) == set(TASKS)
    r = client.post("/api/rollout/start", json={"env": "sim:no_such_task"})
    assert r.status_code == 422 and "should match pattern" in r.json()["message"]
