"""Tenants, API keys and per-tenant limits on the real server (HTTP and gRPC on loopback):
what one tenant stores (tracks, maps, A/B records) is invisible to another, even with the
same session, agent and map ids; keys authenticate and pick the tenant; limits answer 429 /
RESOURCE_EXHAUSTED; the open endpoints stay open."""

from __future__ import annotations

import uuid

import grpc
import pytest
from conftest import serve
from pop.v1 import prediction_pb2 as pb
from pop.v1 import prediction_pb2_grpc as pb_grpc

TENANT = "X-Pop-Tenant"
LANE_A = {"id": "a-lane", "centerline": [[0.0, 0.0], [50.0, 0.0]]}
LANE_B = {"id": "b-lane", "centerline": [[0.0, 10.0], [50.0, 10.0]], "type": "bike"}


def session() -> str:
    return f"sec-{uuid.uuid4().hex[:8]}"


def agent(history: list[dict], agent_id: str = "1") -> dict:
    return {"id": agent_id, "type": "vehicle", "history": history}


def line(n: int, t0: float = 0.0) -> list[dict]:
    return [{"t": round(t0 + 0.1 * k, 6), "x": float(k), "y": 0.0} for k in range(n)]


def test_tenants_never_share_maps_tracks_or_ab_records(registry) -> None:
    a, b = {TENANT: "tenant-a"}, {TENANT: "tenant-b"}
    with serve(registry, tenant_header=TENANT) as server:
        http = server.http
        assert http.put("/v1/maps/m", json={"lanes": [LANE_A]}, headers=a).status_code == 201
        # b sees no map "m", cannot delete a's, and its own "m" does not replace a's
        assert http.get("/v1/maps/m", headers=b).status_code == 404
        assert http.delete("/v1/maps/m", headers=b).status_code == 404
        assert http.put("/v1/maps/m", json={"lanes": [LANE_B] * 1}, headers=b).status_code == 201
        assert http.get("/v1/maps/m", headers=a).json()["bounds"] == [0.0, 0.0, 50.0, 0.0]
        assert http.get("/v1/maps/m", headers=b).json()["bounds"] == [0.0, 10.0, 50.0, 10.0]
        assert http.get("/v1/maps/m").status_code == 404  # the default tenant has none

        sid = session()
        seeded = server.predict(
            {"model": "pop", "session_id": sid, "map_id": "m", "agents": [agent(line(5))]},
            headers=a,
        )
        assert seeded["predictions"][0]["history_steps"] == 5
        # b, same session and agent id: no track of a's, and no A/B record of a's
        theirs = server.predict(
            {"model": "pop", "session_id": sid, "agents": [agent([])]}, headers=b
        )
        assert theirs["cache"] == "miss" and theirs["predictions"] == []
        report_a = {r["model"]: r for r in http.get("/v1/ab/report", headers=a).json()["arms"]}
        report_b = {r["model"]: r for r in http.get("/v1/ab/report", headers=b).json()["arms"]}
        assert report_a["pop"]["requests"] == 1 and report_a["pop"]["pending_predictions"] == 1
        assert report_b["pop"]["requests"] == 1 and report_b["pop"]["pending_predictions"] == 0

        # gRPC: the same tenant rule (metadata), the same maps
        with grpc.insecure_channel(server.grpc_target) as channel:
            stub = pb_grpc.PredictionServiceStub(channel)
            meta_b = ((TENANT.lower(), "tenant-b"),)
            info = stub.GetMap(pb.GetMapRequest(map_id="m"), metadata=meta_b)
            assert (info.bounds.min_y, info.bounds.max_y) == (10.0, 10.0)
            stub.DeleteMap(pb.DeleteMapRequest(map_id="m"), metadata=meta_b)
            with pytest.raises(grpc.RpcError) as gone:
                stub.GetMap(pb.GetMapRequest(map_id="m"), metadata=meta_b)
            assert gone.value.code() == grpc.StatusCode.NOT_FOUND
        assert http.get("/v1/maps/m", headers=a).status_code == 200  # a's map untouched


def test_map_quota_is_per_tenant(registry) -> None:
    a, b = {TENANT: "tenant-a"}, {TENANT: "tenant-b"}
    with serve(registry, tenant_header=TENANT, max_maps=1) as server:
        http = server.http
        assert http.put("/v1/maps/one", json={"lanes": [LANE_A]}, headers=a).status_code == 201
        full = http.put("/v1/maps/two", json={"lanes": [LANE_A]}, headers=a)
        assert full.status_code == 409 and full.json()["field"] == "map_id"
        # a tenant that fills its quota does not use up another's
        assert http.put("/v1/maps/one", json={"lanes": [LANE_B]}, headers=b).status_code == 201
