"""The Redis merge script's cost per request size, and one tenant's big session requests
against another tenant's stream (issue 31, finding 2).

    .venv/bin/python bench/cache_script.py [--repeats 3] [--flood-s 15]

Part 1 calls ``RedisTrackStore.merge`` directly against a ``redis-server`` of its own, with
``SLOWLOG`` recording every command: per request shape, the script calls it took, their
summed time inside Redis, the longest one (what every other client of that Redis waits
behind, another tenant's next frame included) and the client's wall time (arguments,
calls, decoding). Part 2 runs ``pop serve`` (``REDIS_URL`` at that Redis, default
``POP_REDIS_TIMEOUT_S`` and ``POP_REDIS_RETRY_S``) while tenant ``big`` keeps two
1,024-agent x 50-point session requests in flight (packed ``track`` columns, no agent
predicted, each request 5 s of new points) and tenant ``small`` streams one frame of two
agents at a time, then counts ``small``'s frames answered ``unavailable`` and the points of
its that Redis holds. For a before/after, run this file from an earlier checkout (copy it
there, ``PYTHONPATH`` at that checkout): the store's API is the same.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import orjson
from redis.exceptions import ResponseError

sys.path.insert(0, str(Path(__file__).resolve().parent))
from model_speed import table  # noqa: E402
from scenes import packed, request, tracks  # noqa: E402
from servers import ServerProcess  # noqa: E402

from pop.service.state.tracks import NO_CUTOFF, RedisTrackStore, TrackUpdate  # noqa: E402
from tests.helpers.processes import RedisProcess, start_redis  # noqa: E402

TENANT_HEADER = "x-tenant"
# (label, agents, points per agent, points held before, of each agent)
SHAPES = [
    ("32 x 50, new", 32, 50, 0),
    ("128 x 50, new", 128, 50, 0),
    ("1,024 x 50, new", 1024, 50, 0),
    ("1,024 x 50, replayed", 1024, 50, 50),
    ("1,024 x 1, stream (50 held)", 1024, 1, 50),
    ("32 x 1,000, new", 32, 1000, 0),
    ("256 x 1, stream (1,000 held)", 256, 1, 1000),
]


def updates(agents: int, points: int, t0: float, step: float = 0.1) -> list[TrackUpdate]:
    tr = tracks(agents, points, seed=agents)
    tr[:, :, 0] = t0 + step * np.arange(points)
    return [TrackUpdate(f"a{i}", 1, tr[i]) for i in range(agents)]


def scripts_run(redis: RedisProcess) -> list[float]:
    """ms of each EVALSHA that SLOWLOG holds since its last reset."""
    ms = []
    for entry in redis.client().slowlog_get(100_000):
        command = entry["command"]  # the command line, its arguments cut short by Redis
        text = command.decode(errors="replace") if isinstance(command, bytes) else command
        if text.upper().startswith("EVALSHA"):
            ms.append(entry["duration"] / 1000)
    return ms


def script_cost(redis: RedisProcess, repeats: int) -> list[list[object]]:
    client = redis.client()
    client.config_set("slowlog-log-slower-than", 0)
    client.config_set("slowlog-max-len", 100_000)
    rows: list[list[object]] = []

    async def main() -> None:
        store = RedisTrackStore(redis.url, 30.0, 0.5, 1000, timeout_s=30.0, retry_s=1.0)
        await store.merge("warm", "warm", updates(1, 1, 0.0), NO_CUTOFF)  # loads the script
        for label, agents, points, held in SHAPES:
            calls, total, longest, wall = [], [], [], []
            for r in range(repeats):
                session = f"{label}-{r}"
                # held points at 10 Hz before t = 0 (1,000 of them 2 ms apart), new ones after
                if held:
                    step = 0.002 if held > 100 else 0.1
                    await store.merge("t", session, updates(agents, held, -held * step, step),
                                      NO_CUTOFF)  # fmt: skip
                start = -held * 0.1 if label.endswith("replayed") else 0.0
                sent = updates(agents, points, start, 0.002 if points > 100 else 0.1)
                client.slowlog_reset()
                started = time.perf_counter()
                await store.merge("t", session, sent, NO_CUTOFF)
                wall.append((time.perf_counter() - started) * 1000)
                ran = scripts_run(redis)
                calls.append(len(ran))
                total.append(sum(ran))
                longest.append(max(ran))
            new = agents * points
            rows.append([
                label, new, statistics.median(calls), f"{statistics.median(total):.1f}",
                f"{statistics.median(longest):.1f}",
                f"{statistics.median(total) * 1000 / new:.1f}", f"{statistics.median(wall):.0f}",
            ])  # fmt: skip
            client.flushall()
            await store.merge("warm", "warm", updates(1, 1, 0.0), NO_CUTOFF)
        await store.close()

    asyncio.run(main())
    return rows


@dataclass
class Flood:
    """What each tenant got during :func:`flood`."""

    big: dict[str, int] = field(default_factory=dict)  # cache status -> big requests
    small: dict[str, int] = field(default_factory=dict)  # cache status -> small frames
    small_points_sent: int = 0
    small_points_held: int = 0  # what Redis holds of them afterwards
    errors: list[str] = field(default_factory=list)


def big_body(session: str, k: int) -> bytes:
    """The k-th request of a big session: 1,024 agents x 50 points, 5 s of new points."""
    body = packed(request(1024, 50, with_map=False, t0=100.0 + 5.0 * k, session_id=session))
    for agent in body["agents"]:
        agent["predict"] = False
    return orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY)


def flood(base_url: str, redis: RedisProcess, seconds: float) -> Flood:
    """Tenant ``big`` with two big session requests in flight for ``seconds``, tenant
    ``small`` streaming a frame of two agents at a time meanwhile (its points 10 ms apart,
    so the 5.4 s window keeps all of them)."""
    out = Flood()
    stop = threading.Event()
    lock = threading.Lock()

    def count(where: dict[str, int], status: str) -> None:
        with lock:
            where[status] = where.get(status, 0) + 1

    def big(session: str) -> None:
        headers = {TENANT_HEADER: "big", "content-type": "application/json"}
        try:
            with httpx.Client(base_url=base_url, timeout=120) as http:
                k = 0
                while not stop.is_set():
                    r = http.post("/v1/predict", content=big_body(session, k), headers=headers)
                    k += 1
                    if r.status_code != 200:
                        out.errors.append(f"big {r.status_code}: {r.text[:200]}")
                        continue
                    count(out.big, r.json()["cache"])
        except Exception as e:  # the caller sees it, not just a thread's traceback
            out.errors.append(f"big: {e!r}")

    senders = [threading.Thread(target=big, args=(f"big-{i}",), daemon=True) for i in range(2)]
    for s in senders:
        s.start()
    time.sleep(1.0)  # both big requests under way
    with httpx.Client(base_url=base_url, timeout=60) as http:
        deadline = time.monotonic() + seconds
        k = 0
        while time.monotonic() < deadline:
            t = round(100.0 + 0.01 * k, 3)
            body = {"session_id": "small", "agents": [
                {"id": f"s{i}", "type": "vehicle", "history": [{"t": t, "x": t, "y": 3.5 * i}]}
                for i in range(2)]}  # fmt: skip
            r = http.post("/v1/predict", json=body, headers={TENANT_HEADER: "small"})
            k += 1
            if r.status_code != 200:
                out.errors.append(f"small {r.status_code}: {r.text[:200]}")
                continue
            count(out.small, r.json()["cache"])
            out.small_points_sent += 2
    stop.set()
    for s in senders:
        s.join(180)
    client = redis.client()
    for _ in range(600):  # a script still running (BUSY, past 5 s before the split) ends first
        try:
            keys = client.keys("pop:trk:{small:*")
            break
        except ResponseError:
            time.sleep(0.1)
    out.small_points_held = sum(client.zcard(key) for key in keys)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--flood-s", type=float, default=15.0, help="0: no flood")
    args = parser.parse_args()
    redis = start_redis()
    try:
        rows = script_cost(redis, args.repeats)
        print(f"\nThe merge script per request (median of {args.repeats})\n")
        print(table(["request (agents x points)", "new points", "script calls",
                     "script ms (sum)", "longest call ms", "µs per new point",
                     "client wall ms"], rows))  # fmt: skip
        if args.flood_s > 0:
            redis.client().flushall()
            with ServerProcess(redis_url=redis.url, pop_tenant_header=TENANT_HEADER) as server:
                result = flood(server.url, redis, args.flood_s)
            print(f"\nTwo big session requests in flight for {args.flood_s:g} s, beside a "
                  "stream of another tenant\n")  # fmt: skip
            print(table(
                ["tenant", "answers by cache status", "points sent", "points Redis holds"],
                [["big (1,024 x 50 each)", result.big, "", ""],
                 ["small (2 agents a frame)", result.small, result.small_points_sent,
                  result.small_points_held]],
            ))  # fmt: skip
            for error in result.errors[:5]:
                print("error:", error)
    finally:
        redis.stop()


if __name__ == "__main__":
    main()
