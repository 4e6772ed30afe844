"""``POST /v1/predict`` and ``POST /v1/compare``. Both read their body raw
(:mod:`pop.service.request.parse`) and answer from the core's arrays
(:mod:`pop.service.request.results`)."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import Response

from pop.service.http.deps import CoreDep, TenantDep
from pop.service.http.openapi import ERRORS, json_body
from pop.service.ops.metrics import StageTimes
from pop.service.request.parse import parse_json
from pop.service.schemas import CompareResponse, PredictResponse

router = APIRouter()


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
    parsed = parse_json(body)
    stages.lap("parse")
    request.state.agents = len(parsed.agents)
    result = await core.predict(parsed, tenant, stages)
    request.state.model = result.model  # the model label of the request metrics
    content = result.json(parsed.packed_trajectories)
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
    parsed = parse_json(await request.body())
    request.state.agents = len(parsed.agents)
    result = await core.compare(parsed, tenant)
    return Response(result.json(parsed.packed_trajectories), media_type="application/json")
