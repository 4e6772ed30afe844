"""The gRPC face of :mod:`pop.service.errors`: one table from service errors to status codes,
and one way to end a call with one (the status, its message, and trailing metadata naming
the first offending field and the service's error code; on INVALID_ARGUMENT also the rich
status of the gRPC error model, a ``google.rpc.Status`` whose ``google.rpc.BadRequest``
lists every offending field, as HTTP's ``details`` do)."""

from __future__ import annotations

import grpc
from google.rpc import code_pb2, error_details_pb2, status_pb2

from pop.service.errors import MAX_REPORTED_ERRORS, RetryLater, ServiceError

ERROR_FIELD_KEY = "pop-error-field"  # trailing metadata: the first offending field
ERROR_CODE_KEY = "pop-error-code"  # trailing metadata: the service's error code
# trailing metadata: how long gRPC's retry policy waits before it sends the call again (its
# Retry-After), instead of its own backoff
RETRY_PUSHBACK_KEY = "grpc-retry-pushback-ms"
# trailing metadata: the serialized google.rpc.Status (what grpc_status.rpc_status reads)
STATUS_DETAILS_KEY = "grpc-status-details-bin"
# what an error's trailers (the message, percent-encoded, and the rich status, base64, which
# holds the message again) may take on the wire: a client refuses metadata past its soft
# limit (8 KiB by default) with a rising probability, and always past 16 KiB. Past the
# budget the message names the first fields only ("...; and 12 more: see the details"),
# then, if still needed, the rich status lists the first violations only
TRAILER_BUDGET_BYTES = 7 << 10
_OTHER_TRAILERS_BYTES = 400  # :status, content-type, grpc-status, pop-error-code, HPACK's 32 each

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


def error_status(e: ServiceError, code: grpc.StatusCode) -> tuple[str, status_pb2.Status | None]:
    """The message a call that ends with ``e`` says, and its ``google.rpc.Status``: for
    INVALID_ARGUMENT the call's code and message (as ``grpc_status.rpc_status.from_call``
    checks) and one ``BadRequest`` detail with a ``FieldViolation`` per offending field, in
    the order and under the cap (``MAX_REPORTED_ERRORS``) of HTTP's ``details``; None for
    any other code. Both fit in ``TRAILER_BUDGET_BYTES``."""
    message = str(e)
    if code != grpc.StatusCode.INVALID_ARGUMENT or not e.errors:
        return message, None
    field = e.errors[0].field
    budget = TRAILER_BUDGET_BYTES - _OTHER_TRAILERS_BYTES - len(ERROR_FIELD_KEY) - len(field)
    violations = [
        error_details_pb2.BadRequest.FieldViolation(field=f.field, description=f.message)
        for f in e.errors[:MAX_REPORTED_ERRORS]
    ]
    named = len(e.errors)  # fields the message names
    while True:
        status = status_pb2.Status(code=code_pb2.INVALID_ARGUMENT, message=message)
        status.details.add().Pack(error_details_pb2.BadRequest(field_violations=violations))
        size = _percent_encoded_size(message) + 4 * -(-status.ByteSize() // 3)  # base64
        if size <= budget or (named == 1 and len(violations) == 1):
            return message, status
        if named > 1:
            named -= 1
            rest = len(e.errors) - named
            message = "; ".join(str(f) for f in e.errors[:named])
            message += f"; and {rest} more: see the details"
        else:
            violations.pop()


def _percent_encoded_size(message: str) -> int:
    """The size of ``grpc-message`` on the wire: bytes outside printable ASCII and ``%``
    take three."""
    return sum(1 if 0x20 <= b <= 0x7E and b != 0x25 else 3 for b in message.encode())


async def abort(context: grpc.aio.ServicerContext, e: ServiceError) -> None:
    """End the call with ``e``'s status code, message and trailers (raises AbortError)."""
    code = status_code(e)
    field = e.errors[0].field if e.errors else ""
    # metadata values must be ASCII; field paths are built from schema names and indices
    trailers: list[tuple[str, str | bytes]] = [
        (ERROR_FIELD_KEY, field.encode("ascii", "replace").decode()),
        (ERROR_CODE_KEY, e.code),
    ]
    if isinstance(e, RetryLater):
        trailers.append((RETRY_PUSHBACK_KEY, str(e.retry_after_s * 1000)))
    message, status = error_status(e, code)
    if status is not None:
        trailers.append((STATUS_DETAILS_KEY, status.SerializeToString()))
    context.set_trailing_metadata(tuple(trailers))
    await context.abort(code, message)


def cancelled_code(context: grpc.aio.ServicerContext) -> grpc.StatusCode:
    """DEADLINE_EXCEEDED when a cancelled call ran out of time, else CANCELLED."""
    remaining = context.time_remaining()
    if remaining is not None and remaining <= 0:
        return grpc.StatusCode.DEADLINE_EXCEEDED
    return grpc.StatusCode.CANCELLED
