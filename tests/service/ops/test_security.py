"""Tenants, API keys and per-tenant limits on the real server (HTTP and gRPC on loopback):
what one tenant stores (tracks, maps, A/B records) is invisible to another, even with the
same session, agent and map ids; keys authenticate and pick the tenant; limits answer 429 /
RESOURCE_EXHAUSTED; the open endpoints stay open."""

from __future__ import annotations

import uuid

import grpc
import pytest

from pop.v1 import prediction_pb2 as pb
from pop.v1 import prediction_pb2_grpc as pb_grpc
from tests.helpers.processes import serve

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
        too_long = http.get("/v1/maps/m", headers={TENANT: "t" * 129})
        assert too_long.status_code == 422 and too_long.json()["field"] == f"headers.{TENANT}"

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


# -- API keys ------------------------------------------------------------------------------------

KEYS = "key-a=tenant-a"
KEYS_FILE = "# tenant b rotates its key: both work\nkey-b=tenant-b\nkey-b2=tenant-b\n"


@pytest.fixture(scope="module")
def keyed(registry, tmp_path_factory):
    keys_file = tmp_path_factory.mktemp("keys") / "keys"
    keys_file.write_text(KEYS_FILE)
    # the tenant header is set too: with keys, it must not choose the tenant
    with serve(registry, api_keys=KEYS, api_keys_file=keys_file, tenant_header=TENANT) as server:
        yield server


def bearer(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def test_a_missing_or_wrong_key_is_a_401_and_runs_nothing(keyed) -> None:
    body = {"agents": [agent(line(3))]}
    inferences = keyed.metric("pop_inference_duration_seconds_count", model="pop")
    for headers, says in [
        ({}, "API key is required"),
        (bearer("key-c"), "unknown API key"),
        (bearer("key-aa"), "unknown API key"),  # a key that starts with a real one
        ({"Authorization": "Basic key-a"}, "API key is required"),
        ({"X-API-Key": "key-"}, "unknown API key"),
        ({TENANT: "tenant-a"}, "API key is required"),  # the header alone is not a key
    ]:
        r = keyed.http.post("/v1/predict", json=body, headers=headers)
        assert r.status_code == 401, (headers, r.text)
        assert r.headers["www-authenticate"].startswith("Bearer")
        assert r.json()["error"] == "unauthenticated" and says in r.json()["message"]
    for path in ("/v1/models", "/v1/ab/report", "/v1/maps/m", "/ui/api/scenes"):
        assert keyed.http.get(path).status_code == 401, path
    assert keyed.metric("pop_inference_duration_seconds_count", model="pop") == inferences
    assert keyed.metric("pop_refused_total", transport="http", reason="unauthenticated") >= 10
    # the open endpoints stay open
    for path in ("/livez", "/readyz", "/metrics", "/openapi.json", "/docs", "/ui"):
        assert keyed.http.get(path).status_code == 200, path
    assert keyed.predict(body, headers=bearer("key-a"))["predictions"]
    assert keyed.predict(body, headers={"X-API-Key": "key-b2"})["predictions"]


def test_the_openapi_document_says_which_routes_need_a_key_and_how_to_send_it(keyed) -> None:
    spec = keyed.http.get("/openapi.json").json()  # an open path itself
    schemes = spec["components"]["securitySchemes"]
    assert schemes["bearer"] == {**schemes["bearer"], "type": "http", "scheme": "bearer"}
    assert schemes["apiKey"] == {"type": "apiKey", "in": "header", "name": "x-api-key"}
    either = [{"bearer": []}, {"apiKey": []}]
    assert spec["paths"]["/v1/predict"]["post"]["security"] == either
    assert spec["paths"]["/v1/maps/{map_id}"]["put"]["security"] == either
    assert spec["paths"]["/readyz"]["get"]["security"] == []  # open: no key
    assert spec["paths"]["/metrics"]["get"]["security"] == []


def test_the_key_decides_the_tenant_whatever_the_header_says(keyed) -> None:
    http, a, b = keyed.http, bearer("key-a"), {"X-API-Key": "key-b"}
    mid = f"m-{uuid.uuid4().hex[:6]}"
    assert http.put(f"/v1/maps/{mid}", json={"lanes": [LANE_A]}, headers=a).status_code == 201
    # b, claiming tenant-a by the header, still is tenant-b
    lying = {**b, TENANT: "tenant-a"}
    assert http.get(f"/v1/maps/{mid}", headers=lying).status_code == 404
    assert http.delete(f"/v1/maps/{mid}", headers=lying).status_code == 404
    assert http.get(f"/v1/maps/{mid}", headers=a).status_code == 200

    sid = session()
    keyed.predict({"session_id": sid, "agents": [agent(line(4))]}, headers=a)
    theirs = keyed.predict({"session_id": sid, "agents": [agent([])]}, headers=lying)
    assert theirs["cache"] == "miss" and theirs["predictions"] == []
    # b's second key is the same tenant: it sees what b stored
    keyed.predict({"session_id": sid, "agents": [agent(line(2), "2")]}, headers=b)
    again = keyed.predict(
        {"session_id": sid, "agents": [agent([], "2")]}, headers={"X-API-Key": "key-b2"}
    )
    assert again["cache"] == "hit" and again["predictions"][0]["history_steps"] == 2
    mine = keyed.predict({"session_id": sid, "agents": [agent([])]}, headers=a)
    assert mine["cache"] == "hit" and mine["predictions"][0]["history_steps"] == 4


def test_grpc_keys_tenants_and_open_services(keyed) -> None:
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    one = pb.PredictRequest(
        agents=[pb.Agent(id="1", type="vehicle", history=[pb.Point(t=0, x=0, y=0)])]
    )
    with grpc.insecure_channel(keyed.grpc_target) as channel:
        stub = pb_grpc.PredictionServiceStub(channel)
        for metadata in [(), (("authorization", "Bearer nope"),), (("x-api-key", "key-"),)]:
            for call, message in [
                (stub.Predict, one),
                (stub.ListModels, pb.ListModelsRequest()),
                (stub.GetABReport, pb.GetABReportRequest()),
            ]:
                with pytest.raises(grpc.RpcError) as refused:
                    call(message, metadata=metadata)
                assert refused.value.code() == grpc.StatusCode.UNAUTHENTICATED
                assert dict(refused.value.trailing_metadata())["pop-error-code"] == (
                    "unauthenticated"
                )
            with pytest.raises(grpc.RpcError) as refused:
                list(stub.StreamPredict(iter([pb.StreamFrame(request=one)]), metadata=metadata))
            assert refused.value.code() == grpc.StatusCode.UNAUTHENTICATED
        refused = keyed.metric("pop_refused_total", transport="grpc", reason="unauthenticated")
        assert refused >= 12
        assert stub.Predict(one, metadata=(("authorization", "Bearer key-a"),)).predictions
        assert stub.Predict(one, metadata=(("x-api-key", "key-b"),)).predictions
        health = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest())
        assert health.status == health_pb2.HealthCheckResponse.SERVING

        mid = f"g-{uuid.uuid4().hex[:6]}"
        a = (("authorization", "Bearer key-a"),)
        b = (("x-api-key", "key-b"), (TENANT.lower(), "tenant-a"))
        lane = pb.Lane(id="l", centerline=[0, 0, 50, 0])
        stub.PutMap(pb.PutMapRequest(map_id=mid, map=pb.Map(lanes=[lane])), metadata=a)
        with pytest.raises(grpc.RpcError) as hidden:
            stub.GetMap(pb.GetMapRequest(map_id=mid), metadata=b)
        assert hidden.value.code() == grpc.StatusCode.NOT_FOUND
        assert stub.GetMap(pb.GetMapRequest(map_id=mid), metadata=a).lanes == 1


def test_key_settings_are_checked_at_startup(tmp_path) -> None:
    from pop.service.assembly import assemble
    from pop.service.ops.auth import parse_keys
    from pop.service.ops.settings import Settings, SettingsError

    assert parse_keys("k1=a, k2=b\nk3=a # c\n", "X") == {"k1": "a", "k2": "b", "k3": "a"}
    for bad, says in [
        ("k1", "key=tenant"),
        ("=a", "key=tenant"),
        ("k1=", "key=tenant"),
        ("k1=a,k1=b", "two tenants"),
        ("k 1=a", "printable ASCII"),
        ("k1=" + "t" * 129, "longer than 128"),
        (",", "no key=tenant pair"),
    ]:
        with pytest.raises(SettingsError, match=says) as caught:
            assemble(Settings(api_keys=bad))
        assert "POP_API_KEYS" in str(caught.value) and "k1=" not in str(caught.value)
    with pytest.raises(SettingsError, match="POP_API_KEYS_FILE"):
        assemble(Settings(api_keys_file=tmp_path / "missing"))
    assert "secret" not in repr(Settings(api_keys="secret=a"))


def test_pop_serve_refuses_to_start_on_a_bad_key_setting(monkeypatch, capsys) -> None:
    from pop.service.cli import main

    monkeypatch.setenv("POP_API_KEYS", "secret-key-without-tenant")
    assert main(["--port", "1", "--grpc-port", "2"]) == 2
    err = capsys.readouterr().err
    assert "POP_API_KEYS" in err and "key=tenant" in err and "secret-key" not in err


# -- per-tenant limits ---------------------------------------------------------------------------


def test_token_buckets_refill_at_the_rate_up_to_the_burst() -> None:
    from pop.service.ops.limits import TokenBuckets

    now = [0.0]
    buckets = TokenBuckets(rate=2.0, burst=3, clock=lambda: now[0])
    assert [buckets.take("a") for _ in range(3)] == [0.0, 0.0, 0.0]
    assert buckets.take("a") == pytest.approx(0.5)  # empty: the next token in 1 / rate
    assert buckets.take("b") == 0.0  # another tenant, another bucket
    now[0] = 0.5
    assert buckets.take("a") == 0.0 and buckets.take("a") > 0
    now[0] = 100.0  # a long pause fills the bucket to the burst, no more
    assert [buckets.take("a") for _ in range(4)][-1] > 0


def test_a_tenant_past_its_rate_gets_429_and_resource_exhausted(registry) -> None:
    # one token per 20 s: the burst of 3 is all a tenant gets during the test
    with serve(registry, api_keys="ka=a,kb=b", tenant_rps=0.05, tenant_burst=3) as server:
        http, a = server.http, bearer("ka")
        assert [http.get("/v1/models", headers=a).status_code for _ in range(3)] == [200] * 3
        over = http.post("/v1/predict", json={"agents": [agent(line(1))]}, headers=a)
        assert over.status_code == 429 and over.json()["error"] == "rate_limited"
        assert int(over.headers["retry-after"]) >= 1 and "POP_TENANT_RPS" in over.json()["message"]
        assert http.get("/v1/models", headers=bearer("kb")).status_code == 200  # b has its own
        assert http.get("/livez").status_code == 200 and http.get("/metrics").status_code == 200
        assert http.get("/v1/models").status_code == 401  # no key: refused before any limit
        with grpc.insecure_channel(server.grpc_target) as channel:
            stub = pb_grpc.PredictionServiceStub(channel)
            with pytest.raises(grpc.RpcError) as caught:
                stub.ListModels(pb.ListModelsRequest(), metadata=(("x-api-key", "ka"),))
            assert caught.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            assert stub.ListModels(pb.ListModelsRequest(), metadata=(("x-api-key", "kb"),))
        assert server.metric("pop_refused_total", transport="http", reason="rate_limited") == 1
        assert server.metric("pop_refused_total", transport="grpc", reason="rate_limited") == 1


def test_a_tenant_past_its_open_streams_is_refused_and_others_are_not(registry) -> None:
    import threading
    import time

    def held(sid: str, release: threading.Event):
        point = pb.Point(t=0, x=0, y=0)
        request = pb.PredictRequest(
            session_id=sid,
            timestamp=0.0,
            agents=[pb.Agent(id="1", type="vehicle", history=[point])],
        )
        yield pb.StreamFrame(sequence=1, request=request)
        release.wait(30)

    with (
        serve(registry, tenant_header=TENANT, tenant_max_streams=1) as server,
        grpc.insecure_channel(server.grpc_target) as channel,
    ):
        stub = pb_grpc.PredictionServiceStub(channel)
        a, b = ((TENANT.lower(), "a"),), ((TENANT.lower(), "b"),)
        release = threading.Event()
        try:
            first = stub.StreamPredict(held(session(), release), metadata=a)
            assert next(first).response.predictions
            with pytest.raises(grpc.RpcError) as caught:
                list(stub.StreamPredict(held(session(), threading.Event()), metadata=a))
            assert caught.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            assert "POP_TENANT_MAX_STREAMS=1" in caught.value.details()
            other = stub.StreamPredict(held(session(), release), metadata=b)
            assert next(other).response.predictions  # b's stream is not a's
            # unary calls are not streams
            assert stub.ListModels(pb.ListModelsRequest(), metadata=a).models
        finally:
            release.set()
        first.cancel()
        other.cancel()
        deadline = time.monotonic() + 10
        while server.service.limits.open_streams("a") and time.monotonic() < deadline:
            time.sleep(0.02)
        again = stub.StreamPredict(iter([next(held(session(), release))]), metadata=a)
        assert [r.sequence for r in again] == [1]  # the slot came back


# -- checkpoints ---------------------------------------------------------------------------------


class _Payload:
    """A pickled object that would run code when unpickled (harmless here: getpid)."""

    def __reduce__(self):
        import os

        return (os.getpid, ())


def test_checkpoints_are_hashed_before_torch_reads_them_and_loaded_weights_only(
    tmp_path, monkeypatch
) -> None:
    import json
    import shutil

    import torch

    from pop.model import checkpoint
    from pop.model.checkpoint import CheckpointError, load_checkpoint, sha256_of, shipped_checkpoint

    path = tmp_path / "pop.pt"
    shutil.copy(shipped_checkpoint("pop"), path)
    shutil.copy(shipped_checkpoint("pop").with_suffix(".json"), tmp_path / "pop.json")
    real_load, calls = torch.load, []

    def recording_load(*args, **kwargs):
        calls.append(kwargs)
        return real_load(*args, **kwargs)

    monkeypatch.setattr(checkpoint.torch, "load", recording_load)
    assert load_checkpoint(path).name == "pop"
    assert [c.get("weights_only") for c in calls] == [True]

    data = bytearray(path.read_bytes())
    data[-10] ^= 0x01  # one bit
    path.write_bytes(bytes(data))
    calls.clear()
    with pytest.raises(CheckpointError, match="sha256") as caught:
        load_checkpoint(path)
    assert str(path) in str(caught.value) and calls == []  # refused before torch.load

    # a file that runs code when unpickled, with a manifest forged to match its hash:
    # weights_only refuses it
    torch.save({"format_version": 1, "weights": _Payload()}, path)
    manifest = json.loads((tmp_path / "pop.json").read_text())
    manifest["sha256"] = sha256_of(path)
    (tmp_path / "pop.json").write_text(json.dumps(manifest))
    with pytest.raises(CheckpointError, match="cannot be read"):
        load_checkpoint(path)
    assert [c.get("weights_only") for c in calls] == [True]


def test_a_stream_past_its_tenants_rate_waits_for_tokens(registry) -> None:
    import queue
    from concurrent.futures import ThreadPoolExecutor
    from concurrent.futures import TimeoutError as FutureTimeout

    frames: queue.Queue = queue.Queue()

    def frame(k: int) -> pb.StreamFrame:
        request = pb.PredictRequest(
            session_id="throttled",
            timestamp=0.1 * k,
            agents=[pb.Agent(id="1", type="vehicle", history=[pb.Point(t=0.1 * k, x=k, y=0)])],
        )
        return pb.StreamFrame(sequence=k, request=request)

    # one token per 20 s, burst 2: the opening takes one, the first frame is free, the
    # second takes the last; the third must wait ~20 s for its token
    with (
        serve(registry, tenant_header=TENANT, tenant_rps=0.05, tenant_burst=2) as server,
        grpc.insecure_channel(server.grpc_target) as channel,
        ThreadPoolExecutor(1) as pool,
    ):
        stub = pb_grpc.PredictionServiceStub(channel)
        a = ((TENANT.lower(), "a"),)
        stream = stub.StreamPredict(iter(frames.get, None), metadata=a)
        for k in (1, 2):
            frames.put(frame(k))
            assert next(stream).sequence == k
        frames.put(frame(3))
        third = pool.submit(next, stream)
        with pytest.raises(FutureTimeout):
            third.result(timeout=1.0)  # held back: no token (a lower bound, safe under load)
        with pytest.raises(grpc.RpcError) as caught:  # the tenant's bucket is empty
            stub.ListModels(pb.ListModelsRequest(), metadata=a)
        assert caught.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert stub.ListModels(pb.ListModelsRequest(), metadata=((TENANT.lower(), "b"),))
        stream.cancel()
        with pytest.raises(grpc.RpcError):
            third.result(timeout=10)
