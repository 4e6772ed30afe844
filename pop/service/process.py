"""One process, two transports: uvicorn serves HTTP and hosts the gRPC server on its event
loop, both over one :class:`~pop.service.assembly.Service` (one model registry, one inference
worker, one track store, one set of keys and limits).

Order matters at both ends. Start: the service's parts (the models begin loading; gRPC
health says NOT_SERVING and ``/readyz`` 503 until they are ready), then HTTP, then gRPC.
On SIGTERM gRPC drains first — health NOT_SERVING, open streams end after their current
frame, unary calls finish — then HTTP, and only then are the parts stopped, because the
calls still draining use the track store and the inference worker.
"""

from __future__ import annotations

import logging
import socket
from typing import Any

import uvicorn
from uvicorn.config import LOGGING_CONFIG

from pop.service.assembly import Service
from pop.service.http.app import create_app
from pop.service.ops.tls import TlsFiles
from pop.service.rpc.server import GrpcServer

log = logging.getLogger(__name__)

GRACE_S = 10.0  # in-flight calls get this long to finish at shutdown


class Server(uvicorn.Server):
    def __init__(
        self,
        service: Service,
        host: str,
        port: int,
        grpc_port: int,
        log_level: str = "info",
        log_config: dict[str, Any] | None = None,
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
                timeout_graceful_shutdown=int(GRACE_S),
                # the C parser, not h11 (docs/performance.md); the standard event loop, which
                # grpc.aio is tested on, whether or not uvloop happens to be installed
                http="httptools",
                loop="asyncio",
                **(tls.uvicorn_options() if tls is not None else {}),
            )
        )
        self.grpc_port = grpc_port
        self.grpc: GrpcServer | None = None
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
        if self.grpc is not None:
            await self.grpc.stop(GRACE_S)
        await super().shutdown(sockets)
        await self.service.stop()
