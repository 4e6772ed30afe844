"""``GET /v1/models`` and ``GET /v1/ab/report``: what is served, and how the A/B arms fare."""

from __future__ import annotations

from fastapi import APIRouter

from pop.service.http.deps import CoreDep, TenantDep
from pop.service.schemas import ABReport, ModelsResponse

router = APIRouter()


@router.get("/v1/models")
async def models(core: CoreDep) -> ModelsResponse:
    return core.models()


@router.get("/v1/ab/report")
async def ab_report(core: CoreDep, tenant: TenantDep) -> ABReport:
    """Per arm: requests, scored predictions, mean errors, latency percentiles (of the
    caller's tenant)."""
    return await core.ab_report(tenant)
