"""The OpenAPI document's parts that FastAPI cannot infer: the error answers of every route,
the request bodies of the routes that read their JSON raw (``/v1/predict``,
``/v1/compare``, ``PUT /v1/maps/{map_id}``: a columnar reader, pydantic for anything
unusual), whose schemas stay the documented contract, and the API keys (the two ways of
sending one, required on every route but the open ones when the server has keys)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from fastapi import FastAPI
from pydantic import BaseModel

from pop.service.ops.auth import API_KEY_HEADER
from pop.service.schemas import ErrorResponse

ERRORS: dict[int | str, dict[str, Any]] = {
    status: {"model": ErrorResponse} for status in (400, 401, 404, 409, 413, 422, 429, 503)
}


def json_body(schema: str) -> dict[str, Any]:
    """``openapi_extra`` of a route that reads its JSON body raw: the schema it must match."""
    ref = {"$ref": f"#/components/schemas/{schema}"}
    return {"requestBody": {"required": True, "content": {"application/json": {"schema": ref}}}}


SECURITY_SCHEMES = {
    "bearer": {"type": "http", "scheme": "bearer", "description": "Authorization: Bearer <key>"},
    "apiKey": {"type": "apiKey", "in": "header", "name": API_KEY_HEADER},
}


def publish_security(app: FastAPI, keys_required: bool, is_open: Callable[[str], bool]) -> None:
    """Declare the key schemes; with keys, every operation outside the open paths
    (``is_open``) requires one of them, and the open ones say they need none."""
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            document = generate()
            document.setdefault("components", {})["securitySchemes"] = SECURITY_SCHEMES
            for path, operations in document.get("paths", {}).items():
                for operation in operations.values():
                    if not keys_required or is_open(path):
                        operation["security"] = []
                    else:
                        operation["security"] = [{name: []} for name in SECURITY_SCHEMES]
            app.openapi_schema = document
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def publish_bodies(app: FastAPI, models: list[type[BaseModel]]) -> None:
    """Add the schemas of raw-read bodies (and what they refer to) to the OpenAPI document,
    where FastAPI would have put them for a typed body parameter."""
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            document = generate()
            schemas = document.setdefault("components", {}).setdefault("schemas", {})
            for model in models:
                schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
                for name, definition in schema.pop("$defs", {}).items():
                    schemas.setdefault(name, definition)
                schemas[model.__name__] = schema
            app.openapi_schema = document
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
