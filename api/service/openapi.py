"""The OpenAPI document as the service's real contract.

FastAPI's generated document says things the service does not do: that a 422 is FastAPI's
``HTTPValidationError`` (its ``detail`` a list; ours is one line, with an ``errors`` list beside it
for request validation), that every ``/v1`` call needs ``X-API-Key`` (only when the server has
keys), and that an optional multipart field may be null (the service takes an absent field, and
files only); and it leaves out which combinations of LiDAR and calibration fields work. This module
rewrites those parts once per app, from the app's settings and model, and declares the 401 of the key
check, the 413 of the body limit and the 400 of a body that cannot be parsed.
"""

from __future__ import annotations

import copy
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from api.service.settings import Settings
from api.service.traffic.security import API_KEY_HEADER

ERROR_REF = {"$ref": "#/components/schemas/ErrorOut"}
_FASTAPI_ERRORS = ("HTTPValidationError", "ValidationError")
_SCHEME = "APIKeyHeader"


def _error_response(description: str) -> dict:
    return {"description": description, "content": {"application/json": {"schema": ERROR_REF}}}


def _no_nulls(body: dict) -> None:
    """Optional multipart fields declared without ``null`` (``anyOf [X, null]`` -> X): a multipart
    request says "none" by leaving the field out, and a file field is a file, never a string."""
    for name, prop in body.get("properties", {}).items():
        options = [o for o in prop.get("anyOf", []) if o != {"type": "null"}]
        if len(options) == 1 and len(prop["anyOf"]) == 2:
            body["properties"][name] = {**{k: v for k, v in prop.items() if k != "anyOf"}, **options[0]}


# The combinations of LiDAR / calibration fields the service accepts (api.service.io.inputs.field_problem),
# said in JSON Schema for the multipart bodies that have them.
# (A property schema ``false`` forbids the property: "not both" without ``not``, which schemathesis's
# coverage phase cannot apply to binary fields.)
_NO_INTRINSICS = {"fx": False, "fy": False, "cx": False, "cy": False}
GEOMETRY_RULES = {
    "dependentRequired": {"scan": ["calib"], "calib_velo": ["calib"], "fx": ["fy", "cx", "cy"],
                          "fy": ["fx", "cx", "cy"], "cx": ["fx", "fy", "cy"], "cy": ["fx", "fy", "cx"]},
    "dependentSchemas": {"scan": {"properties": {"sparse_depth": False, **_NO_INTRINSICS}},
                         "calib": {"properties": dict(_NO_INTRINSICS)}},
}
# What an operation needs beyond them: (path, what the body must hold).
NEEDS = {
    "/v1/pose": [{"anyOf": [{"required": ["scan"]}, {"required": ["sparse_depth"]}]},
                 {"anyOf": [{"required": ["calib"]}, {"required": ["fx"]}]}],
}
LIDAR_NEEDED = [{"anyOf": [{"required": ["scan"]}, {"required": ["sparse_depth"]}]}]


INVALID = "invalid request: detail names the first problem, errors lists them all"


def _operation(op: dict, secured: bool, max_upload_mb: float) -> None:
    responses = op.setdefault("responses", {})
    if op.get("requestBody") or op.get("parameters"):
        responses.setdefault("422", _error_response(INVALID))
    if op.get("requestBody"):
        responses.setdefault("413", _error_response(f"request larger than {max_upload_mb:g} MiB"))
    if op.get("requestBody"):
        responses.setdefault("400", _error_response("the body cannot be parsed (not JSON, broken multipart)"))
    if secured:
        op["security"] = [{_SCHEME: []}]
        responses.setdefault("401", _error_response(f"missing or invalid {API_KEY_HEADER}"))
    else:
        op.pop("security", None)
    for code, answer in responses.items():
        if code.startswith("4"):
            answer["content"] = {"application/json": {"schema": ERROR_REF}}
            if answer.get("description") == "Validation Error":   # FastAPI's own 422
                answer["description"] = INVALID


def _body_schema(doc: dict, op: dict) -> dict | None:
    ref = op.get("requestBody", {}).get("content", {}).get("multipart/form-data", {}).get("schema", {}).get("$ref")
    return None if ref is None else doc["components"]["schemas"][ref.rsplit("/", 1)[1]]


def _multipart_rules(doc: dict, needs_lidar: bool) -> None:
    for path, item in doc.get("paths", {}).items():
        for op in item.values():
            body = _body_schema(doc, op)
            if body is None:
                continue
            _no_nulls(body)
            if "sparse_depth" in body.get("properties", {}):
                body.update(copy.deepcopy(GEOMETRY_RULES))
                extra = NEEDS.get(path, []) + (LIDAR_NEEDED if path == "/v1/depth" and needs_lidar else [])
                if extra:
                    body["allOf"] = copy.deepcopy(extra)


def contract(app: FastAPI, settings: Settings) -> dict[str, Any]:
    """The app's OpenAPI document, rewritten as above (cached on the app)."""
    if app.openapi_schema is not None:
        return app.openapi_schema
    doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    secured = bool(settings.api_keys)
    for path, item in doc.get("paths", {}).items():
        for op in item.values():
            _operation(op, secured and path.startswith("/v1"), settings.max_upload_mb)
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    for name in _FASTAPI_ERRORS:
        schemas.pop(name, None)
    model = app.state.service.model
    _multipart_rules(doc, model is not None and model.needs_lidar)
    if not secured:
        doc["components"].pop("securitySchemes", None)
    app.openapi_schema = doc
    return doc


def install_contract(app: FastAPI, settings: Settings) -> None:
    app.openapi = lambda: contract(app, settings)
