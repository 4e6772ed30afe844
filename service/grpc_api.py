"""The gRPC transport (``proto/pop/v1/prediction.proto``): a thin adapter over
:class:`service.core.PredictionCore`, like the HTTP one.

Messages are turned into the plain values of the HTTP bodies and read by the same parser
(``service.parse``: the schemas of ``service.schemas`` judge) and the same core, so both
transports accept, reject and answer alike; only the status codes differ
(:data:`STATUS_CODES`). Answers are packed from the core's arrays (``service.results``).
The standard health service reports NOT_SERVING until every model is ready, and server
reflection lists the services.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from typing import Any, TypeVar

import grpc
from google.protobuf import struct_pb2
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection
from pop.v1 import prediction_pb2 as pb
from pop.v1 import prediction_pb2_grpc as pb_grpc
from pydantic import ValidationError

from service.auth import GrpcTenantGate, Tenants, tenant_metadata
from service.core import PredictionCore
from service.errors import (
    FieldError,
    NotFound,
    Overloaded,
    RequestError,
    ServiceError,
    TooLarge,
    from_pydantic,
)
from service.limits import TenantLimits
from service.parse import ParsedRequest, parse_body, parse_plain
from service.results import AgentModes, CompareResult, PredictResult
from service.schemas import ABReport, MapIn, MapInfo, ModelsResponse, Skipped
from service.settings import ROUTES, Settings

log = logging.getLogger(__name__)

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["PredictionService"].full_name
DEFAULT_TENANT = "default"
ERROR_FIELD_KEY = "pop-error-field"  # trailing metadata: the first offending field
ERROR_CODE_KEY = "pop-error-code"  # trailing metadata: the service's error code
SHUTDOWN_MESSAGE = "server shutting down: reconnect (the session's tracks stay in the cache)"
HEALTH_POLL_S = 0.05

STATUS_CODES: dict[int | str, grpc.StatusCode] = {
    "overloaded": grpc.StatusCode.RESOURCE_EXHAUSTED,  # by error code: a full inference queue
    400: grpc.StatusCode.INVALID_ARGUMENT,
    404: grpc.StatusCode.NOT_FOUND,
    409: grpc.StatusCode.FAILED_PRECONDITION,
    413: grpc.StatusCode.RESOURCE_EXHAUSTED,
    422: grpc.StatusCode.INVALID_ARGUMENT,
    503: grpc.StatusCode.UNAVAILABLE,
}

R = TypeVar("R")


def status_code(e: ServiceError) -> grpc.StatusCode:
    """The gRPC code of a service error: by its error code where one is mapped, else by its
    HTTP status."""
    return STATUS_CODES.get(e.code) or STATUS_CODES.get(e.status, grpc.StatusCode.INTERNAL)


# -- messages → schemas --------------------------------------------------------------------


def predict_request(message: pb.PredictRequest, prefix: str = "") -> ParsedRequest:
    """A ``PredictRequest`` message, parsed and validated as an HTTP body is; field paths
    in errors start with ``prefix`` (``"request."`` inside a stream frame)."""
    if message.HasField("model") and message.model not in ROUTES:
        raise NotFound.at(f"{prefix}model", f"unknown model {message.model!r}: use one of {ROUTES}")
    errors: list[FieldError] = []
    body: dict[str, Any] = {"agents": [_agent(a) for a in message.agents]}
    for name in ("model", "session_id", "timestamp", "num_modes"):
        if message.HasField(name):
            body[name] = getattr(message, name)
    source = message.WhichOneof("map_source")
    if source == "map":
        body["map"] = _map(message.map, f"{prefix}map.", errors)
    elif source == "map_id":
        body["map_id"] = message.map_id
    if errors:
        raise RequestError(errors)
    # the points go to the columnar reader as tuples, never as one dict each
    parsed = parse_plain(body, [_rows(a.history) for a in message.agents])
    if parsed is not None:
        return parsed
    for agent, a in zip(body["agents"], message.agents, strict=True):
        agent["history"] = [_point(p) for p in a.history]  # for the schema to judge
    try:
        return parse_body(body)
    except RequestError as e:
        raise _prefixed(e, prefix) from e


def map_in(message: pb.Map) -> MapIn:
    errors: list[FieldError] = []
    body = _map(message, "map.", errors)
    if errors:
        raise RequestError(errors)
    try:
        return MapIn.model_validate(body)
    except ValidationError as e:
        raise _prefixed(from_pydantic(e.errors()), "map.") from e


def _agent(a: pb.Agent) -> dict[str, Any]:
    agent: dict[str, Any] = {"id": a.id, "type": a.type}
    if a.HasField("predict"):
        agent["predict"] = a.predict
    return agent


def _rows(history: Sequence[pb.Point]) -> list[tuple]:
    return [
        (
            p.t,
            p.x,
            p.y,
            p.heading if p.HasField("heading") else None,
            p.vx if p.HasField("vx") else None,
            p.vy if p.HasField("vy") else None,
        )
        for p in history
    ]


def _point(p: pb.Point) -> dict[str, float]:
    point = {"t": p.t, "x": p.x, "y": p.y}
    for name in ("heading", "vx", "vy"):
        if p.HasField(name):
            point[name] = getattr(p, name)
    return point


def _map(m: pb.Map, prefix: str, errors: list[FieldError]) -> dict[str, Any]:
    lanes = []
    for i, lane in enumerate(m.lanes):
        where = f"{prefix}lanes[{i}]"
        body: dict[str, Any] = {
            "id": lane.id,
            "centerline": _pairs(lane.centerline, f"{where}.centerline", errors),
            "is_intersection": lane.is_intersection,
            "successors": list(lane.successors),
            "predecessors": list(lane.predecessors),
        }
        for name in ("left_boundary", "right_boundary"):
            values = getattr(lane, name)
            if values:  # empty = unknown, as an absent boundary in JSON
                body[name] = _pairs(values, f"{where}.{name}", errors)
        if lane.HasField("type"):
            body["type"] = lane.type
        lanes.append(body)
    return {"lanes": lanes}


def _pairs(values: Sequence[float], where: str, errors: list[FieldError]) -> list[list[float]]:
    if len(values) % 2:
        errors.append(FieldError(where, f"{len(values)} values: coordinates are x, y pairs"))
        return []
    return [[values[i], values[i + 1]] for i in range(0, len(values), 2)]


def _prefixed(error: ServiceError, prefix: str) -> ServiceError:
    if not prefix:
        return error
    return type(error)([FieldError(f"{prefix}{f.field}", f.message) for f in error.errors])


# -- schemas → messages --------------------------------------------------------------------


def _present(**fields: Any) -> dict[str, Any]:
    """Keyword arguments without the None ones (proto3 optional fields stay unset)."""
    return {k: v for k, v in fields.items() if v is not None}


def _predictions(modes: AgentModes) -> list[pb.AgentPrediction]:
    # packed x0, y0, x1, y1, … per mode, straight from the array (no per-point objects)
    trajectories = modes.trajectories.reshape(*modes.trajectories.shape[:2], -1).tolist()
    probabilities = modes.probabilities.tolist()
    return [
        pb.AgentPrediction(
            agent_id=agent_id,
            history_steps=steps,
            modes=[
                pb.Mode(probability=p, trajectory=t)
                for p, t in zip(probabilities[k], trajectories[k], strict=True)
            ],
            **_present(assumed_type=assumed),
        )
        for k, (agent_id, steps, assumed) in enumerate(
            zip(modes.agent_ids, modes.history_steps, modes.assumed_types, strict=True)
        )
    ]


def _skipped(skipped: list[Skipped]) -> list[pb.Skipped]:
    return [pb.Skipped(agent_id=s.agent_id, reason=s.reason) for s in skipped]


def predict_response(r: PredictResult) -> pb.PredictResponse:
    return pb.PredictResponse(
        model=r.model,
        model_version=r.model_version,
        time_step=r.time_step,
        predictions=_predictions(r.predictions),
        skipped=_skipped(r.skipped),
        cache=r.cache,
        **_present(session_id=r.session_id, timestamp=r.timestamp),
    )


def compare_response(r: CompareResult) -> pb.CompareResponse:
    return pb.CompareResponse(
        time_step=r.time_step,
        results={
            name: pb.ModelPredictions(
                model=m.model,
                model_version=m.model_version,
                predictions=_predictions(m.predictions),
            )
            for name, m in r.results.items()
        },
        distances=[
            pb.AgentDistance(
                agent_id=d.agent_id,
                mean_distance_m=d.mean_distance_m,
                final_distance_m=d.final_distance_m,
            )
            for d in r.distances
        ],
        skipped=_skipped(r.skipped),
        cache=r.cache,
        **_present(session_id=r.session_id, timestamp=r.timestamp),
    )


def models_response(r: ModelsResponse) -> pb.ListModelsResponse:
    models = []
    for m in r.models:
        metrics = struct_pb2.Struct()
        metrics.update(m.manifest_metrics)
        models.append(
            pb.ModelInfo(
                name=m.name,
                ready=m.ready,
                path=m.path,
                manifest_metrics=metrics,
                **_present(
                    version=m.version,
                    error=m.error,
                    modes=m.modes,
                    warmup_ms=m.warmup_ms,
                    stage=m.stage,
                ),
            )
        )
    return pb.ListModelsResponse(
        default_model=r.default_model, ab_weights=dict(r.ab_weights), models=models
    )


def map_info(info: MapInfo) -> pb.MapInfo:
    bounds = None
    if info.bounds is not None:
        min_x, min_y, max_x, max_y = info.bounds
        bounds = pb.MapBounds(min_x=min_x, min_y=min_y, max_x=max_x, max_y=max_y)
    return pb.MapInfo(map_id=info.map_id, lanes=info.lanes, points=info.points, bounds=bounds)


def ab_report(r: ABReport) -> pb.ABReport:
    return pb.ABReport(
        weights=dict(r.weights),
        arms=[
            pb.ArmReport(
                model=a.model,
                weight=a.weight,
                requests=a.requests,
                scored_predictions=a.scored_predictions,
                pending_predictions=a.pending_predictions,
                unscorable_predictions=a.unscorable_predictions,
                latency_ms=pb.LatencyMs(
                    **_present(p50=a.latency_ms.p50, p90=a.latency_ms.p90, p99=a.latency_ms.p99)
                ),
                **_present(
                    model_version=a.model_version,
                    mean_min_ade=a.mean_min_ade,
                    mean_min_fde=a.mean_min_fde,
                    mean_top_ade=a.mean_top_ade,
                    mean_top_fde=a.mean_top_fde,
                ),
            )
            for a in r.arms
        ],
        scope=r.scope,
    )


def frame_error(e: ServiceError) -> pb.FrameError:
    return pb.FrameError(
        code=status_code(e).name,
        message=str(e),
        field=e.errors[0].field if e.errors else "",
        details=[pb.FieldError(field=f.field, message=f.message) for f in e.errors],
    )


# -- the servicer --------------------------------------------------------------------------


class _Outcome:
    """The status a call ended with, for the metrics."""

    def __init__(self) -> None:
        self.code = grpc.StatusCode.OK


@contextlib.asynccontextmanager
async def _call_status(
    servicer: PredictionServicer, method: str, context: grpc.aio.ServicerContext
) -> AsyncIterator[_Outcome]:
    """Around every call: the service's errors become status codes, anything else INTERNAL;
    the call is counted and timed under the code it ended with."""
    started = time.perf_counter()
    outcome = _Outcome()
    try:
        yield outcome
    except ServiceError as e:
        outcome.code = status_code(e)
        await _abort(context, outcome.code, e)
    except asyncio.CancelledError:
        outcome.code = _cancelled_code(context)
        raise
    except grpc.aio.AbortError:
        outcome.code = context.code() or outcome.code
        raise
    except Exception:
        log.exception("internal error in %s", method)
        outcome.code = grpc.StatusCode.INTERNAL
        await context.abort(outcome.code, "internal error")
    finally:
        servicer._observe(method, outcome.code, time.perf_counter() - started)


def _rpc(
    method: Callable[[PredictionServicer, Any, grpc.aio.ServicerContext], Awaitable[R]],
) -> Callable[[PredictionServicer, Any, grpc.aio.ServicerContext], Awaitable[R]]:
    """A unary method with the service's errors mapped to status codes, and metrics."""

    @functools.wraps(method)
    async def handler(self: PredictionServicer, request: Any, context: grpc.aio.ServicerContext):
        async with _call_status(self, method.__name__, context):
            return await method(self, request, context)

    return handler


async def _abort(context: grpc.aio.ServicerContext, code: grpc.StatusCode, e: ServiceError):
    field = e.errors[0].field if e.errors else ""
    # metadata values must be ASCII; field paths are built from schema names and indices
    context.set_trailing_metadata(
        ((ERROR_FIELD_KEY, field.encode("ascii", "replace").decode()), (ERROR_CODE_KEY, e.code))
    )
    await context.abort(code, str(e))


def _cancelled_code(context: grpc.aio.ServicerContext) -> grpc.StatusCode:
    remaining = context.time_remaining()
    if remaining is not None and remaining <= 0:
        return grpc.StatusCode.DEADLINE_EXCEEDED
    return grpc.StatusCode.CANCELLED


class PredictionServicer(pb_grpc.PredictionServiceServicer):
    def __init__(self, core: PredictionCore, tenants: Tenants | None = None) -> None:
        self.core = core
        self.settings: Settings = core.settings
        self.open_streams = 0
        self._draining = asyncio.Event()
        self.tenants = tenants or Tenants(core.settings)

    def drain(self) -> None:
        """Shutdown: every open stream ends after the frame it is answering (UNAVAILABLE, so
        that the client reconnects, to another replica if there is one)."""
        self._draining.set()

    # -- unary -----------------------------------------------------------------------------

    @_rpc
    async def Predict(self, request: pb.PredictRequest, context: grpc.aio.ServicerContext):
        self._check_size(request)
        response = await self.core.predict(predict_request(request), self._tenant(context))
        return predict_response(response)

    @_rpc
    async def Compare(self, request: pb.PredictRequest, context: grpc.aio.ServicerContext):
        self._check_size(request)
        response = await self.core.compare(predict_request(request), self._tenant(context))
        return compare_response(response)

    @_rpc
    async def ListModels(self, request: pb.ListModelsRequest, context: grpc.aio.ServicerContext):
        return models_response(self.core.models())

    @_rpc
    async def PutMap(self, request: pb.PutMapRequest, context: grpc.aio.ServicerContext):
        _check_map_id(request.map_id)
        tenant = self._tenant(context)
        # a city network is large: convert, validate and index it off the event loop
        info, created = await asyncio.to_thread(
            lambda: self.core.put_map(request.map_id, map_in(request.map), tenant)
        )
        return pb.PutMapResponse(info=map_info(info), created=created)

    @_rpc
    async def GetMap(self, request: pb.GetMapRequest, context: grpc.aio.ServicerContext):
        _check_map_id(request.map_id)
        return map_info(self.core.get_map(request.map_id, self._tenant(context)))

    @_rpc
    async def DeleteMap(self, request: pb.DeleteMapRequest, context: grpc.aio.ServicerContext):
        _check_map_id(request.map_id)
        self.core.delete_map(request.map_id, self._tenant(context))
        return pb.DeleteMapResponse()

    @_rpc
    async def GetABReport(self, request: pb.GetABReportRequest, context: grpc.aio.ServicerContext):
        return ab_report(await self.core.ab_report(self._tenant(context)))

    # -- streaming -------------------------------------------------------------------------

    async def StreamPredict(
        self, frames: AsyncIterator[pb.StreamFrame], context: grpc.aio.ServicerContext
    ) -> AsyncIterator[pb.StreamResult]:
        metrics = self.core.metrics
        self.open_streams += 1
        metrics.grpc_streams_open.inc()
        stream = _StreamState()
        try:
            async with _call_status(self, "StreamPredict", context) as outcome:
                tenant = self._tenant(context)
                async for result in self._answer(frames, tenant, stream):
                    yield result
                if self._draining.is_set():
                    outcome.code = grpc.StatusCode.UNAVAILABLE
                    await context.abort(outcome.code, SHUTDOWN_MESSAGE)
        finally:
            self.open_streams -= 1
            metrics.grpc_streams_open.dec()

    async def _answer(
        self, frames: AsyncIterator[pb.StreamFrame], tenant: str, stream: _StreamState
    ) -> AsyncIterator[pb.StreamResult]:
        """Frames in, results out, one at a time and in order, until the client closes its
        side or the server drains."""
        incoming = aiter(frames)
        drained = asyncio.ensure_future(self._draining.wait())
        try:
            while True:
                next_frame = asyncio.ensure_future(anext(incoming))
                await asyncio.wait({next_frame, drained}, return_when=asyncio.FIRST_COMPLETED)
                if not next_frame.done():
                    next_frame.cancel()
                    return
                try:
                    frame = next_frame.result()
                except StopAsyncIteration:
                    return
                received = time.perf_counter()
                result = pb.StreamResult(sequence=frame.sequence)
                try:
                    response = await self._frame(frame, tenant, stream)
                    result.response.CopyFrom(predict_response(response))
                    outcome = "ok"
                except (RequestError, NotFound, TooLarge, Overloaded) as e:
                    # this frame is refused and the stream goes on (a full queue too: its
                    # points are merged into the cache, and the next frame may find room)
                    result.error.CopyFrom(frame_error(e))
                    outcome = "error"
                self.core.metrics.grpc_frames.labels(outcome).inc()
                result.server_ms = (time.perf_counter() - received) * 1000
                yield result
        finally:
            drained.cancel()

    async def _frame(
        self, frame: pb.StreamFrame, tenant: str, stream: _StreamState
    ) -> PredictResult:
        self._check_size(frame.request, "request")
        request = predict_request(frame.request, prefix="request.")
        if request.session_id is None:
            raise RequestError.at("request.session_id", "every frame of a stream names its session")
        if request.timestamp is None:
            raise RequestError.at("request.timestamp", "every frame of a stream has a timestamp")
        if stream.session_id is not None and request.session_id != stream.session_id:
            raise RequestError.at(
                "request.session_id",
                f"{request.session_id!r}: this stream is session {stream.session_id!r}",
            )
        if stream.timestamp is not None and request.timestamp <= stream.timestamp:
            raise RequestError.at(
                "request.timestamp",
                f"{request.timestamp} is not after the previous frame's {stream.timestamp}",
            )
        try:
            response = await self.core.predict(request, tenant)
        except (RequestError, NotFound) as e:  # paths inside the frame, as above
            raise _prefixed(e, "request.") from e
        stream.session_id, stream.timestamp = request.session_id, request.timestamp
        return response

    # -- helpers ---------------------------------------------------------------------------

    def _tenant(self, context: grpc.aio.ServicerContext) -> str:
        # the key (checked by GrpcTenantGate already), else POP_TENANT_HEADER (service/auth.py)
        return self.tenants.resolve(
            tenant_metadata(context.invocation_metadata() or ()), "metadata"
        )

    def _check_size(self, message: pb.PredictRequest, where: str = "") -> None:
        limit = self.settings.max_body_bytes
        size = message.ByteSize()
        if size > limit:
            raise TooLarge.at(where, f"{size} bytes, more than POP_MAX_BODY_BYTES={limit}")

    def _observe(self, method: str, code: grpc.StatusCode, seconds: float) -> None:
        metrics = self.core.metrics
        metrics.grpc_requests.labels(method, code.name).inc()
        metrics.grpc_latency.labels(method, code.name).observe(seconds)


class _StreamState:
    """What a stream remembers between frames: its session and the last answered time."""

    def __init__(self) -> None:
        self.session_id: str | None = None
        self.timestamp: float | None = None


def _check_map_id(map_id: str) -> None:
    if not 1 <= len(map_id) <= 128:
        raise RequestError.at("map_id", "1 to 128 characters")


# -- the server ----------------------------------------------------------------------------


class GrpcServer:
    """The gRPC server of one process: the prediction service, health and reflection."""

    def __init__(
        self,
        core: PredictionCore,
        host: str,
        port: int,
        tenants: Tenants | None = None,
        limits: TenantLimits | None = None,
    ) -> None:
        settings = core.settings
        self.core = core
        tenants = tenants or Tenants(settings)
        self.servicer = PredictionServicer(core, tenants)
        self.health = health.aio.HealthServicer()
        self.server = grpc.aio.server(
            # API keys and per-tenant limits, shared with HTTP when given (service/auth.py)
            interceptors=[GrpcTenantGate(tenants, limits or TenantLimits(settings), core.metrics)],
            # past this many open calls (streams included) new ones get RESOURCE_EXHAUSTED
            maximum_concurrent_rpcs=settings.grpc_max_concurrent_rpcs,
            options=[
                # a registered city map is the largest message; Predict checks its own limit
                ("grpc.max_receive_message_length", settings.max_map_bytes),
                ("grpc.max_send_message_length", settings.max_map_bytes),
                ("grpc.so_reuseport", 0),
            ],
        )
        pb_grpc.add_PredictionServiceServicer_to_server(self.servicer, self.server)
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        reflection.enable_server_reflection(
            (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), self.server
        )
        self.address = f"{host}:{port}"
        self.port = self.server.add_insecure_port(self.address)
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
        registry = self.core.registry
        while not registry.loaded:
            await asyncio.sleep(HEALTH_POLL_S)
        if registry.ready:
            for name in ("", SERVICE_NAME):
                await self.health.set(name, health_pb2.HealthCheckResponse.SERVING)

    async def stop(self, grace_s: float) -> None:
        """Drain: health says NOT_SERVING, streams end after their current frame, unary
        calls in flight get ``grace_s`` to finish."""
        if self._watch is not None:
            self._watch.cancel()
        await self.health.enter_graceful_shutdown()
        self.servicer.drain()
        await self.server.stop(grace_s)
