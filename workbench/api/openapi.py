"""The API's OpenAPI document: version 3.0.3 throughout, every status code of every operation.

FastAPI writes OpenAPI 3.1 schemas (JSON Schema 2020-12: ``anyOf`` with ``{"type": "null"}``,
``const``, numeric ``exclusiveMinimum``, ``examples`` lists, ``$ref`` beside other keywords). The
swagger-ui this server ships (from the ``swagger-ui-bundle`` wheel, served at ``/docs``) renders
OpenAPI 3.0 only, so :func:`document` states 3.0.3 and rewrites those constructs into their 3.0
spelling (``nullable``, ``enum``, boolean ``exclusiveMinimum`` + ``minimum``, one ``example``,
``allOf: [$ref]``) in every schema of the document. It also adds the answers of the gate in front of
every route (``auth.py``: 400 bad Host / Content-Length, 401 token, 403 origin, 408 slow body, 413
too large) to each operation, so that no operation returns a status code it does not document, and
gives every 422 both of its bodies (a malformed request: ``ValidationOut``; invalid stored data:
``ErrorOut``). A server started with a token declares it (``securitySchemes``: a bearer token, needed
by every operation).
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from .models import ERROR_TEXT, GATE, ErrorOut, ValidationOut

VERSION = "3.0.3"
_NULL = {"type": "null"}
_ONE = ("items", "additionalProperties", "not", "contains", "propertyNames", "if", "then", "else")  # a schema
_MANY = ("anyOf", "oneOf", "allOf", "prefixItems")  # a list of schemas
_NAMED = ("properties", "patternProperties", "$defs", "definitions")  # name -> schema


def schema_30(node: Any) -> Any:
    """A JSON Schema (2020-12, as pydantic writes it) in OpenAPI 3.0's dialect (see the module docstring)."""
    if not isinstance(node, dict):
        return node
    node = dict(node)
    for key in ("anyOf", "oneOf"):  # before the members are converted: find the null member
        alts = node.get(key)
        if isinstance(alts, list) and _NULL in alts:
            rest = [a for a in alts if a != _NULL]
            del node[key]
            if len(rest) == 1 and "$ref" not in rest[0]:
                node = {**rest[0], **node}
            elif len(rest) == 1:
                node["allOf"] = rest
            elif rest:
                node[key] = rest
            node["nullable"] = True
    for k, v in node.items():
        if k in _ONE and isinstance(v, dict):
            node[k] = schema_30(v)
        elif k in _MANY and isinstance(v, list):
            node[k] = [schema_30(x) for x in v]
        elif k in _NAMED and isinstance(v, dict):
            node[k] = {name: schema_30(x) for name, x in v.items()}
    t = node.get("type")
    if isinstance(t, list):
        types = [x for x in t if x != "null"]
        if len(types) != len(t):
            node["nullable"] = True
        if len(types) == 1:
            node["type"] = types[0]
        else:
            del node["type"]
            node["anyOf"] = [{"type": x} for x in types]
    elif t == "null":
        del node["type"]
        node["nullable"] = True
        node["enum"] = [None]
    if "const" in node:
        node["enum"] = [node.pop("const")]
    if node.get("nullable") and isinstance(node.get("enum"), list) and None not in node["enum"]:
        node["enum"] = [*node["enum"], None]  # OpenAPI 3.0.3: a nullable enum lists null among its values
    if isinstance(node.get("examples"), list):
        ex = node.pop("examples")
        if ex:
            node.setdefault("example", ex[0])
    for excl, bound in (("exclusiveMinimum", "minimum"), ("exclusiveMaximum", "maximum")):
        v = node.get(excl)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            node[bound] = v
            node[excl] = True
    if "$ref" in node and len(node) > 1:
        node["allOf"] = [{"$ref": node.pop("$ref")}] + node.get("allOf", [])
    return node


def _content_schemas(obj: dict[str, Any]) -> None:
    for media in (obj.get("content") or {}).values():
        if "schema" in media:
            media["schema"] = schema_30(media["schema"])


def document(app: FastAPI) -> dict[str, Any]:
    """The app's OpenAPI 3.0.3 document (built once, then cached on the app)."""
    if app.openapi_schema is not None:
        return app.openapi_schema
    doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes,
                      openapi_version=VERSION, tags=app.openapi_tags)
    comps = doc.setdefault("components", {}).setdefault("schemas", {})
    for model in (ErrorOut, ValidationOut):
        js = model.model_json_schema(ref_template="#/components/schemas/{model}")
        comps.update(js.pop("$defs", {}))
        comps.setdefault(model.__name__, js)
    for name, s in list(comps.items()):
        comps[name] = schema_30(s)
    invalid = {"anyOf": [{"$ref": "#/components/schemas/ValidationOut"}, {"$ref": "#/components/schemas/ErrorOut"}]}
    for ops in doc.get("paths", {}).values():
        for op in ops.values():
            for p in op.get("parameters", []):
                if "schema" in p:
                    p["schema"] = schema_30(p["schema"])
            if "requestBody" in op:
                _content_schemas(op["requestBody"])
            resp = op.setdefault("responses", {})
            for code in GATE:
                resp.setdefault(str(code), {"description": ERROR_TEXT[code], "content": {
                    "application/json": {"schema": {"$ref": "#/components/schemas/ErrorOut"}}}})
            if "422" in resp:  # FastAPI's own 422 (HTTPValidationError) as well as the routes' own
                resp["422"]["content"] = {"application/json": {"schema": dict(invalid)}}
            for r in resp.values():
                _content_schemas(r)
    for unused in ("HTTPValidationError", "ValidationError"):
        if unused not in str(doc["paths"]):
            comps.pop(unused, None)
    cfg = getattr(app.state, "api_config", None)
    if cfg is not None and cfg.token is not None:
        doc["components"]["securitySchemes"] = {"token": {
            "type": "http", "scheme": "bearer",
            "description": "the server's token: 'Authorization: Bearer TOKEN' (or the header 'X-Workbench-Token', "
                           "or the cookie a page opened once with '?token=TOKEN' sets)"}}
        doc["security"] = [{"token": []}]
    app.openapi_schema = doc
    return doc
