"""Memory bounded by settings whatever the input (issue 20, finding 2), against real ``pop serve``
processes (and a real ``redis-server``) with small bounds: the server's RSS (VmRSS of its
process) during a big map, a flood of maps past the tenant's budget and a flood of big
sessions; a map past its budget refused on both transports, while its body is still
arriving; ``/livez`` answering during a big PUT; a tenant past its Redis budget degraded
alone; refused gRPC calls, large (RSS) and small (no garbage left), freeing what they took
(issue 31, finding 1). Timings are ``bench/memory_bounds.py``'s, never asserted here."""

from __future__ import annotations

import contextlib
import gc
import socket
import sys
import threading
import time
import types
from collections.abc import Iterator
from pathlib import Path

import grpc
import httpx
import orjson
import pytest

from pop.v1 import prediction_pb2 as pb
from pop.v1 import prediction_pb2_grpc as pb_grpc
from tests.helpers.paths import REPO
from tests.helpers.processes import ServeProcess, serve, wait_until

sys.path.insert(0, str(REPO / "bench"))
from servers import rss_mib  # noqa: E402

TENANT = "x-tenant"
MAP_BUDGET = 8 << 20  # POP_MAX_MAP_BYTES_PER_TENANT: one map of 400,000 points fits, two not
STORE_BYTES = 8 << 20  # POP_MEMORY_STORE_MAX_BYTES: three sessions of 50 agents x 1,000 points
# RSS growth allowed over the server's RSS before each flood: the bounds above, the
# transients of reading one map or one request, and the allocator's slack; without the
# bounds each flood below grows RSS by 150-300 MiB
RSS_GROWTH_MIB = 64
LANES, LANE_POINTS = 2000, 200  # a map of 400,000 points, 6 MiB of JSON


class PeakRss:
    """The largest VmRSS of ``pid`` while the block runs (sampled every 5 ms)."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.before = rss_mib(pid)
        self.peak = self.before
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)

    def _sample(self) -> None:
        while not self._stop.wait(0.005):
            self.peak = max(self.peak, rss_mib(self.pid))

    def __enter__(self) -> PeakRss:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)
        self.peak = max(self.peak, rss_mib(self.pid))

    @property
    def growth(self) -> float:
        return self.peak - self.before


def map_body(lanes: int = LANES, points: int = LANE_POINTS, prefix: str = "l") -> bytes:
    """``lanes`` straight lanes of ``points`` points each, on a 60 m grid."""
    return orjson.dumps(
        {
            "lanes": [
                {"id": f"{prefix}{i}", "centerline": [
                    [(i % 100) * 60.0 + 0.25 * k, (i // 100) * 60.0 + 0.001 * k]
                    for k in range(points)]}
                for i in range(lanes)
            ]
        }
    )  # fmt: skip


def session_body(session: str, agents: int = 50, points: int = 1000) -> bytes:
    """A new session of ``agents`` agents x ``points`` points 5 ms apart, none predicted."""
    return orjson.dumps(
        {
            "session_id": session,
            "agents": [
                {"id": f"a{i}", "type": "vehicle", "predict": False, "history": [
                    {"t": 100.0 + 0.005 * k, "x": 0.01 * k, "y": float(i)} for k in range(points)]}
                for i in range(agents)
            ],
        }
    )  # fmt: skip


def metric(base: str, name: str, **labels: str) -> float:
    from prometheus_client.parser import text_string_to_metric_families

    for family in text_string_to_metric_families(httpx.get(f"{base}/metrics").text):
        for sample in family.samples:
            if sample.name == name and all(sample.labels.get(k) == v for k, v in labels.items()):
                return sample.value
    return 0.0


@contextlib.contextmanager
def _serve(log: Path, env: dict[str, str]) -> Iterator[tuple[ServeProcess, str]]:
    with ServeProcess(log, {"POP_TENANT_HEADER": TENANT, **env}) as served:
        served.wait_ready()
        yield served, served.url
        assert "Traceback" not in served.log(), served.log()


@pytest.fixture(scope="module")
def bounded(tmp_path_factory) -> Iterator[tuple[ServeProcess, str]]:
    """``pop serve`` with the in-process store and small memory bounds."""
    env = {
        "POP_MAX_MAP_BYTES_PER_TENANT": str(MAP_BUDGET),
        "POP_MEMORY_STORE_MAX_BYTES": str(STORE_BYTES),
    }
    with _serve(tmp_path_factory.mktemp("bounded") / "serve.log", env) as served:
        yield served


def test_a_big_map_is_read_in_bounded_memory_given_back_and_livez_answers(bounded) -> None:
    served, base = bounded
    small = httpx.put(f"{base}/v1/maps/warm-up", content=map_body(lanes=10))  # first-use costs
    assert small.status_code == 201 and httpx.delete(f"{base}/v1/maps/warm-up").status_code == 204
    body = map_body()
    answers: list[tuple[float, int]] = []  # (when, status) of each /livez during the PUT
    done = threading.Event()

    def probe() -> None:
        with httpx.Client(base_url=base, timeout=60) as client:
            while not done.is_set():
                status = client.get("/livez").status_code
                answers.append((time.monotonic(), status))

    with PeakRss(served.proc.pid) as put_rss, httpx.Client(base_url=base, timeout=120) as http:
        prober = threading.Thread(target=probe, daemon=True)
        prober.start()
        wait_until(lambda: bool(answers))  # the probe runs before the PUT is sent
        sent = time.monotonic()
        put = http.put("/v1/maps/city", content=body, headers={"content-type": "application/json"})
        answered = time.monotonic()
        done.set()
        prober.join(60)
    assert put.status_code == 201, put.text
    assert put.json()["points"] == LANES * LANE_POINTS
    during = [status for when, status in answers if sent < when < answered]
    print(f"\nPUT of {len(body) >> 20} MiB: RSS {put_rss.before:.0f} -> {put_rss.peak:.0f} MiB at "
          f"its peak, {len(during)} /livez answers during it")  # fmt: skip
    assert during and set(during) == {200}  # the event loop went on serving while it read
    assert put_rss.growth < RSS_GROWTH_MIB
    assert httpx.delete(f"{base}/v1/maps/city").status_code == 204
    after = rss_mib(served.proc.pid)
    print(f"after the DELETE: {after:.0f} MiB")
    assert after - put_rss.before < RSS_GROWTH_MIB / 2  # what it freed went back to the system


def test_maps_past_the_tenants_budget_are_refused_naming_it_on_both_transports(bounded) -> None:
    served, base = bounded
    json_headers = {"content-type": "application/json", TENANT: "acme"}
    body = map_body()
    with PeakRss(served.proc.pid) as flood, httpx.Client(base_url=base, timeout=120) as http:
        statuses = [
            http.put(f"/v1/maps/m{k}", content=body, headers=json_headers) for k in range(6)
        ]
    print(f"\n6 PUTs: RSS {flood.before:.0f} -> peak {flood.peak:.0f} MiB")
    assert [r.status_code for r in statuses] == [201] + [413] * 5, [r.text for r in statuses]
    refused = statuses[1].json()
    assert refused["error"] == "payload_too_large"
    assert refused["field"].startswith("lanes[")  # the lane at which the count passed it
    assert "POP_MAX_MAP_BYTES_PER_TENANT" in refused["message"]
    assert flood.growth < RSS_GROWTH_MIB
    # a refused map left nothing: a GET finds none, and the budget is still the one map's
    assert httpx.get(f"{base}/v1/maps/m1", headers=json_headers).status_code == 404

    lanes = pb.Map(
        lanes=[
            pb.Lane(id=f"g{i}", centerline=[v for k in range(LANE_POINTS) for v in (i, 0.25 * k)])
            for i in range(LANES)
        ]
    )
    with grpc.insecure_channel(served.grpc_target) as channel:
        stub = pb_grpc.PredictionServiceStub(channel)
        with pytest.raises(grpc.RpcError) as e:
            stub.PutMap(pb.PutMapRequest(map_id="g", map=lanes), metadata=[(TENANT, "acme")])
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "POP_MAX_MAP_BYTES_PER_TENANT" in e.value.details()
        trailers = dict(e.value.trailing_metadata())
        assert trailers["pop-error-field"].startswith("map.lanes[")
        # another tenant's budget is its own
        other = stub.PutMap(pb.PutMapRequest(map_id="g", map=lanes), metadata=[(TENANT, "globex")])
        assert other.created
    for k in range(6):
        http_delete = httpx.delete(f"{base}/v1/maps/m{k}", headers=json_headers)
        assert http_delete.status_code in (204, 404)
    assert httpx.delete(f"{base}/v1/maps/g", headers={TENANT: "globex"}).status_code == 204


def test_a_map_past_its_budget_is_refused_while_its_body_is_still_arriving(bounded) -> None:
    """The budget is checked while the map is read: the 413 comes back before the client has
    sent the rest of the body (a server that read the whole body first would wait for it)."""
    served, _ = bounded
    body = map_body(lanes=3 * LANES)  # three times the budget
    head = (
        f"PUT /v1/maps/partial HTTP/1.1\r\nhost: 127.0.0.1\r\n{TENANT}: initech\r\n"
        f"content-type: application/json\r\ncontent-length: {len(body)}\r\n\r\n"
    ).encode()
    with socket.create_connection(("127.0.0.1", served.port), timeout=60) as s:
        s.sendall(head + body[: len(body) * 2 // 3])  # twice the budget; the rest never comes
        answer = s.recv(65536).decode("latin-1")
    assert answer.startswith("HTTP/1.1 413"), answer[:300]
    assert "POP_MAX_MAP_BYTES_PER_TENANT" in answer


def test_a_flood_of_big_sessions_stays_within_the_stores_bytes(bounded) -> None:
    served, base = bounded
    evicted_before = metric(base, "pop_track_evictions_total")
    with PeakRss(served.proc.pid) as flood, httpx.Client(base_url=base, timeout=120) as http:
        for k in range(60):  # 60 sessions of 2.4 MB of tracks each: 144 MB unbounded
            r = http.post(
                "/v1/predict",
                content=session_body(f"flood-{k}"),
                headers={"content-type": "application/json"},
            )
            assert r.status_code == 200, r.text
        again = http.post(
            "/v1/predict",
            content=session_body("flood-59", agents=1, points=1),
            headers={"content-type": "application/json"},
        )
    print(f"\n60 sessions: RSS {flood.before:.0f} -> peak {flood.peak:.0f} MiB")
    assert flood.growth < RSS_GROWTH_MIB
    assert metric(base, "pop_track_store_bytes") <= STORE_BYTES
    assert metric(base, "pop_track_evictions_total") - evicted_before >= 55
    assert again.json()["cache"] == "hit"  # the most recent session was kept


def test_a_tenant_past_its_redis_budget_is_degraded_and_no_other(redis_server, tmp_path) -> None:
    redis_server.client().flushall()
    budget = 64 * 2000  # 2,000 points
    env = {"REDIS_URL": redis_server.url, "POP_REDIS_TENANT_MAX_BYTES": str(budget)}
    with _serve(tmp_path / "serve.log", env) as (_, base):
        _degrades_alone(redis_server, base, budget)


def _degrades_alone(redis_server, base: str, budget: int) -> None:

    def frame(tenant: str, session: str, start: float, points: int) -> dict:
        body = {
            "session_id": session,
            "agents": [
                {"id": f"a{i}", "type": "vehicle", "predict": False, "history": [
                    {"t": start + 0.005 * k, "x": 0.01 * k, "y": float(i)} for k in range(points)]}
                for i in range(10)
            ],
        }  # fmt: skip
        r = httpx.post(f"{base}/v1/predict", json=body, headers={TENANT: tenant}, timeout=60)
        assert r.status_code == 200, r.text
        return r.json()

    assert frame("acme", "car-1", 100.0, 150)["cache"] == "miss"  # 1,500 points held
    refused = frame("acme", "car-1", 100.75, 100)  # 1,000 more would pass 2,000
    assert refused["cache"] == "unavailable"  # answered from the history it carried
    assert frame("acme", "car-2", 100.0, 100)["cache"] == "unavailable"  # per tenant
    assert metric(base, "pop_cache_errors_total", reason="budget") == 2
    # the other tenant's cache works
    assert frame("globex", "car-1", 100.0, 150)["cache"] == "miss"
    assert frame("globex", "car-1", 100.75, 10)["cache"] == "hit"
    # what acme holds in Redis is within its budget: the refused writes wrote nothing
    client = redis_server.client()
    held = sum(client.zcard(k) for k in client.keys("pop:trk:{acme:*"))
    assert held == 1500 and 64 * held <= budget
    # and a request of acme within what is left is served from its cache
    assert frame("acme", "car-1", 100.0, 1)["cache"] == "hit"


# -- refused gRPC calls (issue 31, finding 1) ---------------------------------------------------

PREDICT = "/pop.v1.PredictionService/Predict"
STREAM = "/pop.v1.PredictionService/StreamPredict"
BIG_HISTORY = 200_000  # points of one agent: 11 MiB, under POP_MAX_BODY_BYTES, past POP_MAX_POINTS
OVER_LIMIT = 320_000  # points: 17.5 MiB, past POP_MAX_BODY_BYTES (16 MiB), under the 64 MiB
# that gRPC receives (POP_MAX_MAP_BYTES): refused by the servicer, RESOURCE_EXHAUSTED
# without the fix, 40 refused 11 MiB calls kept 1,150 MiB; with it 25-50 MiB stay: freed
# blocks at the top of gRPC's thread arenas, which malloc_trim cannot give back (glibc trims
# only the main heap's top) and the allocator settings keep (pop/model/predictor.py
# TRIM_ABOVE); MALLOC_ARENA_MAX=1 leaves 9 MiB
REFUSED_GROWTH_MIB = 100


def one_agent_request(points: int) -> bytes:
    """A Predict request of one agent with ``points`` points of all six fields, encoded."""
    history = [pb.Point(t=1.0 + 0.1 * k, x=float(k), y=1.0, heading=0.5, vx=1.0, vy=0.5)
               for k in range(points)]  # fmt: skip
    request = pb.PredictRequest(agents=[pb.Agent(id="a", type="vehicle", history=history)])
    return request.SerializeToString()


def test_refused_big_grpc_calls_give_their_memory_back(tmp_path) -> None:
    """Refused calls free their request and what was parsed from it: before, each abort
    left a reference cycle (gRPC's call state holds the abort, whose traceback holds the
    frames that hold the call's context and request) that only a full collection frees,
    rare after ``gc.freeze()``; and glibc kept what a refused request had taken."""
    with ServeProcess(tmp_path / "serve.log") as served:
        served.wait_ready()
        pid = served.proc.pid
        options = [("grpc.max_send_message_length", 64 << 20)]
        with grpc.insecure_channel(served.grpc_target, options=options) as channel:
            call = channel.unary_unary(PREDICT)  # bytes in, bytes out

            def refused(body: bytes, times: int) -> set[grpc.StatusCode]:
                codes = set()
                for _ in range(times):
                    with pytest.raises(grpc.RpcError) as e:
                        call(body, timeout=60)
                    codes.add(e.value.code())
                return codes

            cases = [
                (one_agent_request(BIG_HISTORY), 40, grpc.StatusCode.INVALID_ARGUMENT),
                (one_agent_request(OVER_LIMIT), 25, grpc.StatusCode.RESOURCE_EXHAUSTED),
            ]
            for body, times, code in cases:
                assert refused(body, 2) == {code}  # first-use costs of a call this large
                before = rss_mib(pid)
                assert refused(body, times) == {code}
                # what the last call freed goes back once its task has ended
                settled = wait_until(lambda: rss_mib(pid) - before < REFUSED_GROWTH_MIB)  # noqa: B023
                print(f"\n{times} x {len(body) >> 20} MiB refused {code.name}: RSS "
                      f"{before:.0f} -> {rss_mib(pid):.0f} MiB")  # fmt: skip
                assert settled, f"RSS {before:.0f} -> {rss_mib(pid):.0f} MiB"
        assert "Traceback" not in served.log(), served.log()


def _alive_aborts() -> int:
    return sum(isinstance(o, grpc.aio.AbortError) for o in gc.get_objects())


def _alive_service_frames() -> int:
    """Frames of the service's code kept after they ended (each holds its call's locals)."""
    return sum(
        isinstance(o, types.FrameType) and "/pop/service/" in o.f_code.co_filename
        for o in gc.get_objects()
    )


def test_refused_small_grpc_calls_leave_no_garbage_behind(registry) -> None:
    """With the collector off, refused calls of every kind (invalid fields, bytes that are no
    message, a missing key, a stream's bad frame) leave nothing behind that holds their
    frames: refcounting alone frees them. (A stream's own call state is kept by a cycle in
    gRPC's message receiver, refused or not; it no longer holds the service's frames.)"""
    with (
        serve(registry, api_keys="k1=acme") as server,
        grpc.insecure_channel(server.grpc_target) as channel,
    ):
        call = channel.unary_unary(PREDICT)
        stream = channel.stream_stream(STREAM)
        keyed = [("authorization", "Bearer k1")]
        invalid = pb.PredictRequest(agents=[pb.Agent(id="a", type="vehicle")])
        cases = [
            (invalid.SerializeToString(), keyed, grpc.StatusCode.INVALID_ARGUMENT),
            (b"\xff\xff\xff", keyed, grpc.StatusCode.INVALID_ARGUMENT),
            (invalid.SerializeToString(), [], grpc.StatusCode.UNAUTHENTICATED),
        ]
        gc.collect()
        gc.disable()
        try:
            frames = _alive_service_frames()
            for body, metadata, code in cases:
                for _ in range(20):
                    with pytest.raises(grpc.RpcError) as e:
                        call(body, metadata=metadata, timeout=30)
                    assert e.value.code() == code, e.value.details()
            # (gRPC may still hold its last call's state; before, all 60 were kept)
            assert wait_until(lambda: _alive_aborts() <= 1), f"{_alive_aborts()} aborts kept"
            for _ in range(20):  # a frame that is no message ends its stream
                with pytest.raises(grpc.RpcError) as e:
                    list(stream(iter([b"\xff\xff\xff"]), metadata=keyed, timeout=30))
                assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, e.value.details()
            kept = _alive_service_frames
            assert wait_until(lambda: kept() <= frames), f"{kept() - frames} frames kept"
        finally:
            gc.enable()


def test_a_ready_server_has_not_loaded_what_only_the_viewers_upload_needs(bounded) -> None:
    """pyarrow (the AV2 reader's, 55 MiB of a ready server's RSS) is loaded by the viewer's
    AV2 upload when one comes, not at start (issue 31, finding 8; the RSS itself is
    ``bench/memory_bounds.py --floods idle``'s, as it depends on the machine)."""
    served, base = bounded
    assert httpx.get(f"{base}/readyz").status_code == 200
    mapped = Path(f"/proc/{served.proc.pid}/maps").read_text()
    assert "libtorch_cpu" in mapped  # the models are loaded
    assert "pyarrow" not in mapped
