"""Which calls the service takes on, and the wait for the ones it took when it shuts down.

Both transports ask :class:`Admission` before they begin a call (HTTP:
``pop.service.http.middleware.DrainGate``; gRPC: ``pop.service.rpc.gate``) and tell it when the
call has ended, so one count covers every call in flight, whichever transport carried it and
wherever its work waits (the shared inference batcher included). On SIGTERM the process host
(:mod:`pop.service.process`) calls :meth:`Admission.drain`: from then on a new call is refused
with :class:`~pop.service.errors.Draining` (HTTP 503 with ``Retry-After``, gRPC UNAVAILABLE: the
SDK retries both, elsewhere), readiness says ``draining``, open streams end after their
current frame, and :meth:`Admission.settle` waits until the calls admitted before have ended.
A call whose first bytes the server had read before the drain began is admitted even when
its handler only starts later (an HTTP request waiting behind a busy event loop, or an
upload whose headers were still arriving): it was begun before the signal, and finishes.
The open paths (probes, metrics) are not counted: they answer while draining.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable

from pop.service.errors import Draining
from pop.service.ops.metrics import Metrics

RETRY_AFTER_S = 1  # what a refused call is told to wait before it is sent again (elsewhere)
POLL_S = 0.01


class Admission:
    def __init__(self, metrics: Metrics) -> None:
        self.metrics = metrics
        self.in_flight = 0
        self.in_flight_at_drain = 0  # what the drain waits for
        self.refused: dict[str, int] = {}  # per transport, since the drain began
        self.drain_began: float | None = None  # time.monotonic() of the drain
        self._draining = asyncio.Event()
        self._events = 0  # admissions, refusals and ends of calls: what a settle watches

    @property
    def draining(self) -> bool:
        return self._draining.is_set()

    def drain(self) -> None:
        """Refuse new calls from now on (idempotent)."""
        if not self.draining:
            self.in_flight_at_drain = self.in_flight
            self.drain_began = time.monotonic()
        self._draining.set()

    async def wait_draining(self) -> None:
        """Returns once :meth:`drain` has been called (streams watch this)."""
        await self._draining.wait()

    def admit(self, transport: str, began: float | None = None) -> None:
        """Count a call that is about to begin, or raise :class:`Draining` (nothing ran).
        ``began``: when the server read the call's first bytes (``time.monotonic()``), if
        the transport knows; a call begun before the drain is admitted while it drains.
        Every admitted call must be :meth:`release`-d when it ends, however it ends."""
        self._events += 1
        if self.drain_began is not None and began is not None and began < self.drain_began:
            self.in_flight_at_drain += 1  # in flight at the signal, though not yet counted
        elif self.draining:
            self.metrics.refused.labels(transport, Draining.code).inc()
            self.refused[transport] = self.refused.get(transport, 0) + 1
            raise Draining.at(
                "",
                "the server is shutting down: send the call to another replica",
                retry_after_s=RETRY_AFTER_S,
            )
        self.in_flight += 1
        self.metrics.calls_in_flight.labels(transport).inc()

    def release(self, transport: str) -> None:
        self._events += 1
        self.in_flight -= 1
        self.metrics.calls_in_flight.labels(transport).dec()

    async def settle(
        self, deadline: float, quiet_s: float, idle: Callable[[], bool] = lambda: True
    ) -> bool:
        """Wait until every admitted call has ended, no call has come for ``quiet_s`` and
        ``idle()`` holds (the transports have nothing half-arrived: HTTP connections that
        may still send a request) all the while; False if the monotonic ``deadline`` came
        first.

        Why the quiet: grpc.aio takes calls from gRPC's core one at a time, on this event
        loop, and a busy loop (HTTP bodies being parsed, say) leaves calls that have arrived
        waiting in the core, unseen by the servicer. Stopping the gRPC server kills those
        (its shutdown drops every call not yet handed to the application: the client gets
        CANCELLED, which no retry policy retries). Once nothing is in flight the loop is idle
        and takes a waiting call within a few of its turns, so a quiet moment means that the
        core holds none: each has been refused (UNAVAILABLE, retried elsewhere) or served.
        The quiet is counted in turns of this loop (``POLL_S`` each), not in seconds: a
        process that the machine left without a core for ``quiet_s`` has not looked at its
        sockets in that time, and the calls waiting there are not yet seen."""
        calm = 0  # turns of the loop in a row with nothing in flight, nothing new, idle
        while time.monotonic() < deadline:
            seen = self._events
            await asyncio.sleep(POLL_S)
            if self.in_flight == 0 and self._events == seen and idle():
                calm += 1
                if calm * POLL_S >= quiet_s:
                    return True
            else:
                calm = 0
        return False
