"""``/livez``, ``/readyz`` and ``/metrics``: for the orchestrator and Prometheus, open to
every caller (no key, no tenant limits: :mod:`pop.service.http.middleware`). The two probes
(``health``) are also served alone on the plain probe port, whatever the TLS settings
(``POP_PROBE_PORT``: :func:`pop.service.http.app.create_probe_app`)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST

from pop.service.http.deps import ServiceDep

health = APIRouter()  # the probes
router = APIRouter()  # the probes and the metrics


@health.get("/livez")
async def livez() -> dict[str, str]:
    return {"status": "alive"}


@health.get(
    "/readyz", responses={503: {"description": "models loading or unusable, or shutting down"}}
)
async def readyz(service: ServiceDep) -> JSONResponse:
    registry, store = service.registry, service.store
    if service.admission.draining:  # SIGTERM: the load balancer should send calls elsewhere
        status = "draining"
    else:
        status = "ready" if registry.ready else ("failed" if registry.loaded else "loading")
    body = {
        "status": status,
        "models": {
            name: {"ready": e.ready, "version": e.version, "error": e.error}
            for name, e in registry.entries.items()
        },
        # the cache degrades gracefully, so it never makes the service unready
        "track_store": {"kind": store.kind, "reachable": await store.ping()},
    }
    return JSONResponse(body, status_code=200 if status == "ready" else 503)


router.include_router(health)


@router.get(
    "/metrics",
    response_class=Response,
    responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}},
)
async def prometheus(service: ServiceDep) -> Response:
    """Prometheus metrics (text exposition format)."""
    return Response(service.metrics.render(), media_type=CONTENT_TYPE_LATEST)
