"""The gRPC face of :mod:`service.errors`: one table from service errors to status codes,
and one way to end a call with one (the status, its message, and trailing metadata naming
the first offending field and the service's error code)."""

from __future__ import annotations

import grpc

from service.errors import ServiceError

ERROR_FIELD_KEY = "pop-error-field"  # trailing metadata: the first offending field
ERROR_CODE_KEY = "pop-error-code"  # trailing metadata: the service's error code

# by error code where one is listed (a full inference queue is not "unavailable"), else by
# the error's HTTP status; anything else is INTERNAL
STATUS_CODES: dict[int | str, grpc.StatusCode] = {
    "overloaded": grpc.StatusCode.RESOURCE_EXHAUSTED,
    400: grpc.StatusCode.INVALID_ARGUMENT,
    401: grpc.StatusCode.UNAUTHENTICATED,
    404: grpc.StatusCode.NOT_FOUND,
    409: grpc.StatusCode.FAILED_PRECONDITION,
    413: grpc.StatusCode.RESOURCE_EXHAUSTED,
    422: grpc.StatusCode.INVALID_ARGUMENT,
    429: grpc.StatusCode.RESOURCE_EXHAUSTED,
    503: grpc.StatusCode.UNAVAILABLE,
}


def status_code(e: ServiceError) -> grpc.StatusCode:
    """The gRPC code of a service error."""
    return STATUS_CODES.get(e.code) or STATUS_CODES.get(e.status, grpc.StatusCode.INTERNAL)


async def abort(context: grpc.aio.ServicerContext, e: ServiceError) -> None:
    """End the call with ``e``'s status code, message and trailers (raises AbortError)."""
    field = e.errors[0].field if e.errors else ""
    # metadata values must be ASCII; field paths are built from schema names and indices
    context.set_trailing_metadata(
        ((ERROR_FIELD_KEY, field.encode("ascii", "replace").decode()), (ERROR_CODE_KEY, e.code))
    )
    await context.abort(status_code(e), str(e))


def cancelled_code(context: grpc.aio.ServicerContext) -> grpc.StatusCode:
    """DEADLINE_EXCEEDED when a cancelled call ran out of time, else CANCELLED."""
    remaining = context.time_remaining()
    if remaining is not None and remaining <= 0:
        return grpc.StatusCode.DEADLINE_EXCEEDED
    return grpc.StatusCode.CANCELLED
