"""The HTTP connections of the server, as the drain needs to see them (issue 31, finding 3).

uvicorn's httptools protocol (the C parser: docs/performance.md), which also notes when each
connection last received bytes and when the server read each request's first bytes. The
drain (:mod:`pop.service.process`) uses both:

- a request whose first bytes were read before the drain began is admitted, however long
  it waited for its handler behind a busy event loop, or for the rest of its headers (a
  slow upload): it was begun before the signal (:meth:`Admission.admit`'s ``began``);
- the server closes only once every open connection has been silent for ``IDLE_S``
  (:func:`idle`): a connection that was just opened, or answered and kept alive, may be
  sending its next request, and closing it would reset that request, which its client
  sees as a ReadError. A silent connection is closed (HTTP lets a server close an idle
  connection at any time; the SDK retries a reset idempotent call).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterable

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

# how long a connection must have been silent before a draining server closes it: longer
# than a busy client takes between connecting (or getting an answer) and sending a request
IDLE_S = 1.0
BEGAN = "pop.request_began"  # scope["state"] key: when the request's first bytes were read


class HttpConnection(HttpToolsProtocol):
    last_received = 0.0  # time.monotonic() of the newest bytes (or of the connection)

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        self.last_received = time.monotonic()
        super().connection_made(transport)

    def data_received(self, data: bytes) -> None:
        self.last_received = time.monotonic()
        super().data_received(data)

    def on_message_begin(self) -> None:
        # the parser calls this at a request's first byte, as it reads the bytes that carry it
        super().on_message_begin()
        self.scope["state"][BEGAN] = self.last_received


def idle(connections: Iterable[object], now: float | None = None) -> bool:
    """Every one of these connections has been silent for ``IDLE_S``."""
    now = time.monotonic() if now is None else now
    return all(
        now - c.last_received >= IDLE_S for c in connections if isinstance(c, HttpConnection)
    )
