"""Micro-batching against real servers on loopback with the real checkpoints: coalesced
requests get the predictions they get unbatched, a full queue refuses at once (HTTP 503 with
``Retry-After``, gRPC RESOURCE_EXHAUSTED, a stream frame's error), and the batch metrics
appear. The worker is held busy by a blocking call (``worker_held``) so that batches form
deterministically."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import grpc
import httpx
import numpy as np
import pytest

from pop.service.inference.batching import Job, MicroBatcher
from pop.service.ops.metrics import STAGES, Metrics
from pop.v1 import prediction_pb2 as pb
from pop.v1 import prediction_pb2_grpc as pb_grpc
from tests.helpers.messages import request_message
from tests.helpers.processes import LiveServer, serve, wait_queued, worker_held
from tests.helpers.scenes import av2_agents, av2_map


def bodies(scene, n: int) -> list[dict]:
    """n different requests over the AV2 scene: histories ending at different steps."""
    out = []
    for i in range(n):
        end = 50 - 3 * i
        agents = av2_agents(scene, range(max(0, end - 20 + i), end), set(scene.agents.ids))
        out.append({"model": "pop", "agents": agents, "map_id": "av2"})
    return out


def arrays(response: dict) -> tuple[list[str], np.ndarray, np.ndarray]:
    ids = [p["agent_id"] for p in response["predictions"]]
    traj = np.array([[m["trajectory"] for m in p["modes"]] for p in response["predictions"]])
    prob = np.array([[m["probability"] for m in p["modes"]] for p in response["predictions"]])
    return ids, traj, prob


@pytest.fixture(scope="module")
def batched(registry, av2_scene) -> Iterator[LiveServer]:
    with serve(registry, max_batch_size=16, max_queue=6) as server:
        assert server.http.put("/v1/maps/av2", json=av2_map(av2_scene)).status_code == 201
        yield server


@pytest.fixture(scope="module")
def unbatched(registry, av2_scene) -> Iterator[LiveServer]:
    with serve(registry, max_batch_size=1) as server:
        assert server.http.put("/v1/maps/av2", json=av2_map(av2_scene)).status_code == 201
        yield server


def test_coalesced_requests_get_their_unbatched_predictions(batched, unbatched, av2_scene):
    requests = bodies(av2_scene, 6)
    expected = [unbatched.predict(body) for body in requests]
    sizes_before = batched.metric("pop_batch_size_sum", model="pop")
    batches_before = batched.metric("pop_batch_size_count", model="pop")
    with ThreadPoolExecutor(len(requests)) as pool:
        with worker_held(batched):
            futures = [pool.submit(batched.predict, body) for body in requests]
            wait_queued(batched, len(requests))
        got = [f.result(30) for f in futures]
    # all six went through one forward pass
    assert batched.metric("pop_batch_size_count", model="pop") - batches_before == 1
    assert batched.metric("pop_batch_size_sum", model="pop") - sizes_before == len(requests)
    for g, e in zip(got, expected, strict=True):
        ids, traj, prob = arrays(g)
        e_ids, e_traj, e_prob = arrays(e)
        assert ids == e_ids and len(ids) > 0
        np.testing.assert_allclose(traj, e_traj, atol=2e-3)
        np.testing.assert_allclose(prob, e_prob, atol=1e-5)
        assert g["timestamp"] == e["timestamp"] and g["skipped"] == e["skipped"]

    metrics = batched.http.get("/metrics").text
    for name in (
        "pop_queue_duration_seconds_bucket",
        "pop_batch_compute_duration_seconds_bucket",
        "pop_batch_size_bucket",
        "pop_queue_depth",
        "pop_queue_rejected_total",
    ):
        assert name in metrics, name
    # the six waited behind the blocking call: queue time is counted apart from compute
    assert batched.metric("pop_queue_duration_seconds_count", model="pop") >= len(requests)
    assert batched.metric("pop_batch_compute_duration_seconds_count", model="pop") >= 1


def test_unbatched_serving_runs_one_request_per_forward_pass(unbatched, av2_scene):
    requests = bodies(av2_scene, 3)
    before = unbatched.metric("pop_batch_size_count", model="pop")
    with ThreadPoolExecutor(len(requests)) as pool:
        with worker_held(unbatched):
            futures = [pool.submit(unbatched.predict, body) for body in requests]
            wait_queued(unbatched, len(requests))
        [f.result(30) for f in futures]
    assert unbatched.metric("pop_batch_size_count", model="pop") - before == len(requests)
    assert unbatched.metric("pop_batch_size_sum", model="pop") - before == len(requests)


def test_a_full_queue_refuses_at_once_over_http_and_grpc(batched, av2_scene):
    body = bodies(av2_scene, 1)[0]
    rejected = batched.metric("pop_queue_rejected_total")
    channel = grpc.insecure_channel(batched.grpc_target)
    stub = pb_grpc.PredictionServiceStub(channel)
    with ThreadPoolExecutor(6) as pool, worker_held(batched):
        waiting = [pool.submit(batched.predict, body) for _ in range(6)]  # max_queue=6
        wait_queued(batched, 6)

        started = time.monotonic()
        r = httpx.post(f"{batched.url}/v1/predict", json=body, timeout=10)
        assert r.status_code == 503, r.text
        assert int(r.headers["Retry-After"]) >= 1
        assert r.json()["error"] == "overloaded"
        assert time.monotonic() - started < 2.0  # refused, not queued

        with pytest.raises(grpc.RpcError) as e:
            stub.Predict(request_message(body), timeout=10)
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        trailing = dict(e.value.trailing_metadata())
        assert trailing["pop-error-code"] == "overloaded"

        # a stream frame is refused alone; the stream stays open for the next frame
        frame = {**body, "session_id": "overload", "timestamp": 4.9}
        frames = iter([pb.StreamFrame(sequence=1, request=request_message(frame))])
        [result] = list(stub.StreamPredict(frames, timeout=10))
        assert result.WhichOneof("outcome") == "error", result
        assert result.error.code == "RESOURCE_EXHAUSTED"
    assert all(f.result(30)["predictions"] for f in waiting)  # the queued ones are served
    assert batched.metric("pop_queue_rejected_total") - rejected == 3
    channel.close()


def test_an_idle_worker_dispatches_at_once_and_a_busy_one_coalesces() -> None:
    """The scheduler alone, with a fake model: no wait at low load, one pass for the rest."""

    class Model:
        def __init__(self) -> None:
            self.calls: list[int] = []

        def predict(self, scenes, agents, timings=None, uncertainty=False):
            self.calls.append(len(scenes))
            time.sleep(0.05)
            return [f"p{s}" for s in scenes]

    async def main() -> None:
        model = Model()
        worker = ThreadPoolExecutor(1)
        batcher = MicroBatcher(worker, Metrics(), max_batch_size=4, max_queue_delay_ms=50)

        def job(i: int) -> Job:
            return Job("m", model, lambda: (i, np.array([0])), lambda p: p)

        started = time.perf_counter()
        assert await batcher.submit(job(0)) == "p0"
        assert time.perf_counter() - started < 0.1  # the 50 ms delay did not apply
        results = await asyncio.gather(*(batcher.submit(job(i)) for i in range(1, 8)))
        assert results == [f"p{i}" for i in range(1, 8)]
        assert model.calls[0] == 1 and model.calls[1] == 1  # idle: job 1 went alone
        assert model.calls[2:] == [4, 2]  # the six that queued behind it, at most 4 a pass
        worker.shutdown()

    asyncio.run(main())


def test_every_predict_request_is_timed_per_stage_on_both_transports(unbatched, av2_scene):
    """``pop_stage_duration_seconds{stage,transport}``: one observation per stage and
    answered request, HTTP and gRPC alike; time held behind a busy worker is "queue"."""

    def counts(transport: str) -> dict[str, float]:
        return {
            s: unbatched.metric("pop_stage_duration_seconds_count", stage=s, transport=transport)
            for s in STAGES
        }

    def queued(transport: str) -> float:
        return unbatched.metric(
            "pop_stage_duration_seconds_sum", stage="queue", transport=transport
        )

    [body] = bodies(av2_scene, 1)
    before = {t: counts(t) for t in ("http", "grpc")}
    queue_before = queued("http")
    with ThreadPoolExecutor(1) as pool:
        with worker_held(unbatched):
            answered = pool.submit(unbatched.predict, body)
            wait_queued(unbatched, 1)
            time.sleep(0.05)
        answered.result(30)
    with grpc.insecure_channel(unbatched.grpc_target) as channel:
        pb_grpc.PredictionServiceStub(channel).Predict(request_message(body), timeout=30)
    for transport in ("http", "grpc"):
        after = counts(transport)
        assert {s: after[s] - before[transport][s] for s in STAGES} == dict.fromkeys(STAGES, 1)
    assert queued("http") - queue_before >= 0.05
    assert unbatched.metric("pop_stage_duration_seconds_sum", stage="network", transport="grpc") > 0
