"""One process, two transports: uvicorn serves HTTP and hosts the gRPC server on its event
loop, both over one :class:`~pop.service.assembly.Service` (one model registry, one inference
worker, one track store, one set of keys and limits).

Order matters at both ends. Start: the service's parts (the models begin loading; gRPC
health says NOT_SERVING and ``/readyz`` 503 until they are ready), then HTTP, then gRPC.
On SIGTERM both transports drain together, within one grace period (``GRACE_S``):

1. the admission drains (:mod:`pop.service.ops.admission`): ``/readyz`` says ``draining``
   and gRPC health NOT_SERVING; a call not begun yet is refused on either transport (HTTP
   503 with ``Retry-After`` and ``Connection: close``, gRPC UNAVAILABLE with a retry
   pushback: the SDK sends it again, to another replica); open streams end after their
   current frame;
2. every call begun before, on either transport, finishes (its work in the shared
   inference batcher included; an HTTP request counts as begun once its first bytes were
   read), and the transports go quiet: no call for ``QUIET_S``, and no HTTP connection
   that received bytes in the last ``connections.IDLE_S`` (it may be sending a request);
3. only then is the gRPC server closed (GOAWAY), then HTTP, then the parts, which the
   draining calls were still using.

Why 2 before 3: closing the gRPC server first (as this module once did, while HTTP work
filled the event loop) killed the calls that grpc.aio had not yet taken from gRPC's core;
their clients got CANCELLED, which no retry policy retries (issue 20, finding 1; see
:meth:`pop.service.ops.admission.Admission.settle`). Why the idle connections: closing HTTP
as soon as no call ran cut off the requests that a busy client was still sending on
connections it had opened, or was about to send on kept-alive ones, and reset refused
uploads whose bodies were still arriving (ReadError; issue 31, finding 3,
:mod:`pop.service.http.connections`).
"""

from __future__ import annotations

import logging
import math
import socket
import time
from typing import Any

import uvicorn
from uvicorn.config import LOGGING_CONFIG

from pop.service.assembly import Service
from pop.service.http import connections
from pop.service.http.app import create_app, create_probe_app
from pop.service.http.connections import HttpConnection
from pop.service.ops.tls import TlsFiles
from pop.service.rpc.server import GrpcServer

log = logging.getLogger(__name__)

GRACE_S = 10.0  # in-flight calls get this long to finish at shutdown, both transports together
# how long no call may have come before the servers close: a call waiting unseen in gRPC's
# core is taken (and refused) well within this once nothing runs (Admission.settle)
QUIET_S = 0.1


class Server(uvicorn.Server):
    def __init__(
        self,
        service: Service,
        host: str,
        port: int,
        grpc_port: int,
        log_level: str = "info",
        log_config: dict[str, Any] | None = None,
        probe_port: int | None = None,
    ) -> None:
        self.service = service
        self.app = create_app(service)
        tls = TlsFiles.of(service.settings)
        super().__init__(
            uvicorn.Config(
                self.app,
                host=host,
                port=port,
                log_level=log_level,
                # None: uvicorn's own format; a dict: pop.service.ops.logs' (JSON lines)
                log_config=log_config if log_config is not None else LOGGING_CONFIG,
                timeout_graceful_shutdown=int(GRACE_S),  # shutdown() sets what is left
                # the C parser, not h11 (docs/performance.md), noting what the drain needs
                # (pop/service/http/connections.py); the standard event loop, which
                # grpc.aio is tested on, whether or not uvloop happens to be installed
                http=HttpConnection,
                loop="asyncio",
                **(tls.uvicorn_options() if tls is not None else {}),
            )
        )
        self.grpc_port = grpc_port
        self.grpc: GrpcServer | None = None
        # the probes alone, plain HTTP whatever the TLS settings (POP_PROBE_PORT)
        self.probes = (
            ProbeServer(create_probe_app(service), host, probe_port)
            if probe_port is not None
            else None
        )
        self.failure: str | None = None  # why the server could not start

    async def startup(self, sockets: list[socket.socket] | None = None) -> None:
        await self.service.start()
        try:
            await super().startup(sockets)
        except BaseException:  # uvicorn exits when it cannot bind its port
            await self.service.stop()
            raise
        if self.should_exit:  # HTTP could not start (uvicorn has logged why)
            self.failure = "HTTP server did not start"
            await self.service.stop()
            return
        if self.probes is not None and not await self.probes.start():
            self.failure = f"probe server did not start on {self.config.host}:{self.probes.port}"
            log.error(self.failure)
            self.probes = None
            self.should_exit = True  # uvicorn then shuts HTTP down again
            return
        try:
            self.grpc = GrpcServer(self.service, self.config.host, self.grpc_port)
            await self.grpc.start()
        except (OSError, RuntimeError) as e:
            self.failure = f"gRPC server did not start on {self.config.host}:{self.grpc_port}: {e}"
            log.error(self.failure)
            self.grpc = None
            self.should_exit = True  # uvicorn then shuts HTTP down again
            return
        log.info("gRPC server on %s:%d", self.config.host, self.grpc.port)

    async def shutdown(self, sockets: list[socket.socket] | None = None) -> None:
        started = time.monotonic()
        deadline = started + GRACE_S
        admission = self.service.admission
        admission.drain()
        if self.grpc is not None:
            await self.grpc.drain()
        settled = await admission.settle(
            deadline, QUIET_S, lambda: connections.idle(self.server_state.connections)
        )
        refused = admission.refused
        log.log(
            logging.INFO if settled else logging.WARNING,
            "drain: %d of the %d calls in flight at the signal finished in %.2f s%s; "
            "refused while draining: %d HTTP, %d gRPC",
            admission.in_flight_at_drain - admission.in_flight,
            admission.in_flight_at_drain,
            time.monotonic() - started,
            "" if settled else f" (grace over: {admission.in_flight} still running are cancelled)",
            refused.get("http", 0),
            refused.get("grpc", 0),
        )
        if self.grpc is not None:
            await self.grpc.stop(max(0.0, deadline - time.monotonic()))
        # uvicorn's own wait for connections, within what is left of the same grace
        self.config.timeout_graceful_shutdown = max(0, math.ceil(deadline - time.monotonic()))
        await super().shutdown(sockets)
        if self.probes is not None:  # last: /readyz says "draining" all through the drain
            await self.probes.stop()
        await self.service.stop()


class ProbeServer:
    """The probe port: a uvicorn server of its own on the same event loop, plain HTTP."""

    def __init__(self, app: Any, host: str, port: int) -> None:
        self.port = port
        config = uvicorn.Config(
            app, host=host, port=port, http="httptools", loop="asyncio", lifespan="off",
            log_config=None, access_log=False, timeout_graceful_shutdown=1,
        )  # fmt: skip
        config.load()
        self.server = uvicorn.Server(config)
        self.server.lifespan = config.lifespan_class(config)

    async def start(self) -> bool:
        """Listening; False when the port cannot be bound (uvicorn has logged why)."""
        try:
            await self.server.startup()
        except SystemExit:  # uvicorn's answer to a port it cannot bind
            return False
        return True

    async def stop(self) -> None:
        await self.server.shutdown()
