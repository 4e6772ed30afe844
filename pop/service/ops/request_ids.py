"""Request ids: every answer carries one (``x-request-id``, HTTP header or gRPC metadata), and
every log line written while the request runs names it.

A client's own id (1–128 characters of letters, digits, ``.``, ``_``, ``-``, ``:``) is kept, so
that one id follows a call through the client's logs and ours; anything else is replaced by a
fresh random one. The id lives in a context variable for the request's task; the inference
worker runs batches of several requests, so its log lines name none.
"""

from __future__ import annotations

import contextvars
import logging
import re
import uuid

HEADER = "x-request-id"
_VALID = re.compile(r"[A-Za-z0-9._:\-]{1,128}")
NO_REQUEST = "-"

current: contextvars.ContextVar[str] = contextvars.ContextVar("pop_request_id", default=NO_REQUEST)


def request_id(given: str | None) -> str:
    """The client's id if it is a usable one, else a new one."""
    if given is not None and _VALID.fullmatch(given):
        return given
    return uuid.uuid4().hex


class RequestIdFilter(logging.Filter):
    """Puts the current request's id on every record as ``request_id`` (``-`` outside one)."""

    def filter(self, record: logging.LogRecord) -> bool:
        record.request_id = current.get()
        return True
