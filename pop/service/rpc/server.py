"""The gRPC server of one process: the prediction service behind the tenant gate, the
standard health service (NOT_SERVING until every model is ready) and server reflection."""

from __future__ import annotations

import asyncio

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from pop.service.assembly import Service
from pop.service.ops.settings import Settings
from pop.service.ops.tls import TlsFiles
from pop.service.rpc.gate import GrpcTenantGate
from pop.service.rpc.servicer import SERVICE_NAME, PredictionServicer
from pop.v1 import prediction_pb2_grpc as pb_grpc

HEALTH_POLL_S = 0.05
# clients may ping an idle connection this often (the SDK pings every 30 s: pop.client.grpc);
# a client pinging faster gets GOAWAY "too_many_pings" after two strikes
MIN_CLIENT_PING_INTERVAL_MS = 10_000


def _ms(seconds: float) -> int:
    return max(1, round(seconds * 1000))


def server_options(settings: Settings) -> list[tuple[str, int]]:
    """The channel arguments of the gRPC server: message sizes, keepalive and connection age
    (POP_GRPC_KEEPALIVE_*, POP_GRPC_MAX_CONNECTION_AGE_*)."""
    max_message = max(settings.max_map_bytes, settings.max_body_bytes)
    return [
        # the largest message either limit allows (a registered city map, usually);
        # Predict, Compare and stream frames check POP_MAX_BODY_BYTES themselves
        ("grpc.max_receive_message_length", max_message),
        ("grpc.max_send_message_length", max_message),
        ("grpc.so_reuseport", 0),
        # ping every client whose connection was silent this long; drop it without an answer
        ("grpc.keepalive_time_ms", _ms(settings.grpc_keepalive_time_s)),
        ("grpc.keepalive_timeout_ms", _ms(settings.grpc_keepalive_timeout_s)),
        # the clients' keepalive pings are welcome, idle connections included
        ("grpc.keepalive_permit_without_calls", 1),
        ("grpc.http2.min_ping_interval_without_data_ms", MIN_CLIENT_PING_INTERVAL_MS),
        # GOAWAY after this age (gRPC adds +-10 % jitter): clients reconnect, through the
        # Service's balancing, so that new replicas get connections; open calls get the grace
        ("grpc.max_connection_age_ms", _ms(settings.grpc_max_connection_age_s)),
        ("grpc.max_connection_age_grace_ms", _ms(settings.grpc_max_connection_age_grace_s)),
    ]


class GrpcServer:
    def __init__(self, service: Service, host: str, port: int) -> None:
        settings = service.settings
        self.registry = service.registry
        self.admission = service.admission
        self.servicer = PredictionServicer(
            service.core,
            service.tenants,
            service.metrics,
            settings,
            service.admission,
            service.tracing,
        )
        self.health = health.aio.HealthServicer()
        self.options = server_options(settings)
        self.server = grpc.aio.server(
            # API keys and per-tenant limits: the same ones as HTTP's (pop/service/assembly.py)
            interceptors=[
                GrpcTenantGate(service.tenants, service.limits, service.admission, service.metrics)
            ],
            # past this many open calls (streams included) new ones get RESOURCE_EXHAUSTED
            maximum_concurrent_rpcs=settings.grpc_max_concurrent_rpcs,
            options=self.options,
        )
        pb_grpc.add_PredictionServiceServicer_to_server(self.servicer, self.server)
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        reflection.enable_server_reflection(
            (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), self.server
        )
        self.address = f"{host}:{port}"
        tls = TlsFiles.of(settings)
        self.port = (
            self.server.add_secure_port(self.address, tls.grpc_credentials())
            if tls is not None
            else self.server.add_insecure_port(self.address)
        )
        if self.port == 0:
            raise OSError(f"gRPC: cannot bind {self.address}")
        self._watch: asyncio.Task | None = None
        self.loop: asyncio.AbstractEventLoop | None = None

    async def start(self) -> None:
        self.loop = asyncio.get_running_loop()  # for callers on other threads (tests)
        for name in ("", SERVICE_NAME):
            await self.health.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
        await self.server.start()
        self._watch = asyncio.create_task(self._serve_when_ready())

    async def _serve_when_ready(self) -> None:
        while not self.registry.loaded:
            await asyncio.sleep(HEALTH_POLL_S)
        if self.registry.ready:
            for name in ("", SERVICE_NAME):
                await self.health.set(name, health_pb2.HealthCheckResponse.SERVING)

    async def drain(self) -> None:
        """Shutdown begins: health says NOT_SERVING, and stays so (new calls are refused and
        open streams end after their current frame: the admission's drain, which both
        transports share)."""
        if self._watch is not None:
            self._watch.cancel()
        await self.health.enter_graceful_shutdown()

    async def stop(self, grace_s: float) -> None:
        """Close the server: GOAWAY to every client, so that its channel reconnects
        elsewhere. Only after :meth:`drain` and the admission's settle: gRPC's core kills
        every call it holds that the servicer has not been handed yet (the client sees
        CANCELLED), and cancels calls still running after ``grace_s``."""
        await self.server.stop(grace_s)
