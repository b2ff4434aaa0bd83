"""The OpenAPI document: one version (3.0.3) and its dialect throughout, a response schema for every
operation, and every status code an operation can answer listed (the fuzz test checks the answers)."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from workbench.api import ApiConfig, create_app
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
            ref = next(iter(op["responses"][c]["content"].values()))["schema"]["$ref"]
            assert ref.endswith("/ErrorOut") or (c == "422" and ref.endswith(("/ValidationOut",
                                                                                "/HTTPValidationError"))), (path, c)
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
