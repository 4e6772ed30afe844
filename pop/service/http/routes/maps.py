"""``PUT|GET|DELETE /v1/maps/{map_id}``: lane maps registered once, named by requests."""

from __future__ import annotations

import asyncio
from typing import Annotated

from fastapi import APIRouter, Path, Request
from fastapi.responses import JSONResponse, Response

from pop.service.http.deps import CoreDep, TenantDep
from pop.service.http.openapi import ERRORS, json_body
from pop.service.request.parse import MapReader
from pop.service.schemas import MapInfo

MAPS_PREFIX = "/v1/maps/"

router = APIRouter()


@router.put(
    MAPS_PREFIX + "{map_id}",
    response_model=MapInfo,
    responses={201: {"model": MapInfo}, **ERRORS},
    openapi_extra=json_body("MapIn"),  # the body is read lane by lane as it arrives
)
async def put_map(
    map_id: Annotated[str, Path(min_length=1, max_length=128)],
    request: Request,
    core: CoreDep,
    tenant: TenantDep,
) -> JSONResponse:
    """Register (201) or replace (200) a lane map; requests name it with ``map_id``."""
    with core.reading_map(map_id, tenant) as builder:
        reader = MapReader(core.settings.max_lane_points)
        # each chunk's lanes are read before the next chunk is: the body is never whole in
        # memory (the server reads no faster than it parses), the event loop never runs more
        # than a chunk's lanes between two turns, and a map past its tenant's budget is
        # refused at the lane that passes it
        async for chunk in request.stream():
            if not builder.add_all(reader.feed(chunk)):
                break
        else:
            builder.add_all(reader.close())
        # a city network is large: index it off the event loop
        info, created = await asyncio.to_thread(core.put_map, map_id, builder, tenant)
    return JSONResponse(info.model_dump(), status_code=201 if created else 200)


@router.get(MAPS_PREFIX + "{map_id}", responses=ERRORS)
async def get_map(map_id: str, core: CoreDep, tenant: TenantDep) -> MapInfo:
    return core.get_map(map_id, tenant)


@router.delete(MAPS_PREFIX + "{map_id}", status_code=204, responses=ERRORS)
async def delete_map(map_id: str, core: CoreDep, tenant: TenantDep) -> Response:
    core.delete_map(map_id, tenant)
    return Response(status_code=204)
