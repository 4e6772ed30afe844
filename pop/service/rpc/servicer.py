"""The gRPC servicer of ``PredictionService``: a thin adapter over the request core, like the
HTTP routes. Messages are converted by :mod:`pop.service.rpc.convert`, errors end calls through
:mod:`pop.service.rpc.status` (the one table), and every call is counted and timed under the
code it ended with; with traces on, Predict, Compare and each StreamPredict frame are a span
(:mod:`pop.service.ops.tracing`). Keys, tenants and limits were applied before by
:class:`pop.service.rpc.gate.GrpcTenantGate`.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, TypeVar

import grpc

from pop.model.predictor import release_free_memory
from pop.service.errors import NotFound, Overloaded, RequestError, ServiceError, TooLarge
from pop.service.ops import request_ids
from pop.service.ops.admission import Admission
from pop.service.ops.auth import Tenants
from pop.service.ops.metrics import Metrics, StageTimes
from pop.service.ops.request_ids import request_id
from pop.service.ops.settings import Settings
from pop.service.ops.tracing import AGENTS, MODEL, REQUEST_ID, TRANSPORT, CallTrace, Tracing
from pop.service.request.core import PredictionCore
from pop.service.request.results import PredictResult
from pop.service.rpc.convert import (
    ab_report,
    compare_response,
    frame_error,
    map_info,
    map_lanes,
    models_response,
    predict_request,
    predict_response,
    with_prefix,
)
from pop.service.rpc.gate import tenant_metadata
from pop.service.rpc.status import abort, cancelled_code, status_code
from pop.service.schemas import MapInfo
from pop.v1 import prediction_pb2 as pb
from pop.v1 import prediction_pb2_grpc as pb_grpc

log = logging.getLogger(__name__)

SHUTDOWN_MESSAGE = "server shutting down: reconnect (the session's tracks stay in the cache)"
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["PredictionService"].full_name
# a call refused with a request this large gives the memory it took back to the system
RELEASE_AFTER_BYTES = 1 << 20
TRACED_CALLS = frozenset({"Predict", "Compare"})  # StreamPredict: a span per frame instead

R = TypeVar("R")


class _Outcome:
    """The status a call ended with, for the metrics; its request id; and what its method
    learnt for its span (model, agents, stages)."""

    def __init__(self, request_id: str) -> None:
        self.code = grpc.StatusCode.OK
        self.request_id = request_id
        self.model: str | None = None
        self.agents: int | None = None
        self.stages: StageTimes | None = None
        self.request_bytes = 0  # of a Predict or Compare request (its size was checked)


@contextlib.asynccontextmanager
async def _call_status(
    servicer: PredictionServicer, method: str, context: grpc.aio.ServicerContext
) -> AsyncIterator[_Outcome]:
    """Around every call: its request id (the client's ``x-request-id`` or a new one) in the
    logs and in the answer's initial metadata; the service's errors become status codes,
    anything else INTERNAL; the call is counted and timed under the code it ended with, and
    with traces on Predict and Compare are a span."""
    started = time.perf_counter()
    given = dict(context.invocation_metadata() or ()).get(request_ids.HEADER)
    rid = request_id(given if isinstance(given, str) else None)
    request_ids.current.set(rid)
    outcome = _Outcome(rid)
    traced = servicer._begin(method, "grpc", context, rid) if method in TRACED_CALLS else None
    try:
        await context.send_initial_metadata(((request_ids.HEADER, rid),))
        yield outcome
    except ServiceError as e:
        outcome.code = status_code(e)
        await abort(context, e)
    except asyncio.CancelledError:
        outcome.code = cancelled_code(context)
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
        if outcome.code != grpc.StatusCode.OK and outcome.request_bytes >= RELEASE_AFTER_BYTES:
            # a large refused request: its message and what was parsed from it are freed
            # when the call's task ends, and glibc would keep that memory (up to
            # TRIM_ABOVE of it) resident
            task = asyncio.current_task()
            if task is not None:
                task.add_done_callback(_release_free_memory)
        if traced is not None:
            code = outcome.code
            error = None if code == grpc.StatusCode.OK else code.name
            servicer._end(traced, outcome.stages, outcome.model, outcome.agents, error, code)


def _rpc(
    method: Callable[[PredictionServicer, Any, grpc.aio.ServicerContext], Awaitable[R]],
) -> Callable[[PredictionServicer, Any, grpc.aio.ServicerContext], Awaitable[R]]:
    """A unary method with the service's errors mapped to status codes, and metrics."""

    @functools.wraps(method)
    async def handler(self: PredictionServicer, request: Any, context: grpc.aio.ServicerContext):
        async with _call_status(self, method.__name__, context):
            return await method(self, request, context)

    return handler


class PredictionServicer(pb_grpc.PredictionServiceServicer):
    def __init__(
        self,
        core: PredictionCore,
        tenants: Tenants,
        metrics: Metrics,
        settings: Settings,
        admission: Admission,
        tracing: Tracing | None = None,
    ) -> None:
        self.core = core
        self.tenants = tenants
        self.metrics = metrics
        self.settings = settings
        # once the server drains, every open stream ends after the frame it is answering
        # (UNAVAILABLE, so that the client reconnects, to another replica if there is one)
        self.admission = admission
        self.tracing = tracing  # None: traces off
        self.open_streams = 0

    # -- unary -----------------------------------------------------------------------------

    # Predict and Compare note what their span says on the call's outcome: not through _rpc

    async def Predict(self, request: pb.PredictRequest, context: grpc.aio.ServicerContext):
        async with _call_status(self, "Predict", context) as call:
            self._check_size(request, call=call)
            stages = call.stages = StageTimes("grpc")
            parsed = predict_request(request)
            stages.lap("parse")
            call.agents = len(parsed.agents)
            response = await self.core.predict(parsed, self._tenant(context), stages)
            call.model = response.model
            answer = predict_response(response)
            stages.lap("render")
            stages.observe(self.metrics)
            return answer

    async def Compare(self, request: pb.PredictRequest, context: grpc.aio.ServicerContext):
        async with _call_status(self, "Compare", context) as call:
            self._check_size(request, call=call)
            parsed = predict_request(request)
            call.model, call.agents = "compare", len(parsed.agents)
            response = await self.core.compare(parsed, self._tenant(context))
            return compare_response(response)

    @_rpc
    async def ListModels(self, request: pb.ListModelsRequest, context: grpc.aio.ServicerContext):
        return models_response(self.core.models())

    @_rpc
    async def PutMap(self, request: pb.PutMapRequest, context: grpc.aio.ServicerContext):
        _check_map_id(request.map_id)
        tenant = self._tenant(context)

        def register() -> tuple[MapInfo, bool]:
            with self.core.reading_map(request.map_id, tenant, "map.") as builder:
                builder.add_all(map_lanes(request.map))
                return self.core.put_map(request.map_id, builder, tenant)

        # a city network is large: convert, validate and index it off the event loop
        info, created = await asyncio.to_thread(register)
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
        metrics = self.metrics
        self.open_streams += 1
        metrics.grpc_streams_open.inc()
        stream = _StreamState()
        try:
            async with _call_status(self, "StreamPredict", context) as outcome:
                tenant = self._tenant(context)
                async for result in self._answer(frames, tenant, stream, context, outcome):
                    yield result
                if self.admission.draining:
                    outcome.code = grpc.StatusCode.UNAVAILABLE
                    await context.abort(outcome.code, SHUTDOWN_MESSAGE)
        finally:
            self.open_streams -= 1
            metrics.grpc_streams_open.dec()

    async def _answer(
        self,
        frames: AsyncIterator[pb.StreamFrame],
        tenant: str,
        stream: _StreamState,
        context: grpc.aio.ServicerContext,
        call: _Outcome,
    ) -> AsyncIterator[pb.StreamResult]:
        """Frames in, results out, one at a time and in order, until the client closes its
        side or the server drains; with traces on, each frame is a span (a stream may live
        for hours), its parent the caller's context of the stream."""
        incoming = aiter(frames)
        drained = asyncio.ensure_future(self.admission.wait_draining())
        next_frame: asyncio.Future[pb.StreamFrame] | None = None
        try:
            while True:
                next_frame = asyncio.ensure_future(anext(incoming))
                await asyncio.wait({next_frame, drained}, return_when=asyncio.FIRST_COMPLETED)
                if not next_frame.done():
                    return
                try:
                    frame = next_frame.result()
                except StopAsyncIteration:
                    return
                received = time.perf_counter()
                traced = self._begin("StreamPredict", "grpc_stream", context, call.request_id)
                result = pb.StreamResult(sequence=frame.sequence)
                stages = StageTimes("grpc_stream")
                model: str | None = None
                error: str | None = None
                try:
                    response = await self._frame(frame, tenant, stream, stages)
                    model = response.model
                    result.response.CopyFrom(predict_response(response))
                    stages.lap("render")
                    stages.observe(self.metrics)
                    outcome = "ok"
                except (RequestError, NotFound, TooLarge, Overloaded) as e:
                    # this frame is refused and the stream goes on (a full queue too: its
                    # points are merged into the cache, and the next frame may find room)
                    result.error.CopyFrom(frame_error(e))
                    outcome, error = "error", e.code
                except BaseException as e:
                    error = type(e).__name__  # it ends the stream (with _call_status's code)
                    raise
                finally:
                    if traced is not None:  # a frame has its result, not a status code
                        agents = len(frame.request.agents)
                        self._end(traced, stages, model, agents, error, None)
                self.metrics.grpc_frames.labels(outcome).inc()
                result.server_ms = (time.perf_counter() - received) * 1000
                yield result
        finally:
            drained.cancel()
            if next_frame is not None:
                _abandon(next_frame)
            # a read that failed holds its error, whose traceback holds this frame: a
            # cycle through the call's context unless the frame lets go of the read
            # (pop.service.rpc.gate._settled: issue 31, finding 1)
            next_frame = None

    async def _frame(
        self, frame: pb.StreamFrame, tenant: str, stream: _StreamState, stages: StageTimes
    ) -> PredictResult:
        self._check_size(frame.request, "request")
        stages.start()
        request = predict_request(frame.request, prefix="request.")
        stages.lap("parse")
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
            response = await self.core.predict(request, tenant, stages)
        except (RequestError, NotFound) as e:  # paths inside the frame, as above
            raise with_prefix(e, "request.") from e
        stream.session_id, stream.timestamp = request.session_id, request.timestamp
        return response

    # -- helpers ---------------------------------------------------------------------------

    def _tenant(self, context: grpc.aio.ServicerContext) -> str:
        # the key (checked by GrpcTenantGate already), else POP_TENANT_HEADER (ops/auth.py)
        return self.tenants.resolve(
            tenant_metadata(context.invocation_metadata() or ()), "metadata"
        )

    def _check_size(
        self, message: pb.PredictRequest, where: str = "", call: _Outcome | None = None
    ) -> None:
        limit = self.settings.max_body_bytes
        size = message.ByteSize()
        if call is not None:
            call.request_bytes = size
        if size > limit:
            raise TooLarge.at(where, f"{size} bytes, more than POP_MAX_BODY_BYTES={limit}")

    def _begin(
        self, method: str, transport: str, context: grpc.aio.ServicerContext, rid: str
    ) -> CallTrace | None:
        """The span of a call (of a stream: of one frame), None with traces off."""
        if self.tracing is None:
            return None
        return self.tracing.begin(
            f"{SERVICE_NAME}/{method}",
            tenant_metadata(context.invocation_metadata() or ()),
            {
                "rpc.system": "grpc",
                "rpc.service": SERVICE_NAME,
                "rpc.method": method,
                TRANSPORT: transport,
                REQUEST_ID: rid,
            },
        )

    def _end(
        self,
        traced: CallTrace,
        stages: StageTimes | None,
        model: str | None,
        agents: int | None,
        error: str | None,
        code: grpc.StatusCode | None,
    ) -> None:
        assert self.tracing is not None  # _begin made ``traced``
        attributes = {
            "rpc.grpc.status_code": None if code is None else code.value[0],
            MODEL: model,
            AGENTS: agents,
        }
        self.tracing.end(traced, stages, error, attributes)

    def _observe(self, method: str, code: grpc.StatusCode, seconds: float) -> None:
        metrics = self.metrics
        metrics.grpc_requests.labels(method, code.name).inc()
        metrics.grpc_latency.labels(method, code.name).observe(seconds)


class _StreamState:
    """What a stream remembers between frames: its session and the last answered time."""

    def __init__(self) -> None:
        self.session_id: str | None = None
        self.timestamp: float | None = None


def _release_free_memory(task: asyncio.Task) -> None:
    release_free_memory()


def _abandon(read: asyncio.Future) -> None:
    """Cancel the read of a stream's next frame that nobody will wait for any more, and take
    its outcome whenever it comes. When the call ends (the client cancels, its deadline
    passes) while the read is pending, the read still finishes, with StopAsyncIteration (the
    request stream ended) or an error; left alone, asyncio logs it as "Task exception was
    never retrieved" (issue 20, finding 8)."""
    read.cancel()
    read.add_done_callback(lambda done: done.cancelled() or done.exception())


def _check_map_id(map_id: str) -> None:
    if not 1 <= len(map_id) <= 128:
        raise RequestError.at("map_id", "1 to 128 characters")
