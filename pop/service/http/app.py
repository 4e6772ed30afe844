"""The HTTP transport: a thin FastAPI adapter over the service's request core.

``create_app(service)`` wires the parts :func:`pop.service.assembly.assemble` built into
middleware and routers; it builds nothing itself. The process host
(:mod:`pop.service.process`) starts the service's parts before HTTP serves and stops them
after it drained, so ``/livez`` answers at once and ``/readyz`` turns 200 only when every
model is ready. OpenAPI docs are at ``/docs`` and ``/openapi.json``.
"""

from __future__ import annotations

from collections.abc import Callable

from fastapi import FastAPI
from starlette.types import Scope

from pop.service.assembly import Service
from pop.service.http.errors import add_error_handlers
from pop.service.http.middleware import (
    BodyLimit,
    DrainGate,
    RequestMetrics,
    RequestTraces,
    TenantGate,
    is_open_path,
)
from pop.service.http.openapi import publish_bodies, publish_security
from pop.service.http.routes import maps, models, predictions, probes
from pop.service.ops.settings import Settings
from pop.service.schemas import MapIn, PredictRequest
from pop.service.ui.routes import mount_ui


def create_app(service: Service) -> FastAPI:
    app = FastAPI(
        title="POP prediction service",
        version="1",
        summary="Multimodal 6 s trajectory prediction for partially observed agents",
    )
    app.state.service = service  # for the routes' dependencies (pop/service/http/deps.py)
    # added innermost first: metrics see every answer, a draining server refuses before the
    # tenant gate spends a token of the tenant's rate, the gate refuses before the body limit
    app.add_middleware(BodyLimit, limit_for=_body_limit(service.settings))
    if service.tracing is not None:  # off: not even a middleware's call per request
        app.add_middleware(RequestTraces, tracing=service.tracing)
    app.add_middleware(
        TenantGate, tenants=service.tenants, limits=service.limits, metrics=service.metrics
    )
    app.add_middleware(DrainGate, admission=service.admission)
    app.add_middleware(RequestMetrics, metrics=service.metrics)
    add_error_handlers(app)
    for routes in (predictions, models, maps, probes):
        app.include_router(routes.router)
    mount_ui(app)  # the A/B viewer: GET /ui and its small API (pop/service/ui)
    publish_bodies(app, [PredictRequest, MapIn])
    publish_security(app, service.tenants.keys_required, is_open_path)
    return app


def create_probe_app(service: Service) -> FastAPI:
    """``/livez`` and ``/readyz`` alone, for the plain probe port (``POP_PROBE_PORT``): the
    orchestrator's probes work whatever the TLS settings (a kubelet's gRPC probe speaks no
    TLS, its HTTP probe shows no client certificate; issue 31, finding 5)."""
    app = FastAPI(openapi_url=None, docs_url=None, redoc_url=None)
    app.state.service = service
    app.include_router(probes.health)
    return app


def _body_limit(settings: Settings) -> Callable[[Scope], int]:
    def limit_for(scope: Scope) -> int:
        if scope["method"] == "PUT" and scope["path"].startswith(maps.MAPS_PREFIX):
            return settings.max_map_bytes
        return settings.max_body_bytes

    return limit_for
