"""The track cache and streaming: Redis round trips per request and the cost per agent, and
the frame rate that one gRPC StreamPredict session with 64 agents sustains with ``pop`` on one
core.

    .venv/bin/python bench/cache_stream.py [--requests 60] [--frames 200] [--core 1]

Starts its own ``redis-server`` on a free port (so its command statistics are this run's
alone) and real ``python -m pop.service.cli`` servers; the streaming server is pinned to one core
with ``taskset``. Each request or frame carries one new point per agent under a session, as a
driving stack streaming at 10 Hz would send it; the map is registered once and named by id.
Round trips count the service's calls to Redis, less the A/B scoreboard's once-a-second
publications (its own metric, shown apart) and new pooled connections' handshakes.
"""

from __future__ import annotations

import argparse
import queue
import statistics
import subprocess
import sys
import time
from pathlib import Path

import grpc
import httpx
import numpy as np
import redis

from pop.v1 import prediction_pb2 as pb
from pop.v1 import prediction_pb2_grpc as pb_grpc

sys.path.insert(0, str(Path(__file__).resolve().parent))
from model_speed import table  # noqa: E402
from scenes import lanes, tracks  # noqa: E402
from servers import ServerProcess, free_port, metric  # noqa: E402

# commands a client sends itself; the ones a Lua script runs inside Redis are data commands
CLIENT_COMMANDS = ("evalsha", "eval", "script", "ping", "hello", "client", "select", "info")
HANDSHAKE = ("hello", "client", "select")  # a new pooled connection's, not a request's


def start_redis() -> tuple[subprocess.Popen, int]:
    port = free_port()
    proc = subprocess.Popen(
        ["redis-server", "--port", str(port), "--bind", "127.0.0.1", "--save", "",
         "--appendonly", "no"],
        stdout=subprocess.DEVNULL,
    )  # fmt: skip
    client = redis.Redis(port=port)
    deadline = time.monotonic() + 10
    while True:
        try:
            client.ping()
            return proc, port
        except redis.ConnectionError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def command_stats(client: redis.Redis) -> dict[str, tuple[int, float]]:
    """command → (calls, total µs)."""
    stats = client.info("commandstats")
    return {k.removeprefix("cmdstat_"): (v["calls"], v["usec"]) for k, v in stats.items()}


def snapshot(client: redis.Redis, server: ServerProcess) -> tuple[dict, float]:
    """Redis's command statistics and, at the same moment, the service's count of A/B
    scoreboard publications (a publication between the two reads would be miscounted)."""
    while True:
        published = metric(server.metrics(), "pop_ab_publications_total", outcome="ok")
        stats = command_stats(client)
        time.sleep(0.05)  # a publication Redis ran just before is counted by then
        if metric(server.metrics(), "pop_ab_publications_total", outcome="ok") == published:
            return stats, published


def _minus(a: tuple[int, float], b: tuple[int, float]) -> tuple[int, float]:
    return a[0] - b[0], a[1] - b[1]


def map_body(num_lanes: int = 100) -> dict:
    return {
        "lanes": [{"id": f"l{i}", "centerline": c.tolist()} for i, c in enumerate(lanes(num_lanes))]
    }


def frame_body(tr: np.ndarray, k: int, session: str, t0: float = 100.0) -> dict:
    """Frame ``k``: one point per agent, the k-th of its track."""
    return {
        "model": "pop",
        "session_id": session,
        "timestamp": round(t0 + k * 0.1, 3),
        "map_id": "bench",
        "agents": [
            {"id": f"a{i}", "type": "vehicle",
             "history": [{"t": round(t0 + k * 0.1, 3), "x": float(tr[i, k, 1]),
                          "y": float(tr[i, k, 2]), "heading": 0.0, "vx": float(tr[i, k, 4]),
                          "vy": 0.0}]}
            for i in range(len(tr))
        ],
    }  # fmt: skip


def cache_cost(requests: int, agent_counts: list[int]) -> None:
    proc, port = start_redis()
    client = redis.Redis(port=port, decode_responses=True)
    rows = []
    try:
        with ServerProcess(redis_url=f"redis://127.0.0.1:{port}/0") as server:
            http = httpx.Client(base_url=server.url, timeout=30)
            assert http.put("/v1/maps/bench", json=map_body()).status_code == 201
            for n in agent_counts:
                tr = tracks(n, requests + 10, seed=n)
                for k in range(5):  # warm-up (and the script load)
                    http.post("/v1/predict", json=frame_body(tr, k, f"warm-{n}"))
                # and the A/B scoreboard's first publication, which loads its own script
                # (NOSCRIPT, then again) and may open a second connection
                time.sleep(1.5)
                before, published = snapshot(client, server)
                times = []
                for k in range(requests):
                    started = time.perf_counter()
                    r = http.post("/v1/predict", json=frame_body(tr, k, f"s-{n}"))
                    times.append(time.perf_counter() - started)
                    assert r.status_code == 200 and r.json()["cache"] in ("hit", "miss"), r.text
                after, published_after = snapshot(client, server)
                published = published_after - published
                delta = {c: _minus(after[c], before.get(c, (0, 0))) for c in after}
                # the A/B scoreboard's publications (once a second, pop/service/request/ab.py) are
                # script calls of no request: counted apart
                sent = {c: delta.get(c, (0, 0))[0] for c in CLIENT_COMMANDS if c != "info"}
                handshakes = sum(sent[c] for c in HANDSHAKE)
                trips = sum(sent.values()) - handshakes - published
                script_us = sum(delta.get(c, (0, 0))[1] for c in ("evalsha", "eval"))
                inner = sum(v[0] for c, v in delta.items() if c not in CLIENT_COMMANDS)
                rows.append([
                    n, f"{trips / requests:.2f}", f"{published:.0f}", handshakes,
                    f"{inner / requests:.1f}",
                    f"{script_us / requests:.0f}", f"{script_us / requests / n:.1f}",
                    f"{statistics.median(times) * 1000:.1f}",
                ])  # fmt: skip
    finally:
        proc.terminate()
        proc.wait(10)
    print(f"\nTrack cache (Redis), {requests} session requests each, one new point per agent\n")
    header = ["agents", "Redis round trips / request", "scoreboard publications (run)",
              "connection handshakes (run)",
              "commands inside the scripts / request",
              "Redis time / request (µs)", "per agent (µs)", "HTTP p50 (ms)"]  # fmt: skip
    print(table(header, rows))


def stream_rate(frames: int, agents: int, core: str, paced_s: float) -> None:
    warm = 60  # the session's history fills up to the 50-step window first
    tr = tracks(agents, warm + frames + int(paced_s * 10) + 1, seed=7)
    with ServerProcess(cpus=core, pop_torch_threads=1) as server:
        channel = grpc.insecure_channel(server.grpc_target)
        stub = pb_grpc.PredictionServiceStub(channel)
        from service_speed import message

        lanes_msg = message({"agents": [], "map": map_body()}).map
        stub.PutMap(pb.PutMapRequest(map_id="bench", map=lanes_msg))

        outbox: queue.Queue = queue.Queue()

        def frames_out():
            while (item := outbox.get()) is not None:
                yield item

        results = stub.StreamPredict(frames_out())
        times, server_ms = [], []
        for k in range(warm + frames):
            body = frame_body(tr, k, "stream")
            msg = pb.StreamFrame(sequence=k, request=message(body))
            started = time.perf_counter()
            outbox.put(msg)
            result = next(results)
            assert result.WhichOneof("outcome") == "response", result
            if k >= warm:
                times.append(time.perf_counter() - started)
                server_ms.append(result.server_ms)
        # paced at 10 Hz for paced_s: does every frame come back before the next is due?
        late, paced = 0, []
        start_k = warm + frames
        next_due = time.perf_counter()
        for k in range(start_k, start_k + int(paced_s * 10)):
            next_due += 0.1
            msg = pb.StreamFrame(sequence=k, request=message(frame_body(tr, k, "stream")))
            started = time.perf_counter()
            outbox.put(msg)
            next(results)
            paced.append(time.perf_counter() - started)
            late += time.perf_counter() > next_due
            time.sleep(max(0.0, next_due - time.perf_counter()))
        outbox.put(None)
        channel.close()
    fps = 1 / statistics.median(times)
    print(f"\nStreamPredict, one session, {agents} agents, pop, server pinned to core {core}\n")
    print(table(
        ["frames", "round trip p50 (ms)", "p99 (ms)", "server_ms p50", "max sustained fps",
         "headroom at 10 Hz", f"late frames at 10 Hz ({paced_s:g} s)"],
        [[frames, f"{statistics.median(times) * 1000:.1f}",
          f"{np.percentile(times, 99) * 1000:.1f}",
          f"{statistics.median(server_ms):.1f}", f"{fps:.1f}", f"{fps / 10:.1f}×",
          f"{late} / {len(paced)}"]],
    ))  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=60)
    parser.add_argument("--agents", type=int, nargs="+", default=[8, 32, 128])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--stream-agents", type=int, default=64)
    parser.add_argument("--core", default="1", help="the core the streaming server runs on")
    parser.add_argument("--paced-seconds", type=float, default=10.0)
    args = parser.parse_args()
    cache_cost(args.requests, args.agents)
    stream_rate(args.frames, args.stream_agents, args.core, args.paced_seconds)


if __name__ == "__main__":
    main()
