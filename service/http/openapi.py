"""The OpenAPI document's parts that FastAPI cannot infer: the error answers of every route,
and the request bodies of the routes that read their JSON raw (``/v1/predict``,
``/v1/compare``, ``PUT /v1/maps/{map_id}``: a columnar reader, pydantic for anything
unusual), whose schemas stay the documented contract."""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from pydantic import BaseModel

from service.schemas import ErrorResponse

ERRORS: dict[int | str, dict[str, Any]] = {
    status: {"model": ErrorResponse} for status in (400, 401, 404, 409, 413, 422, 429, 503)
}


def json_body(schema: str) -> dict[str, Any]:
    """``openapi_extra`` of a route that reads its JSON body raw: the schema it must match."""
    ref = {"$ref": f"#/components/schemas/{schema}"}
    return {"requestBody": {"required": True, "content": {"application/json": {"schema": ref}}}}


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
