"""One process, two transports: uvicorn serves HTTP and hosts the gRPC server on its event
loop, both over the app's one :class:`~service.core.PredictionCore` (one model registry, one
inference worker, one track store).

Order matters at both ends. gRPC starts after HTTP's startup (the lifespan begins loading the
models; gRPC health says NOT_SERVING until they are ready). On SIGTERM gRPC drains first —
health NOT_SERVING, open streams end after their current frame, unary calls finish — and only
then does HTTP shut down, because its lifespan closes the track store and the inference
worker that those calls still use.
"""

from __future__ import annotations

import logging
import socket

import uvicorn
from fastapi import FastAPI

from service.grpc_api import GrpcServer

log = logging.getLogger(__name__)

GRACE_S = 10.0  # in-flight calls get this long to finish at shutdown


class Server(uvicorn.Server):
    def __init__(
        self,
        app: FastAPI,
        host: str,
        port: int,
        grpc_port: int,
        log_level: str = "info",
    ) -> None:
        super().__init__(
            uvicorn.Config(
                app,
                host=host,
                port=port,
                log_level=log_level,
                timeout_graceful_shutdown=int(GRACE_S),
                # the C parser, not h11 (docs/performance.md); the standard event loop, which
                # grpc.aio is tested on, whether or not uvloop happens to be installed
                http="httptools",
                loop="asyncio",
            )
        )
        self.core = app.state.core
        self.app_state = app.state
        self.grpc_port = grpc_port
        self.grpc: GrpcServer | None = None
        self.failure: str | None = None  # why the server could not start

    async def startup(self, sockets: list[socket.socket] | None = None) -> None:
        await super().startup(sockets)
        if self.should_exit:  # HTTP could not start (uvicorn has logged why)
            self.failure = "HTTP server did not start"
            return
        try:
            state = self.app_state  # one set of keys and limits for both transports
            self.grpc = GrpcServer(
                self.core, self.config.host, self.grpc_port, state.tenants, state.limits
            )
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
