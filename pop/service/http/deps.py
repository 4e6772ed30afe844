"""FastAPI dependencies of the routes: the parts of the service they use, and the caller's
tenant. ``create_app`` keeps the :class:`~pop.service.assembly.Service` on its own ``app.state``;
routes never reach for it any other way.

The dependencies are coroutines: FastAPI runs a plain ``def`` dependency in its thread pool,
a thread hop per dependency on every request."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from pop.service.assembly import Service
from pop.service.ops.auth import DEFAULT_TENANT
from pop.service.request.core import PredictionCore


async def service_of(request: Request) -> Service:
    return request.app.state.service


async def core_of(request: Request) -> PredictionCore:
    return request.app.state.service.core


async def tenant_of(request: Request) -> str:
    # TenantGate resolved it (from the API key, else POP_TENANT_HEADER: pop/service/ops/auth.py)
    return getattr(request.state, "tenant", DEFAULT_TENANT)


ServiceDep = Annotated[Service, Depends(service_of)]
CoreDep = Annotated[PredictionCore, Depends(core_of)]
TenantDep = Annotated[str, Depends(tenant_of)]
