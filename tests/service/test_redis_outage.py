"""Redis stopped, stalled and restarted under a running server (the test's own redis-server):
requests are answered from the history they carry, with "cache": "unavailable" and a
metric, never a 500, and the service reconnects by itself."""

from __future__ import annotations

import threading
import time

from tests.helpers.processes import serve, start_redis

RETRY_S = 0.3


def body(t: float, session: str = "outage") -> dict:
    point = {"t": t, "x": 10.0 * t, "y": 0.0, "vx": 10.0, "vy": 0.0}
    return {"session_id": session, "agents": [{"id": "1", "type": "vehicle", "history": [point]}]}


def test_redis_down_degrades_and_recovers(registry) -> None:
    redis = start_redis()
    try:
        with serve(registry, redis_url=redis.url, redis_retry_s=RETRY_S) as server:
            steps = [server.predict(body(0.1 * k)) for k in range(3)]
            assert [r["cache"] for r in steps] == ["miss", "hit", "hit"]
            assert steps[-1]["predictions"][0]["history_steps"] == 3

            redis.stop()
            down = server.predict(body(0.3))
            assert down["cache"] == "unavailable"
            assert down["predictions"][0]["history_steps"] == 1  # only what it carried
            assert server.predict(body(0.4))["cache"] == "unavailable"  # backing off
            assert server.metric("pop_cache_errors_total", reason="connection") >= 1
            assert server.metric("pop_cache_lookups_total", result="unavailable") == 2
            ready = server.http.get("/readyz")
            assert ready.status_code == 200  # a degraded cache never makes the service unready
            assert ready.json()["track_store"]["reachable"] is False

            redis.start()  # same port, empty (no persistence)
            time.sleep(RETRY_S + 0.1)
            back = server.predict(body(0.5))
            assert back["cache"] == "miss" and back["predictions"][0]["history_steps"] == 1
            again = server.predict(body(0.6))
            assert again["cache"] == "hit" and again["predictions"][0]["history_steps"] == 2
            assert server.metric("pop_requests_total", status="500") == 0
    finally:
        redis.stop()


def test_a_stalled_redis_times_out_instead_of_holding_the_request(registry) -> None:
    redis = start_redis()
    try:
        with serve(
            registry, redis_url=redis.url, redis_timeout_s=0.2, redis_retry_s=RETRY_S
        ) as server:
            assert server.predict(body(0.0, "stall"))["cache"] == "miss"
            # CLIENT PAUSE holds every client's commands for a second, like a stuck server
            pause = threading.Thread(
                target=lambda: redis.client().execute_command("CLIENT", "PAUSE", 1000, "ALL")
            )
            pause.start()
            pause.join()
            started = time.perf_counter()
            stalled = server.predict(body(0.1, "stall"))
            assert time.perf_counter() - started < 0.8
            assert stalled["cache"] == "unavailable"
            assert server.metric("pop_cache_errors_total", reason="timeout") == 1
            time.sleep(1.0)  # the pause ends, the back-off too
            assert server.predict(body(0.2, "stall"))["cache"] == "hit"
    finally:
        redis.stop()
