"""API keys and tenants: who is calling, for both transports.

Keys come from ``POP_API_KEYS`` (``key1=tenantA,key2=tenantB``) and/or the file
``POP_API_KEYS_FILE`` (the same pairs, one per line or comma separated; ``#`` starts a
comment). Each key names its tenant; several keys may share a tenant (rotation). A key is
sent as ``Authorization: Bearer <key>`` or ``X-API-Key: <key>`` (HTTP headers, gRPC
metadata). Candidates are compared with :func:`hmac.compare_digest` on SHA-256 digests
against every configured key, so the time taken says nothing about which key (or which
prefix, or which length) came close.

The tenant rule, one for both transports:

- keys configured: the key decides the tenant; a missing or unknown key is refused (HTTP
  401 with ``WWW-Authenticate``, gRPC UNAUTHENTICATED). ``POP_TENANT_HEADER`` is ignored
  then: a caller cannot choose another tenant by a header.
- no keys, ``POP_TENANT_HEADER`` set: the header (gRPC: metadata of the same name, lower
  case) names the tenant, for a trusted gateway that has authenticated the caller.
- neither: every caller is tenant ``default`` (the service as it was).

:class:`TenantGate` is the HTTP side (an ASGI middleware before the body is read: it also
applies the per-tenant limits of :mod:`service.limits`); :class:`GrpcTenantGate` the gRPC
one (a server interceptor). ``/livez``, ``/readyz``, ``/metrics``, the OpenAPI docs, the
viewer's static page and the gRPC health and reflection services stay open.
"""

from __future__ import annotations

import hashlib
import hmac
import json
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable, Mapping
from typing import Any

import grpc
from google.protobuf.message import DecodeError
from starlette.types import ASGIApp, Receive, Scope, Send

from service.errors import FieldError, MalformedRequest, RequestError, ServiceError
from service.limits import RateLimited, TenantLimits
from service.metrics import Metrics
from service.settings import Settings, SettingsError

DEFAULT_TENANT = "default"
MAX_TENANT_CHARS = 128
API_KEY_HEADER = "x-api-key"
OPEN_PATHS = frozenset(
    {"/livez", "/readyz", "/metrics", "/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc"}
)
OPEN_PREFIXES = ("/ui/static/",)
OPEN_PAGES = frozenset({"/ui", "/ui/"})  # the viewer's page; its API (/ui/api/...) is not open
OPEN_GRPC_PREFIXES = ("/grpc.health.v1.Health/", "/grpc.reflection.")


class Unauthenticated(ServiceError):
    """No key, or a key that is not configured: nothing ran. HTTP 401, gRPC UNAUTHENTICATED."""

    status = 401
    code = "unauthenticated"
    headers = {"WWW-Authenticate": 'Bearer realm="pop"'}


def parse_keys(text: str, source: str) -> dict[str, str]:
    """``key=tenant`` pairs (comma or newline separated, ``#`` comments) → key → tenant;
    ``source`` names the setting in errors (never the key itself)."""
    keys: dict[str, str] = {}
    for n, raw_line in enumerate(text.splitlines(), 1):
        for part in raw_line.split("#", 1)[0].split(","):
            part = part.strip()
            if not part:
                continue
            key, sep, tenant = (s.strip() for s in part.partition("="))
            where = f"{source} (line {n})" if "\n" in text.strip() else source
            if not sep or not key or not tenant:
                raise SettingsError(f"{where}: expected key=tenant pairs")
            if len(tenant) > MAX_TENANT_CHARS:
                raise SettingsError(f"{where}: tenant longer than {MAX_TENANT_CHARS} characters")
            if not key.isascii() or not key.isprintable() or " " in key:
                raise SettingsError(f"{where}: keys are printable ASCII without spaces")
            if keys.get(key, tenant) != tenant:
                raise SettingsError(f"{where}: one key is given for two tenants")
            keys[key] = tenant
    return keys


def load_keys(settings: Settings) -> dict[str, str]:
    keys: dict[str, str] = {}
    if settings.api_keys:
        keys.update(parse_keys(settings.api_keys, "POP_API_KEYS"))
    if settings.api_keys_file is not None:
        try:
            text = settings.api_keys_file.read_text()
        except OSError as e:
            raise SettingsError(f"POP_API_KEYS_FILE={settings.api_keys_file}: {e}") from e
        for key, tenant in parse_keys(text, f"POP_API_KEYS_FILE={settings.api_keys_file}").items():
            if keys.get(key, tenant) != tenant:
                raise SettingsError("POP_API_KEYS and POP_API_KEYS_FILE give one key two tenants")
            keys[key] = tenant
    if (settings.api_keys or settings.api_keys_file) and not keys:
        raise SettingsError("POP_API_KEYS / POP_API_KEYS_FILE: set but no key=tenant pair")
    return keys


def _digest(key: str) -> bytes:
    return hashlib.sha256(key.encode("utf-8", "surrogateescape")).digest()


class Tenants:
    """The tenant of a call, from its key or its tenant header (see the module's rule)."""

    def __init__(self, settings: Settings) -> None:
        self._keys = [(_digest(k), t) for k, t in load_keys(settings).items()]
        self.header_name = settings.tenant_header or None
        self.header = (settings.tenant_header or "").lower() or None

    @property
    def keys_required(self) -> bool:
        return bool(self._keys)

    def resolve(self, values: Mapping[str, str], where: str) -> str:
        """``values``: the call's headers or metadata, lower-case names; ``where`` is
        ``headers`` or ``metadata`` (for field paths)."""
        if self._keys:
            return self._by_key(values, where)
        if self.header is None:
            return DEFAULT_TENANT
        value = values.get(self.header, "")
        if len(value) > MAX_TENANT_CHARS:
            name = self.header_name if where == "headers" else self.header
            raise RequestError.at(f"{where}.{name}", f"at most {MAX_TENANT_CHARS} characters")
        return value or DEFAULT_TENANT

    def _by_key(self, values: Mapping[str, str], where: str) -> str:
        auth = values.get("authorization", "")
        scheme, _, token = auth.strip().partition(" ")
        if auth and scheme.lower() == "bearer" and token.strip():
            key, field = token.strip(), f"{where}.authorization"
        elif values.get(API_KEY_HEADER):
            key, field = values[API_KEY_HEADER].strip(), f"{where}.{API_KEY_HEADER}"
        else:
            raise Unauthenticated.at(
                f"{where}.authorization",
                "an API key is required: send 'Authorization: Bearer <key>' or 'X-API-Key: <key>'",
            )
        candidate = _digest(key)
        found = None
        for digest, tenant in self._keys:  # every key, match or not: constant time
            if hmac.compare_digest(digest, candidate):
                found = tenant
        if found is None:
            raise Unauthenticated.at(field, "unknown API key")
        return found


# -- HTTP ------------------------------------------------------------------------------------


def is_open_path(path: str) -> bool:
    return path in OPEN_PATHS or path in OPEN_PAGES or path.startswith(OPEN_PREFIXES)


def _error_json(e: ServiceError) -> bytes:
    first = e.errors[0] if e.errors else FieldError("", str(e))
    body = {
        "error": e.code,
        "message": str(e),
        "field": first.field,
        "details": [{"field": f.field, "message": f.message} for f in e.errors],
    }
    return json.dumps(body).encode()


class TenantGate:
    """HTTP: the caller's tenant into ``scope["state"]["tenant"]``, or 401 / 429 / 422 before
    the route runs and before its body is read."""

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
            await _send_error(send, e)
            return
        scope.setdefault("state", {})["tenant"] = tenant
        await self.app(scope, receive, send)


async def _send_error(send: Send, e: ServiceError) -> None:
    body = _error_json(e)
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    headers += [
        (k.lower().encode(), v.encode()) for k, v in (getattr(e, "headers", None) or {}).items()
    ]
    await send({"type": "http.response.start", "status": e.status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


# -- gRPC ------------------------------------------------------------------------------------

_GRPC_CODES = {
    Unauthenticated: grpc.StatusCode.UNAUTHENTICATED,
    RateLimited: grpc.StatusCode.RESOURCE_EXHAUSTED,
    RequestError: grpc.StatusCode.INVALID_ARGUMENT,
    MalformedRequest: grpc.StatusCode.INVALID_ARGUMENT,
}


class GrpcTenantGate(grpc.aio.ServerInterceptor):
    """gRPC: every PredictionService call authenticated (when keys are configured), held to
    its tenant's limits, and its bytes checked to be a message; a refused call is answered by
    a handler that only aborts, so the servicer never runs (health and reflection pass
    untouched)."""

    def __init__(
        self, tenants: Tenants, limits: TenantLimits, metrics: Metrics | None = None
    ) -> None:
        self.tenants = tenants
        self.limits = limits
        self.metrics = metrics

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        handler = await continuation(details)
        if handler is None or details.method.startswith(OPEN_GRPC_PREFIXES):
            return handler
        metadata = tenant_metadata(details.invocation_metadata or ())
        try:
            tenant = self.tenants.resolve(metadata, "metadata")
            self.limits.take_request(tenant)
        except ServiceError as e:
            self._count(e)
            return _refusing(handler, e)
        return _guarded(handler, self.limits, tenant, self._count)

    def _count(self, e: ServiceError) -> None:
        if self.metrics is not None:
            self.metrics.refused.labels("grpc", e.code).inc()


def tenant_metadata(pairs: Iterable[Any]) -> dict[str, str]:
    """gRPC metadata as the lower-case name → value mapping :meth:`Tenants.resolve` reads."""
    out: dict[str, str] = {}
    for key, value in pairs:
        if isinstance(value, str):  # binary (-bin) metadata carries no key or tenant
            out.setdefault(key.lower(), value)
    return out


async def _abort(context: grpc.aio.ServicerContext, e: ServiceError) -> None:
    from service.grpc_api import ERROR_CODE_KEY, ERROR_FIELD_KEY  # the servicer's trailers

    field = e.errors[0].field if e.errors else ""
    context.set_trailing_metadata(((ERROR_FIELD_KEY, field), (ERROR_CODE_KEY, e.code)))
    await context.abort(_GRPC_CODES.get(type(e), grpc.StatusCode.INTERNAL), str(e))


def _refusing(handler: grpc.RpcMethodHandler, e: ServiceError) -> grpc.RpcMethodHandler:
    async def refuse(request: Any, context: grpc.aio.ServicerContext) -> Any:
        await _abort(context, e)

    kinds = {
        (False, False): grpc.unary_unary_rpc_method_handler,
        (False, True): grpc.unary_stream_rpc_method_handler,
        (True, False): grpc.stream_unary_rpc_method_handler,
        (True, True): grpc.stream_stream_rpc_method_handler,
    }
    make = kinds[(handler.request_streaming, handler.response_streaming)]
    return make(
        refuse,
        request_deserializer=handler.request_deserializer,
        response_serializer=handler.response_serializer,
    )


class _Malformed:
    """What the wire carried where a message should have been: bytes that do not parse."""

    def __init__(self, message_type: str, error: str) -> None:
        self.error = MalformedRequest.at(
            "", f"not a valid {message_type} message ({error or 'wire format corrupt'})"
        )


def _safe(deserialize: Callable[[bytes], Any] | None) -> Callable[[bytes], Any] | None:
    """A deserializer that hands undecodable bytes on as :class:`_Malformed` (gRPC's own
    answer to them would be UNKNOWN), so that the call can say INVALID_ARGUMENT."""
    if deserialize is None:
        return None
    owner = getattr(deserialize, "__self__", None)
    name = getattr(getattr(owner, "DESCRIPTOR", None), "full_name", "protobuf")

    def parse(data: bytes) -> Any:
        try:
            return deserialize(data)
        except DecodeError as e:
            return _Malformed(name, str(e))

    return parse


def _guarded(
    handler: grpc.RpcMethodHandler,
    limits: TenantLimits,
    tenant: str,
    count: Callable[[ServiceError], None],
) -> grpc.RpcMethodHandler:
    """The servicer's handler behind the malformed-bytes check, streams also behind the
    tenant's open-stream limit."""
    kwargs = {
        "request_deserializer": _safe(handler.request_deserializer),
        "response_serializer": handler.response_serializer,
    }
    if not handler.request_streaming and not handler.response_streaming:
        unary = handler.unary_unary

        async def checked(request: Any, context: grpc.aio.ServicerContext) -> Any:
            if isinstance(request, _Malformed):
                count(request.error)
                await _abort(context, request.error)
            return await unary(request, context)

        return grpc.unary_unary_rpc_method_handler(checked, **kwargs)
    if handler.request_streaming and handler.response_streaming:
        behavior = handler.stream_stream

        async def limited(requests: Any, context: grpc.aio.ServicerContext) -> Any:
            try:
                limits.open_stream(tenant)
            except RateLimited as e:
                count(e)
                await _abort(context, e)
                return
            try:
                frames = _checked_frames(requests, limits, tenant, count)
                async for result in behavior(frames, context):
                    yield result
            finally:
                limits.close_stream(tenant)

        return grpc.stream_stream_rpc_method_handler(limited, **kwargs)
    return handler


async def _checked_frames(
    requests: AsyncIterator[Any],
    limits: TenantLimits,
    tenant: str,
    count: Callable[[ServiceError], None],
) -> AsyncIterator[Any]:
    """A stream's frames: each after the first takes a token of the tenant's rate, waiting
    for it when there is none (the stream slows to the rate; the opening took the first). A
    frame that does not parse ends the stream with INVALID_ARGUMENT: without its sequence
    number it cannot be answered on its own."""
    first = True
    async for request in requests:
        if isinstance(request, _Malformed):
            count(request.error)
            raise request.error
        if not first:
            await limits.frame_token(tenant)
        first = False
        yield request
