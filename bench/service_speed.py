"""Service speed: end-to-end latency of the standard scene over HTTP and gRPC against the bare
``Predictor`` on the same input (same run, interleaved), and throughput against concurrency
with batching on and off.

    .venv/bin/python bench/service_speed.py [--requests 200] [--seconds 3] [--repeats 3]

Servers are real ``python -m pop.service.cli`` subprocesses on loopback (bench/servers.py).
Clients send pre-encoded requests (JSON bytes, a built protobuf message) and read the answer
without decoding it, so the client's own cost stays small next to the server's.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import threading
import time
from pathlib import Path

import grpc
import httpx
import numpy as np

from pop.v1 import prediction_pb2 as pb
from pop.v1 import prediction_pb2_grpc as pb_grpc

sys.path.insert(0, str(Path(__file__).resolve().parent))
from model_speed import table  # noqa: E402
from scenes import request, scene, targets  # noqa: E402
from servers import ServerProcess  # noqa: E402

from pop.model.predictor import NeuralPredictor  # noqa: E402


def message(body: dict) -> pb.PredictRequest:
    """A ``/v1/predict`` body as the gRPC message."""

    def flat(points: list) -> list[float]:
        return [float(c) for xy in points for c in xy]

    fields = {k: body[k] for k in ("model", "session_id", "timestamp") if k in body}
    if "map" in body:
        fields["map"] = pb.Map(
            lanes=[pb.Lane(id=lane["id"], centerline=flat(lane["centerline"]))
                   for lane in body["map"]["lanes"]]
        )  # fmt: skip
    agents = [
        pb.Agent(id=a["id"], type=a["type"], history=[pb.Point(**p) for p in a["history"]])
        for a in body["agents"]
    ]
    return pb.PredictRequest(agents=agents, **fields)


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) * 1000


class Clients:
    """One HTTP client and one gRPC stub per thread, against one server."""

    def __init__(self, server: ServerProcess) -> None:
        self.server = server
        self.local = threading.local()
        # answers for a thousand agents are ~6 MB, past gRPC's default 4 MB
        limit = ("grpc.max_receive_message_length", 64 << 20)
        self.channel = grpc.insecure_channel(server.grpc_target, options=[limit])
        self.stub = pb_grpc.PredictionServiceStub(self.channel)

    def http(self, content: bytes) -> None:
        client = getattr(self.local, "http", None)
        if client is None:
            client = self.local.http = httpx.Client(base_url=self.server.url, timeout=60)
        r = client.post(
            "/v1/predict", content=content, headers={"content-type": "application/json"}
        )
        assert r.status_code == 200, r.text[:300]

    def grpc(self, msg: pb.PredictRequest) -> None:
        self.stub.Predict(msg, timeout=60)


def latency(requests: int) -> None:
    body = request()
    content = json.dumps(body).encode()
    msg = message(body)
    s = scene()
    t = targets(s)
    bare = NeuralPredictor.from_checkpoint("pop", threads=1)
    with ServerProcess() as server:
        clients = Clients(server)
        runs: dict[str, list[float]] = {"bare Predictor": [], "HTTP": [], "gRPC": []}
        calls = {
            "bare Predictor": lambda: bare.predict([s], [t]),
            "HTTP": lambda: clients.http(content),
            "gRPC": lambda: clients.grpc(msg),
        }
        for _ in range(10):  # warm-up
            for call in calls.values():
                call()
        for _ in range(requests):  # interleaved, so that load from others hits all alike
            for name, call in calls.items():
                started = time.perf_counter()
                call()
                runs[name].append(time.perf_counter() - started)
        text = server.metrics()
    base = statistics.median(runs["bare Predictor"])
    rows = [
        [name, f"{pct(v, 50):.2f}", f"{pct(v, 99):.2f}", f"{statistics.median(v) / base:.2f}"]
        for name, v in runs.items()
    ]
    print(f"\nStandard scene (32 agents × 50 steps, 100 lanes, pop), {requests} requests each\n")
    print(table(["path", "p50 (ms)", "p99 (ms)", "p50 / bare p50"], rows))
    print(f"\nrequest sizes: JSON {len(content) / 1024:.0f} KiB, protobuf "
          f"{msg.ByteSize() / 1024:.0f} KiB")  # fmt: skip
    _server_split(text)


def _server_split(text: str) -> None:
    from servers import metric

    n = metric(text, "pop_batch_compute_duration_seconds_count", model="pop")
    compute = metric(text, "pop_batch_compute_duration_seconds_sum", model="pop") / max(n, 1)
    q = metric(text, "pop_queue_duration_seconds_count", model="pop")
    queue = metric(text, "pop_queue_duration_seconds_sum", model="pop") / max(q, 1)
    print(f"server metrics: mean compute {compute * 1000:.2f} ms per forward pass, "
          f"mean queue {queue * 1000:.3f} ms per request")  # fmt: skip


def load(server: ServerProcess, clients: int, seconds: float, msg: pb.PredictRequest):
    c = Clients(server)
    stop = time.perf_counter() + seconds
    times: list[list[float]] = [[] for _ in range(clients)]

    def client(i: int) -> None:
        while time.perf_counter() < stop:
            started = time.perf_counter()
            c.grpc(msg)
            times[i].append(time.perf_counter() - started)

    for _ in range(3):
        c.grpc(msg)
    threads = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
    started = time.perf_counter()
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    elapsed = time.perf_counter() - started
    flat = [x for ts in times for x in ts]
    c.channel.close()
    return len(flat) / elapsed, pct(flat, 50), pct(flat, 99)


def throughput(seconds: float, concurrency: list[int], delays: list[float], repeats: int) -> None:
    """Every configuration's server runs at once (an idle one costs nothing) and the points
    are measured in turn, ``repeats`` times: load from other users of the machine then hits
    every configuration alike, and the medians are compared."""
    msg = message(request())
    configs = [("off (batch 1)", 1, 0.0)] + [
        (f"on (batch 16, delay {d:g} ms)", 16, d) for d in delays
    ]
    servers = [
        ServerProcess(pop_max_batch_size=size, pop_max_queue_delay_ms=delay)
        for _, size, delay in configs
    ]
    results: dict[tuple[str, int], list[tuple[float, float, float]]] = {}
    try:
        for server in servers:
            server.__enter__()
        for _ in range(repeats):
            for n in concurrency:
                for (label, _, _), server in zip(configs, servers, strict=True):
                    results.setdefault((label, n), []).append(load(server, n, seconds, msg))
        from servers import metric

        for (label, _, _), server in zip(configs, servers, strict=True):
            text = server.metrics()
            count = metric(text, "pop_batch_size_count", model="pop")
            mean = metric(text, "pop_batch_size_sum", model="pop") / max(count, 1)
            print(f"  {label}: mean batch size over the run {mean:.2f}", flush=True)
    finally:
        for server in servers:
            server.__exit__()
    rows = []
    for n in concurrency:
        off = statistics.median(r[0] for r in results[(configs[0][0], n)])
        for label, _, _ in configs:
            rps, p50, p99 = (statistics.median(r[i] for r in results[(label, n)]) for i in range(3))
            rows.append([n, label, f"{rps:.1f}", f"{rps / off:.2f}×", f"{p50:.1f}",
                         f"{p99:.1f}"])  # fmt: skip
    print(f"\nThroughput, standard scene over gRPC Predict: medians of {repeats} runs of "
          f"{seconds:g} s per point\n")  # fmt: skip
    print(table(["clients", "batching", "req/s", "vs off", "p50 (ms)", "p99 (ms)"], rows))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=200)
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--concurrency", type=int, nargs="+", default=[1, 4, 16, 64])
    parser.add_argument("--delays", type=float, nargs="+", default=[0.0, 2.0, 5.0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--skip-latency", action="store_true")
    parser.add_argument("--skip-throughput", action="store_true")
    args = parser.parse_args()
    if not args.skip_latency:
        latency(args.requests)
    if not args.skip_throughput:
        throughput(args.seconds, args.concurrency, args.delays, args.repeats)


if __name__ == "__main__":
    main()
