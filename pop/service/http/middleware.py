"""ASGI middleware of the HTTP app, outermost first: request metrics, the drain gate (calls in
flight, refusals while the server shuts down: :mod:`pop.service.ops.admission`), the tenant gate
(keys, tenant, per-tenant limits: :mod:`pop.service.ops.auth`, :mod:`pop.service.ops.limits`),
the request traces when they are on (:mod:`pop.service.ops.tracing`), the body limit. Each
refuses before any body is read."""

from __future__ import annotations

import time
from collections.abc import Callable

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from pop.service.errors import Draining, ServiceError
from pop.service.http.connections import BEGAN
from pop.service.http.errors import BodyTooLarge, send_error
from pop.service.ops import request_ids
from pop.service.ops.admission import Admission
from pop.service.ops.auth import Tenants
from pop.service.ops.limits import TenantLimits
from pop.service.ops.metrics import Metrics
from pop.service.ops.request_ids import request_id
from pop.service.ops.tracing import AGENTS, MODEL, REQUEST_ID, TRANSPORT, Tracing

REQUEST_ID_HEADER = request_ids.HEADER.encode()

# paths that need neither a key nor a tenant, and take nothing of a tenant's limits
OPEN_PATHS = frozenset(
    {"/livez", "/readyz", "/metrics", "/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc"}
)
OPEN_PREFIXES = ("/ui/static/",)
OPEN_PAGES = frozenset({"/ui", "/ui/"})  # the viewer's page; its API (/ui/api/...) is not open
TRACED_PATHS = frozenset({"/v1/predict", "/v1/compare"})  # POST: the predict family


def is_open_path(path: str) -> bool:
    return path in OPEN_PATHS or path in OPEN_PAGES or path.startswith(OPEN_PREFIXES)


CONNECTION_CLOSE = (b"connection", b"close")


class DrainGate:
    """Every call but the open paths' counted while it runs (:class:`Admission`); while the
    server drains a new one is refused (503 ``draining`` with ``Retry-After``), and every
    answer, the open paths' too, closes its connection, so that the client's next call opens
    a new one, which the load balancer gives to a replica that is still ready (and no kept
    connection holds the drain: :mod:`pop.service.http.connections`)."""

    def __init__(self, app: ASGIApp, admission: Admission) -> None:
        self.app = app
        self.admission = admission

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def closing(message: Message) -> None:
            if message["type"] == "http.response.start" and self.admission.draining:
                message = {**message, "headers": [*message.get("headers", []), CONNECTION_CLOSE]}
            await send(message)

        if is_open_path(scope["path"]):
            await self.app(scope, receive, closing)
            return
        try:
            self.admission.admit("http", began=scope.get("state", {}).get(BEGAN))
        except Draining as e:
            # read the body first: closing a connection with unread bytes resets it, and
            # the client, still sending, would see a ReadError instead of the 503
            await _read_to_end(receive)
            await send_error(closing, e)
            return
        try:
            await self.app(scope, receive, closing)
        finally:
            self.admission.release("http")


async def _read_to_end(receive: Receive) -> None:
    """Receive (and drop) the rest of the request's body."""
    while True:
        message = await receive()
        if message["type"] != "http.request" or not message.get("more_body", False):
            return


class TenantGate:
    """The caller's tenant into ``scope["state"]["tenant"]``, or 401 / 429 / 422 before the
    route runs and before its body is read."""

    def __init__(
        self, app: ASGIApp, tenants: Tenants, limits: TenantLimits, metrics: Metrics | None = None
    ) -> None:
        self.app = app
        self.tenants = tenants
        self.limits = limits
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or is_open_path(scope["path"]):
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        try:
            tenant = self.tenants.resolve(headers, "headers")
            self.limits.take_request(tenant)
        except ServiceError as e:
            if self.metrics is not None:
                self.metrics.refused.labels("http", e.code).inc()
            await send_error(send, e)
            return
        scope.setdefault("state", {})["tenant"] = tenant
        await self.app(scope, receive, send)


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
    """Counts and times every request by route template, method, model and status, and gives
    it its request id (:mod:`pop.service.ops.request_ids`): in the logs while it runs and in the
    answer's ``x-request-id`` header, errors included."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = 500
        given = next((v for k, v in scope["headers"] if k == REQUEST_ID_HEADER), None)
        rid = request_id(given.decode("latin-1") if given is not None else None)
        request_ids.current.set(rid)

        async def recorded(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                headers = [(k, v) for k, v in message.get("headers", []) if k != REQUEST_ID_HEADER]
                message = {**message, "headers": [*headers, (REQUEST_ID_HEADER, rid.encode())]}
            await send(message)

        try:
            await self.app(scope, receive, recorded)
        finally:
            route = scope.get("route")
            labels = (
                getattr(route, "path", "unmatched"),
                scope.get("method", ""),
                scope.get("state", {}).get("model", "none"),
                str(status),
            )
            self.metrics.requests.labels(*labels).inc()
            self.metrics.latency.labels(*labels).observe(time.perf_counter() - started)


class RequestTraces:
    """A server span per predict-family request, named by its route (``POST /v1/predict``),
    with the stage spans of what the route left in the request's state (``stages``, beside
    ``model`` and ``agents``); an error answer (4xx, 5xx) is the span's error status.
    Installed only when traces are on; inside the tenant gate, so that refused calls make no
    span (they are counted in ``pop_refused_total``), as on gRPC."""

    def __init__(self, app: ASGIApp, tracing: Tracing) -> None:
        self.app = app
        self.tracing = tracing

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path")
        if scope["type"] != "http" or scope["method"] != "POST" or path not in TRACED_PATHS:
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1"): v.decode("latin-1") for k, v in scope["headers"]}
        call = self.tracing.begin(
            f"POST {path}",
            headers,
            {
                "http.request.method": "POST",
                "http.route": path,
                TRANSPORT: "http",
                REQUEST_ID: request_ids.current.get(),  # RequestMetrics, outside, gave it
            },
        )
        status = 500

        async def recorded(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, recorded)
        finally:
            state = scope.get("state", {})
            self.tracing.end(
                call,
                state.get("stages"),
                str(status) if status >= 400 else None,
                {
                    "http.response.status_code": status,
                    MODEL: state.get("model"),
                    AGENTS: state.get("agents"),
                },
            )
