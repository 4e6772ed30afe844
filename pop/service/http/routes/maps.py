"""``PUT|GET|DELETE /v1/maps/{map_id}``: lane maps registered once, named by requests."""

from __future__ import annotations

import asyncio
from typing import Annotated

from fastapi import APIRouter, Path, Request
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError

from pop.service.errors import from_pydantic
from pop.service.http.deps import CoreDep, TenantDep
from pop.service.http.openapi import ERRORS, json_body
from pop.service.request.core import PredictionCore
from pop.service.schemas import MapIn, MapInfo

MAPS_PREFIX = "/v1/maps/"

router = APIRouter()


@router.put(
    MAPS_PREFIX + "{map_id}",
    response_model=MapInfo,
    responses={201: {"model": MapInfo}, **ERRORS},
    openapi_extra=json_body("MapIn"),  # the body is read raw and parsed off the event loop
)
async def put_map(
    map_id: Annotated[str, Path(min_length=1, max_length=128)],
    request: Request,
    core: CoreDep,
    tenant: TenantDep,
) -> JSONResponse:
    """Register (201) or replace (200) a lane map; requests name it with ``map_id``."""
    body = await request.body()
    # a city network is large: parse and index it off the event loop
    info, created = await asyncio.to_thread(_register_map, core, map_id, body, tenant)
    return JSONResponse(info.model_dump(), status_code=201 if created else 200)


@router.get(MAPS_PREFIX + "{map_id}", responses=ERRORS)
async def get_map(map_id: str, core: CoreDep, tenant: TenantDep) -> MapInfo:
    return core.get_map(map_id, tenant)


@router.delete(MAPS_PREFIX + "{map_id}", status_code=204, responses=ERRORS)
async def delete_map(map_id: str, core: CoreDep, tenant: TenantDep) -> Response:
    core.delete_map(map_id, tenant)
    return Response(status_code=204)


def _register_map(
    core: PredictionCore, map_id: str, body: bytes, tenant: str
) -> tuple[MapInfo, bool]:
    try:
        map_in = MapIn.model_validate_json(body)
    except ValidationError as e:
        raise from_pydantic(e.errors()) from e
    return core.put_map(map_id, map_in, tenant)
