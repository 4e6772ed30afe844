"""``POST /v1/predict`` and ``POST /v1/compare``. Both read their body raw
(:mod:`pop.service.request.parse`) and answer from the core's arrays
(:mod:`pop.service.request.results`)."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import TypeVar

from fastapi import APIRouter, Request
from fastapi.responses import Response

from pop.service.http.deps import CoreDep, TenantDep
from pop.service.http.openapi import ERRORS, json_body
from pop.service.ops.metrics import StageTimes
from pop.service.request.parse import parse_json
from pop.service.schemas import CompareResponse, PredictResponse

router = APIRouter()

# a body this large is parsed, and its answer written, in a thread: parsing 16 MiB takes about
# a second, and on the event loop /livez and every other request would wait that long; below
# it the thread hop (~0.1 ms) would cost more than it frees
OFF_LOOP_BYTES = 1 << 20
T = TypeVar("T")


async def _off_loop_if_large(size: int, fn: Callable[..., T], *args: object) -> T:
    if size < OFF_LOOP_BYTES:
        return fn(*args)
    return await asyncio.to_thread(fn, *args)


@router.post(
    "/v1/predict",
    response_model=PredictResponse,
    responses=ERRORS,
    openapi_extra=json_body("PredictRequest"),
)
async def predict(request: Request, core: CoreDep, tenant: TenantDep) -> Response:
    """Multimodal trajectories for the agents with ``predict: true``."""
    body = await request.body()
    stages = StageTimes("http")
    request.state.stages = stages  # the request's stage spans (RequestTraces, when on)
    parsed = await _off_loop_if_large(len(body), parse_json, body)
    stages.lap("parse")
    request.state.agents = len(parsed.agents)
    result = await core.predict(parsed, tenant, stages)
    request.state.model = result.model  # the model label of the request metrics
    content = await _off_loop_if_large(len(body), result.json, parsed.packed_trajectories)
    stages.lap("render")
    stages.observe(core.metrics)
    return Response(content, media_type="application/json")


@router.post(
    "/v1/compare",
    response_model=CompareResponse,
    responses=ERRORS,
    openapi_extra=json_body("PredictRequest"),
)
async def compare(request: Request, core: CoreDep, tenant: TenantDep) -> Response:
    """Both models on the same input, and per agent the distance between their most
    likely trajectories (``model`` is ignored)."""
    request.state.model = "compare"
    body = await request.body()
    parsed = await _off_loop_if_large(len(body), parse_json, body)
    request.state.agents = len(parsed.agents)
    result = await core.compare(parsed, tenant)
    content = await _off_loop_if_large(len(body), result.json, parsed.packed_trajectories)
    return Response(content, media_type="application/json")
