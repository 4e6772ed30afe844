"""Per-tenant limits, shared by both transports of a process (per replica, not fleet wide).

- ``POP_TENANT_RPS`` (with ``POP_TENANT_BURST``): a token bucket per tenant; every HTTP
  request (open endpoints excepted) and every gRPC call takes one token. Past it: HTTP 429
  with ``Retry-After``, gRPC RESOURCE_EXHAUSTED. A stream takes one when it opens (refused
  likewise) and one per later frame, which waits for its token instead: a stream past the
  rate slows down to it, its frames still answered in order.
- ``POP_TENANT_MAX_STREAMS``: open gRPC streams per tenant; one more is refused the same way.

Unset, a limit is off. Refused calls run nothing and store nothing.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections.abc import Callable, Sequence

from pop.service.errors import FieldError, ServiceError
from pop.service.ops.settings import Settings

MAX_IDLE_BUCKETS = 10_000  # past this many tenants, full (idle) buckets are forgotten


class RateLimited(ServiceError):
    """A tenant past its request rate or its open streams: HTTP 429, gRPC
    RESOURCE_EXHAUSTED."""

    status = 429
    code = "rate_limited"

    def __init__(self, errors: Sequence[FieldError], retry_after_s: int = 1) -> None:
        super().__init__(errors)
        self.retry_after_s = retry_after_s

    @property
    def headers(self) -> dict[str, str]:
        return {"Retry-After": str(self.retry_after_s)}


class TokenBuckets:
    """One bucket per key, ``burst`` tokens, refilled at ``rate`` per second."""

    def __init__(
        self, rate: float, burst: int, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.rate = rate
        self.burst = burst
        self._clock = clock
        self._buckets: dict[str, tuple[float, float]] = {}  # key -> (tokens, at)
        self._lock = threading.Lock()

    def take(self, key: str) -> float:
        """0 if a token was taken, else the seconds until one is there."""
        now = self._clock()
        with self._lock:
            tokens, at = self._buckets.get(key, (float(self.burst), now))
            tokens = min(float(self.burst), tokens + (now - at) * self.rate)
            if tokens >= 1.0:
                self._buckets[key] = (tokens - 1.0, now)
                wait = 0.0
            else:
                self._buckets[key] = (tokens, now)
                wait = (1.0 - tokens) / self.rate
            if len(self._buckets) > MAX_IDLE_BUCKETS:
                self._forget_full(now)
        return wait

    def _forget_full(self, now: float) -> None:
        for key, (tokens, at) in list(self._buckets.items()):
            if tokens + (now - at) * self.rate >= self.burst:
                del self._buckets[key]


class TenantLimits:
    def __init__(self, settings: Settings, clock: Callable[[], float] = time.monotonic) -> None:
        rps = settings.tenant_rps
        self.rps = rps
        self.burst = settings.tenant_burst or (max(1, math.ceil(rps)) if rps else 0)
        self.buckets = None if rps is None else TokenBuckets(rps, self.burst, clock)
        self.max_streams = settings.tenant_max_streams
        self._streams: dict[str, int] = {}
        self._lock = threading.Lock()

    def take_request(self, tenant: str) -> None:
        if self.buckets is None:
            return
        wait = self.buckets.take(tenant)
        if wait > 0:
            raise RateLimited(
                [
                    FieldError(
                        "",
                        f"tenant {tenant!r} is over its request rate (POP_TENANT_RPS={self.rps:g},"
                        f" burst {self.burst}): retry in {wait:.2f} s",
                    )
                ],
                retry_after_s=max(1, math.ceil(wait)),
            )

    async def frame_token(self, tenant: str) -> None:
        """A token for a stream frame: waits for one rather than refusing the frame."""
        if self.buckets is None:
            return
        while (wait := self.buckets.take(tenant)) > 0:
            await asyncio.sleep(wait)

    def open_stream(self, tenant: str) -> None:
        with self._lock:
            held = self._streams.get(tenant, 0)
            if self.max_streams is not None and held >= self.max_streams:
                raise RateLimited(
                    [
                        FieldError(
                            "",
                            f"tenant {tenant!r} has {held} streams open "
                            f"(POP_TENANT_MAX_STREAMS={self.max_streams})",
                        )
                    ]
                )
            self._streams[tenant] = held + 1

    def close_stream(self, tenant: str) -> None:
        with self._lock:
            held = self._streams.get(tenant, 0) - 1
            if held > 0:
                self._streams[tenant] = held
            else:
                self._streams.pop(tenant, None)

    def open_streams(self, tenant: str) -> int:
        with self._lock:
            return self._streams.get(tenant, 0)
