"""The gRPC side of the tenant rule (:mod:`pop.service.ops.auth`), as a server interceptor:
every ``PredictionService`` call authenticated (when keys are configured), held to its
tenant's limits (:mod:`pop.service.ops.limits`), its bytes checked to be a message, and
counted while it runs, or refused while the server drains (:mod:`pop.service.ops.admission`).
A refused call is answered by a handler that only aborts, before any header is sent, so the
servicer never runs and the client may retry it; the health and reflection services pass
untouched.

Every call that ends with an abort (a refusal here, the servicer's errors) ends it in the
handlers of this module, which take the abort's exception out of the frames it went through
(:func:`_settled`): gRPC keeps that exception in its call state, and its traceback holds the
frames that hold the call's context (and so that state) and its request, a reference cycle
that only a full collection frees, which ``gc.freeze()`` makes rare (issue 31, finding 1: a
refused 11 MiB request kept 30 MiB each).
"""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable
from typing import Any

import grpc
from google.protobuf.message import DecodeError

from pop.service.errors import Draining, MalformedRequest, ServiceError
from pop.service.ops.admission import Admission
from pop.service.ops.auth import Tenants
from pop.service.ops.limits import RateLimited, TenantLimits
from pop.service.ops.metrics import Metrics
from pop.service.rpc.status import abort

OPEN_GRPC_PREFIXES = ("/grpc.health.v1.Health/", "/grpc.reflection.")


class GrpcTenantGate(grpc.aio.ServerInterceptor):
    """The interceptor of the module's rule; ``metrics`` counts what it refuses."""

    def __init__(
        self,
        tenants: Tenants,
        limits: TenantLimits,
        admission: Admission,
        metrics: Metrics | None = None,
    ) -> None:
        self.tenants = tenants
        self.limits = limits
        self.admission = admission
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
        return _guarded(handler, self.limits, self.admission, tenant, self._count)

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


def _settled(aborted: grpc.aio.AbortError) -> None:
    """Forget where the abort was raised: its traceback (the frames of the call, which hold
    its context, its request and what was parsed from it) and the error it ended (whose
    traceback holds them too). Called by the outermost handler of a call, which then returns
    instead of raising: gRPC raises the abort again itself (``raise_for_termination``) and
    ends the call with the status it sent, and the call's state, which holds the abort, is
    freed when the call ends, with nothing in it that points back."""
    aborted.__traceback__ = None
    aborted.__context__ = aborted.__cause__ = None


def _refusing(handler: grpc.RpcMethodHandler, e: ServiceError) -> grpc.RpcMethodHandler:
    async def refuse(request: Any, context: grpc.aio.ServicerContext) -> Any:
        try:
            await abort(context, e)
        except grpc.aio.AbortError as aborted:
            _settled(aborted)

    kinds = {
        (False, False): grpc.unary_unary_rpc_method_handler,
        (False, True): grpc.unary_stream_rpc_method_handler,
        (True, False): grpc.stream_unary_rpc_method_handler,
        (True, True): grpc.stream_stream_rpc_method_handler,
    }
    make = kinds[(handler.request_streaming, handler.response_streaming)]
    # the bytes are not read at all: a refused caller's garbage must get the refusal
    # (UNAUTHENTICATED, RESOURCE_EXHAUSTED), not gRPC's UNKNOWN for a failed deserializer
    return make(
        refuse,
        request_deserializer=_unread,
        response_serializer=handler.response_serializer,
    )


def _unread(data: bytes) -> None:
    return None


class _Malformed:
    """What the wire carried where a message should have been: bytes that do not parse."""

    def __init__(self, message_type: str, error: str) -> None:
        self.message = f"not a valid {message_type} message ({error or 'wire format corrupt'})"

    def error(self) -> ServiceError:
        # a new error each time, never one kept here: raised, its traceback would hold the
        # frame that holds this, a cycle through the call's context (see _settled)
        return MalformedRequest.at("", self.message)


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
    admission: Admission,
    tenant: str,
    count: Callable[[ServiceError], None],
) -> grpc.RpcMethodHandler:
    """The servicer's handler behind the admission (counted while it runs, refused while the
    server drains) and the malformed-bytes check, streams also behind the tenant's
    open-stream limit. Admission is taken when the handler begins, not when the call is
    matched: a call cancelled before its request arrived never runs its handler, and would
    never be released."""
    kwargs = {
        "request_deserializer": _safe(handler.request_deserializer),
        "response_serializer": handler.response_serializer,
    }
    if not handler.request_streaming and not handler.response_streaming:
        unary = handler.unary_unary

        async def admitted_unary(request: Any, context: grpc.aio.ServicerContext) -> Any:
            try:
                admission.admit("grpc")
            except Draining as e:
                await abort(context, e)  # no header sent yet: the client's policy retries it
            try:
                if isinstance(request, _Malformed):
                    error = request.error()
                    count(error)
                    await abort(context, error)
                return await unary(request, context)
            finally:
                admission.release("grpc")

        async def checked(request: Any, context: grpc.aio.ServicerContext) -> Any:
            try:
                return await admitted_unary(request, context)
            except grpc.aio.AbortError as aborted:
                _settled(aborted)
                return None

        return grpc.unary_unary_rpc_method_handler(checked, **kwargs)
    if handler.request_streaming and handler.response_streaming:
        behavior = handler.stream_stream

        async def limited(requests: Any, context: grpc.aio.ServicerContext) -> Any:
            try:
                limits.open_stream(tenant)
            except RateLimited as e:
                count(e)
                await abort(context, e)
                return
            try:
                frames = _checked_frames(requests, limits, tenant, count)
                async with contextlib.aclosing(behavior(frames, context)) as results:
                    async for result in results:
                        yield result
            finally:
                limits.close_stream(tenant)

        async def admitted(requests: Any, context: grpc.aio.ServicerContext) -> Any:
            try:
                admission.admit("grpc")
            except Draining as e:
                await abort(context, e)
                return
            try:
                # closed here, not whenever the collector finds it: the call counts as in
                # flight (and its stream as open) until its cleanup has run
                async with contextlib.aclosing(limited(requests, context)) as results:
                    async for result in results:
                        yield result
            finally:
                admission.release("grpc")

        async def settled(requests: Any, context: grpc.aio.ServicerContext) -> Any:
            try:
                async with contextlib.aclosing(admitted(requests, context)) as results:
                    async for result in results:
                        yield result
            except grpc.aio.AbortError as aborted:
                _settled(aborted)

        return grpc.stream_stream_rpc_method_handler(settled, **kwargs)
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
            count(request.error())
            raise request.error()
        if not first:
            await limits.frame_token(tenant)
        first = False
        yield request
