"""The HTTP transport: a thin FastAPI adapter over :class:`service.core.PredictionCore`.

``create_app()`` builds everything from settings; models load and warm up in the
inference worker after startup, so ``/livez`` answers at once and ``/readyz`` turns 200
only when every model is ready. OpenAPI docs are at ``/docs`` and ``/openapi.json``.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator, Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from typing import Annotated, Any

from fastapi import FastAPI, Path, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST
from pydantic import BaseModel, ValidationError
from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.auth import TenantGate, Tenants
from service.core import PredictionCore
from service.errors import ServiceError, from_pydantic
from service.limits import TenantLimits
from service.maps import MapStore
from service.metrics import Metrics
from service.parse import parse_json
from service.registry import ModelRegistry
from service.schemas import (
    ABReport,
    CompareResponse,
    ErrorDetail,
    ErrorResponse,
    MapIn,
    MapInfo,
    ModelsResponse,
    PredictRequest,
    PredictResponse,
)
from service.settings import Settings, SettingsError
from service.tracks import MemoryTrackStore, RedisTrackStore, TrackStore
from service.ui.routes import mount_ui

log = logging.getLogger(__name__)

DEFAULT_TENANT = "default"
MAPS_PREFIX = "/v1/maps/"
ERRORS: dict[int | str, dict[str, Any]] = {
    status: {"model": ErrorResponse} for status in (400, 401, 404, 409, 413, 422, 429, 503)
}


def make_store(settings: Settings) -> TrackStore:
    """Redis when ``REDIS_URL`` is set (connected lazily: a Redis that is down at startup
    only degrades the cache), else the in-process store."""
    if not settings.redis_url:
        return MemoryTrackStore(settings.track_ttl_s, settings.max_gap_s, settings.max_points)
    try:
        return RedisTrackStore(
            settings.redis_url,
            ttl_s=settings.track_ttl_s,
            max_gap_s=settings.max_gap_s,
            max_points=settings.max_points,
            timeout_s=settings.redis_timeout_s,
            retry_s=settings.redis_retry_s,
            cluster=settings.redis_cluster,
        )
    except ValueError as e:  # redis-py's verdict on a malformed URL
        raise SettingsError(f"REDIS_URL={settings.redis_url!r}: {e}") from e


def create_app(
    settings: Settings | None = None,
    *,
    registry: ModelRegistry | None = None,
    store: TrackStore | None = None,
) -> FastAPI:
    """The app; tests may hand in a loaded registry (shared by several apps) or a store."""
    settings = settings or Settings.from_env()
    registry = registry or ModelRegistry(settings)
    store = store or make_store(settings)
    metrics = Metrics()
    # one inference worker: torch already uses its intra-op threads; more workers would
    # oversubscribe the cores and make latency erratic
    executor = ThreadPoolExecutor(1, thread_name_prefix="pop-infer")
    core = PredictionCore(
        settings,
        registry,
        store,
        MapStore(settings.map_crop_m, settings.max_maps),
        metrics,
        executor,
    )

    async def load_models() -> None:
        if not registry.loaded:
            await asyncio.get_running_loop().run_in_executor(executor, registry.load)
        for name, entry in registry.entries.items():
            metrics.model_ready.labels(name).set(1.0 if entry.ready else 0.0)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        loading = asyncio.create_task(load_models())
        core.scorer.start()  # publishes the A/B tallies every second (service/ab.py)
        try:
            yield
        finally:
            loading.cancel()  # a load still running in the worker thread just finishes
            await core.scorer.close()  # the last tallies, once gRPC and HTTP have drained
            await store.close()
            executor.shutdown(wait=False, cancel_futures=True)

    app = FastAPI(
        title="POP prediction service",
        version="1",
        summary="Multimodal 6 s trajectory prediction for partially observed agents",
        lifespan=lifespan,
    )
    app.state.core = core  # for a second transport (gRPC) hosted in the same process
    app.add_middleware(BodyLimit, limit_for=_body_limit(settings))
    # keys, tenant and per-tenant limits before any body is read (service/auth.py); gRPC
    # shares the same limits through app.state
    app.state.tenants, app.state.limits = Tenants(settings), TenantLimits(settings)
    app.add_middleware(
        TenantGate, tenants=app.state.tenants, limits=app.state.limits, metrics=metrics
    )
    app.add_middleware(RequestMetrics, metrics=metrics)
    _add_error_handlers(app)

    def tenant_of(request: Request) -> str:
        # TenantGate resolved it (from the API key, else POP_TENANT_HEADER)
        return getattr(request.state, "tenant", DEFAULT_TENANT)

    # predict and compare read their body raw (service/parse.py: a columnar reader, pydantic
    # for anything unusual) and answer from arrays (service/results.py); the schemas stay the
    # documented contract, published by hand below
    @app.post(
        "/v1/predict",
        response_model=PredictResponse,
        responses=ERRORS,
        openapi_extra=_json_body("PredictRequest"),
    )
    async def predict(request: Request) -> Response:
        """Multimodal trajectories for the agents with ``predict: true``."""
        result = await core.predict(parse_json(await request.body()), tenant_of(request))
        request.state.model = result.model
        return Response(result.json(), media_type="application/json")

    @app.post(
        "/v1/compare",
        response_model=CompareResponse,
        responses=ERRORS,
        openapi_extra=_json_body("PredictRequest"),
    )
    async def compare(request: Request) -> Response:
        """Both models on the same input, and per agent the distance between their most
        likely trajectories (``model`` is ignored)."""
        request.state.model = "compare"
        result = await core.compare(parse_json(await request.body()), tenant_of(request))
        return Response(result.json(), media_type="application/json")

    @app.get("/v1/models")
    async def models() -> ModelsResponse:
        return core.models()

    @app.put(
        MAPS_PREFIX + "{map_id}",
        response_model=MapInfo,
        responses={201: {"model": MapInfo}, **ERRORS},
        # the body is read raw and parsed off the event loop
        openapi_extra=_json_body("MapIn"),
    )
    async def put_map(
        map_id: Annotated[str, Path(min_length=1, max_length=128)], request: Request
    ) -> JSONResponse:
        """Register (201) or replace (200) a lane map; requests name it with ``map_id``."""
        body = await request.body()
        # a city network is large: parse and index it off the event loop
        tenant = tenant_of(request)
        info, created = await asyncio.to_thread(_register_map, core, map_id, body, tenant)
        return JSONResponse(info.model_dump(), status_code=201 if created else 200)

    @app.get(MAPS_PREFIX + "{map_id}", responses=ERRORS)
    async def get_map(map_id: str, request: Request) -> MapInfo:
        return core.get_map(map_id, tenant_of(request))

    @app.delete(MAPS_PREFIX + "{map_id}", status_code=204, responses=ERRORS)
    async def delete_map(map_id: str, request: Request) -> Response:
        core.delete_map(map_id, tenant_of(request))
        return Response(status_code=204)

    @app.get("/v1/ab/report")
    async def ab_report(request: Request) -> ABReport:
        """Per arm: requests, scored predictions, mean errors, latency percentiles (of the
        caller's tenant)."""
        return await core.ab_report(tenant_of(request))

    @app.get("/livez")
    async def livez() -> dict[str, str]:
        return {"status": "alive"}

    @app.get("/readyz", responses={503: {"description": "models loading or unusable"}})
    async def readyz() -> JSONResponse:
        body = {
            "status": "ready" if registry.ready else ("failed" if registry.loaded else "loading"),
            "models": {
                name: {"ready": e.ready, "version": e.version, "error": e.error}
                for name, e in registry.entries.items()
            },
            # the cache degrades gracefully, so it never makes the service unready
            "track_store": {"kind": store.kind, "reachable": await store.ping()},
        }
        return JSONResponse(body, status_code=200 if registry.ready else 503)

    @app.get(
        "/metrics",
        response_class=Response,
        responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}},
    )
    async def prometheus() -> Response:
        """Prometheus metrics (text exposition format)."""
        return Response(metrics.render(), media_type=CONTENT_TYPE_LATEST)

    mount_ui(app, tenant_of)  # the A/B viewer: GET /ui and its small API (service/ui)
    _publish_bodies(app, [PredictRequest, MapIn])
    return app


def _json_body(schema: str) -> dict[str, Any]:
    """OpenAPI of a route that reads its JSON body raw: the schema that body must match."""
    ref = {"$ref": f"#/components/schemas/{schema}"}
    return {"requestBody": {"required": True, "content": {"application/json": {"schema": ref}}}}


def _publish_bodies(app: FastAPI, models: list[type[BaseModel]]) -> None:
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


def _register_map(
    core: PredictionCore, map_id: str, body: bytes, tenant: str
) -> tuple[MapInfo, bool]:
    try:
        map_in = MapIn.model_validate_json(body)
    except ValidationError as e:
        raise from_pydantic(e.errors()) from e
    return core.put_map(map_id, map_in, tenant)


def _error_body(e: ServiceError) -> dict[str, Any]:
    first = e.errors[0] if e.errors else None
    return ErrorResponse(
        error=e.code,
        message=str(e),
        field=first.field if first else "",
        details=[ErrorDetail(field=f.field, message=f.message) for f in e.errors],
    ).model_dump()


def _add_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ServiceError)
    async def service_error(request: Request, e: ServiceError) -> JSONResponse:
        return JSONResponse(
            _error_body(e), status_code=e.status, headers=getattr(e, "headers", None)
        )

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, e: RequestValidationError) -> JSONResponse:
        error = from_pydantic(e.errors())
        return JSONResponse(_error_body(error), status_code=error.status)

    @app.exception_handler(HTTPException)
    async def http_error(request: Request, e: HTTPException) -> JSONResponse:
        code, message = f"http_{e.status_code}", str(e.detail)
        body = ErrorResponse(error=code, message=message, field="", details=[])
        return JSONResponse(body.model_dump(), status_code=e.status_code, headers=e.headers)

    @app.exception_handler(Exception)
    async def internal_error(request: Request, e: Exception) -> JSONResponse:
        log.exception("internal error on %s", request.url.path)
        body = ErrorResponse(error="internal", message="internal error", field="", details=[])
        return JSONResponse(body.model_dump(), status_code=500)


class BodyTooLarge(HTTPException):
    def __init__(self, limit: int) -> None:
        super().__init__(413, f"request body larger than {limit} bytes")


def _body_limit(settings: Settings) -> Callable[[Scope], int]:
    def limit_for(scope: Scope) -> int:
        if scope["method"] == "PUT" and scope["path"].startswith(MAPS_PREFIX):
            return settings.max_map_bytes
        return settings.max_body_bytes

    return limit_for


class BodyLimit:
    """413 before a too large body is parsed: at the first read when ``Content-Length`` is
    over the limit, else as soon as the bytes received pass it, so a missing or lying
    ``Content-Length`` cannot slip past. The error is raised inside the route's body read,
    so it is rendered (and counted) like every other error of that route."""

    def __init__(self, app: ASGIApp, limit_for: Callable[[Scope], int]) -> None:
        self.app = app
        self.limit_for = limit_for

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.limit_for(scope)
        length = dict(scope["headers"]).get(b"content-length", b"")
        declared = int(length) if length.isdigit() else 0
        received = 0

        async def counted() -> Message:
            nonlocal received
            if declared > limit:
                # an HTTPException, so FastAPI's body reader re-raises it to our handler
                raise BodyTooLarge(limit)
            message = await receive()
            received += len(message.get("body", b""))
            if received > limit:
                raise BodyTooLarge(limit)
            return message

        await self.app(scope, counted, send)


class RequestMetrics:
    """Counts and times every request by route template, model and status."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = 500

        async def recorded(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, recorded)
        finally:
            route = scope.get("route")
            labels = (
                getattr(route, "path", "unmatched"),
                scope.get("state", {}).get("model", "none"),
                str(status),
            )
            self.metrics.requests.labels(*labels).inc()
            self.metrics.latency.labels(*labels).observe(time.perf_counter() - started)
