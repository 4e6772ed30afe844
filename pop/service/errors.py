"""Errors the request core raises; every transport maps them to its own status codes.

A :class:`RequestError` carries one or more :class:`FieldError`, each naming the field by
its path in the request (``agents[3].history[7].t``), so a client can find what to fix.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from pydantic_core import ErrorDetails


@dataclass(frozen=True)
class FieldError:
    field: str  # "agents[3].history[7].t"; "" for the request as a whole
    message: str

    def __str__(self) -> str:
        return f"{self.field}: {self.message}" if self.field else self.message


class ServiceError(Exception):
    """Base of the errors a transport turns into a client-visible status."""

    status = 500
    code = "internal"

    def __init__(self, errors: Sequence[FieldError]) -> None:
        self.errors = list(errors)
        super().__init__("; ".join(str(e) for e in self.errors))

    @classmethod
    def at(cls, field: str, message: str) -> ServiceError:
        return cls([FieldError(field, message)])


class RequestError(ServiceError):
    """The request is invalid; nothing ran and nothing was stored."""

    status = 422
    code = "invalid_request"


class MalformedRequest(ServiceError):
    status = 400
    code = "malformed_request"


class NotFound(ServiceError):
    status = 404
    code = "not_found"


class TooLarge(ServiceError):
    status = 413
    code = "payload_too_large"


class Conflict(ServiceError):
    status = 409
    code = "conflict"


class ModelUnavailable(ServiceError):
    status = 503
    code = "model_unavailable"


class RetryLater(ServiceError):
    """Refused before anything ran: the same call may be sent again (elsewhere) after
    ``retry_after_s``, which HTTP says as ``Retry-After`` and gRPC as its retry pushback."""

    status = 503

    def __init__(self, errors: Sequence[FieldError], retry_after_s: int = 1) -> None:
        super().__init__(errors)
        self.retry_after_s = retry_after_s

    @classmethod
    def at(cls, field: str, message: str, retry_after_s: int = 1) -> RetryLater:
        return cls([FieldError(field, message)], retry_after_s)

    @property
    def headers(self) -> dict[str, str]:
        return {"Retry-After": str(self.retry_after_s)}


class Overloaded(RetryLater):
    """The inference queue is full: refused at once, nothing ran and nothing was stored
    past the cache merge. HTTP 503 with ``Retry-After``; gRPC RESOURCE_EXHAUSTED."""

    code = "overloaded"


class Draining(RetryLater):
    """The server is shutting down (SIGTERM): a call it had not begun is refused before
    anything runs, so that the client sends it to another replica. HTTP 503 with
    ``Retry-After``; gRPC UNAVAILABLE, which the SDK's retry policy retries."""

    code = "draining"


def field_path(loc: Iterable[str | int]) -> str:
    """A pydantic ``loc`` tuple → ``agents[3].history[7].t`` (a leading ``body`` dropped)."""
    parts = list(loc)
    if parts and parts[0] == "body":
        parts = parts[1:]
    out = ""
    for part in parts:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out


MAX_REPORTED_ERRORS = 20  # enough to fix a batch of mistakes, not a flood


def from_pydantic(errors: Sequence[ErrorDetails]) -> ServiceError:
    """Pydantic (or FastAPI) validation errors → a :class:`RequestError` with field paths;
    a body that is not JSON at all → :class:`MalformedRequest`."""
    fields = []
    for e in errors[:MAX_REPORTED_ERRORS]:
        if e.get("type") == "json_invalid":
            where = e.get("ctx", {}).get("error", "")
            return MalformedRequest.at("body", f"not valid JSON ({where})" if where else "not JSON")
        message = "unknown field" if e.get("type") == "extra_forbidden" else str(e.get("msg"))
        # a model-level error of ours names its field in ctx (pop.service.schemas.field_error)
        named = e.get("ctx", {}).get("field")
        loc = (*e.get("loc", ()), named) if isinstance(named, str) else e.get("loc", ())
        fields.append(FieldError(field_path(loc), message))
    return RequestError(fields)
