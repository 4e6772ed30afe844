"""The HTTP face of :mod:`pop.service.errors`: one JSON error body (``ErrorResponse``) for every
refusal, whether a route raised it, FastAPI's validation found it, or a middleware refused
the call before any route ran."""

from __future__ import annotations

import logging

import orjson
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException
from starlette.requests import ClientDisconnect
from starlette.responses import Response
from starlette.types import Send

from pop.service.errors import ServiceError, from_pydantic
from pop.service.schemas import ErrorDetail, ErrorResponse

log = logging.getLogger(__name__)

# nginx's "client closed request": the client went away before its body arrived; no answer
# can reach it, and it is no error of the service's (metrics, logs)
CLIENT_CLOSED_REQUEST = 499


def error_body(e: ServiceError) -> dict:
    """The ``ErrorResponse`` of a service error: its code, message, first field, all fields."""
    first = e.errors[0] if e.errors else None
    return ErrorResponse(
        error=e.code,
        message=str(e),
        field=first.field if first else "",
        details=[ErrorDetail(field=f.field, message=f.message) for f in e.errors],
    ).model_dump()


def error_headers(e: ServiceError) -> dict[str, str] | None:
    """Headers an error carries (``WWW-Authenticate``, ``Retry-After``), if any."""
    return getattr(e, "headers", None)


def error_response(e: ServiceError) -> JSONResponse:
    return JSONResponse(error_body(e), status_code=e.status, headers=error_headers(e))


async def send_error(send: Send, e: ServiceError) -> None:
    """The error response straight onto an ASGI ``send``: for middleware that refuses a call
    before the app (and its exception handlers) runs."""
    body = orjson.dumps(error_body(e))
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    headers += [(k.lower().encode(), v.encode()) for k, v in (error_headers(e) or {}).items()]
    await send({"type": "http.response.start", "status": e.status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


class BodyTooLarge(HTTPException):
    def __init__(self, limit: int) -> None:
        super().__init__(413, f"request body larger than {limit} bytes")


def add_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ServiceError)
    async def service_error(request: Request, e: ServiceError) -> JSONResponse:
        return error_response(e)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, e: RequestValidationError) -> JSONResponse:
        return error_response(from_pydantic(e.errors()))

    @app.exception_handler(HTTPException)
    async def http_error(request: Request, e: HTTPException) -> JSONResponse:
        code, message = f"http_{e.status_code}", str(e.detail)
        body = ErrorResponse(error=code, message=message, field="", details=[])
        return JSONResponse(body.model_dump(), status_code=e.status_code, headers=e.headers)

    @app.exception_handler(ClientDisconnect)
    async def client_disconnected(request: Request, e: ClientDisconnect) -> Response:
        log.info("client disconnected before its request was read: %s", request.url.path)
        return Response(status_code=CLIENT_CLOSED_REQUEST)  # uvicorn drops it: nobody listens

    @app.exception_handler(Exception)
    async def internal_error(request: Request, e: Exception) -> JSONResponse:
        log.exception("internal error on %s", request.url.path)
        body = ErrorResponse(error="internal", message="internal error", field="", details=[])
        return JSONResponse(body.model_dump(), status_code=500)
