"""Faults beyond tests/service/test_redis_outage.py, on the real parts: a Redis unreachable
when the server starts, killed (SIGKILL) in the middle of a gRPC stream and restarted empty,
frozen (SIGSTOP) under a stream and thawed with its data; a model file missing at start;
SIGTERM while an HTTP request is in flight. The service keeps answering (flagged
``cache: unavailable`` and counted in metrics), reconnects by itself, never answers 5xx, and
what it answers after a fault is exactly what the cache then holds (no mixed history)."""

from __future__ import annotations

import os
import queue
import shutil
import signal
import socket
import time
from collections.abc import Iterator
from urllib.parse import quote

import grpc
import numpy as np
import pytest

from pop.service.state.tracks import decode_points
from pop.v1 import prediction_pb2 as pb
from pop.v1 import prediction_pb2_grpc as pb_grpc
from tests.helpers.processes import (
    LiveServer,
    RedisProcess,
    ServeProcess,
    free_port,
    serve,
    start_redis,
    wait_until,
)

RETRY_S = 0.3


def point(t: float) -> dict:
    return {"t": round(t, 6), "x": 10.0 * t, "y": 0.5 * t, "vx": 10.0, "vy": 0.5}


def body(t: float, session: str) -> dict:
    return {
        "session_id": session,
        "agents": [{"id": "1", "type": "vehicle", "history": [point(t)]}],
    }


def no_5xx(server: LiveServer) -> None:
    for status in ("500", "502", "503", "504"):
        assert server.metric("pop_requests_total", status=status) == 0, status
    assert server.metric("pop_grpc_requests_total", code="INTERNAL") == 0
    assert server.metric("pop_grpc_requests_total", code="UNKNOWN") == 0


def test_redis_unreachable_at_start_then_up_without_a_restart(registry) -> None:
    port = free_port()  # nothing listens here yet
    with serve(registry, redis_url=f"redis://127.0.0.1:{port}/0", redis_retry_s=RETRY_S) as server:
        ready = server.http.get("/readyz")
        assert ready.status_code == 200 and ready.json()["track_store"]["reachable"] is False
        first = server.predict(body(0.0, "cold"))
        assert first["cache"] == "unavailable" and first["predictions"]
        assert server.metric("pop_cache_errors_total", reason="connection") >= 1

        redis = RedisProcess(port)
        redis.start()
        try:
            time.sleep(RETRY_S + 0.1)
            assert server.predict(body(0.1, "cold"))["cache"] == "miss"
            again = server.predict(body(0.2, "cold"))
            assert again["cache"] == "hit" and again["predictions"][0]["history_steps"] == 2
            assert server.http.get("/readyz").json()["track_store"]["reachable"] is True
            no_5xx(server)
        finally:
            redis.stop()


class Stream:
    """One open StreamPredict: send a frame, get its result, frame by frame."""

    def __init__(self, stub: pb_grpc.PredictionServiceStub, session: str) -> None:
        self.session = session
        self._frames: queue.Queue[pb.StreamFrame | None] = queue.Queue()
        self._results = stub.StreamPredict(iter(self._frames.get, None), timeout=120)
        self._sequence = 0

    def send(self, t: float) -> pb.StreamResult:
        self._sequence += 1
        request = pb.PredictRequest(
            session_id=self.session,
            timestamp=round(t, 6),
            agents=[pb.Agent(id="1", type="vehicle", history=[pb.Point(**point(t))])],
        )
        self._frames.put(pb.StreamFrame(sequence=self._sequence, request=request))
        result = next(self._results)
        assert result.sequence == self._sequence
        assert result.WhichOneof("outcome") == "response", result.error
        return result

    def close(self) -> None:
        self._frames.put(None)
        assert list(self._results) == []


@pytest.fixture
def redis() -> Iterator[RedisProcess]:
    proc = start_redis()
    yield proc
    if proc._proc is not None:
        os.kill(proc._proc.pid, signal.SIGCONT)  # a test that froze it may have failed
    proc.stop()


def test_redis_killed_mid_stream_and_restarted_empty(registry, redis) -> None:
    with (
        serve(registry, redis_url=redis.url, redis_retry_s=RETRY_S) as server,
        grpc.insecure_channel(server.grpc_target) as channel,
    ):
        stream = Stream(pb_grpc.PredictionServiceStub(channel), "killed")
        steps = [stream.send(0.1 * k).response for k in range(4)]
        assert [r.cache for r in steps] == ["miss", "hit", "hit", "hit"]
        assert steps[-1].predictions[0].history_steps == 4

        redis._proc.kill()  # SIGKILL: no goodbye to the clients
        redis._proc.wait()
        redis._proc = None
        down = stream.send(0.4).response
        assert down.cache == "unavailable" and down.predictions[0].history_steps == 1
        assert stream.send(0.5).response.cache == "unavailable"  # backing off
        assert server.metric("pop_cache_errors_total", reason="connection") >= 1
        assert server.metric("pop_cache_lookups_total", result="unavailable") == 2

        redis.start()  # the same port, empty
        time.sleep(RETRY_S + 0.1)
        back = stream.send(0.6).response
        # only the new point: nothing of before the kill, nothing of the outage
        assert back.cache == "miss" and back.predictions[0].history_steps == 1
        again = stream.send(0.7).response
        assert again.cache == "hit" and again.predictions[0].history_steps == 2
        stream.close()
        assert server.metric("pop_grpc_frames_total", outcome="error") == 0
        no_5xx(server)


def stored_points(redis: RedisProcess, session: str, agent: str = "1") -> np.ndarray:
    key = f"pop:trk:{{{quote('default', safe='')}:{quote(session, safe='')}}}:{agent}"
    return decode_points(" ".join(redis.client().zrange(key, 0, -1)))[:, :3]


def test_a_frozen_redis_times_out_and_the_thawed_history_is_what_it_holds(registry, redis):
    sid = "frozen"
    with (
        serve(registry, redis_url=redis.url, redis_timeout_s=0.2, redis_retry_s=RETRY_S) as server,
        grpc.insecure_channel(server.grpc_target) as channel,
    ):
        stream = Stream(pb_grpc.PredictionServiceStub(channel), sid)
        assert [stream.send(0.1 * k).response.cache for k in range(5)][-1] == "hit"

        os.kill(redis._proc.pid, signal.SIGSTOP)  # the process hangs: no reply, no error
        try:
            stalled = stream.send(0.5).response
            assert stalled.cache == "unavailable" and stalled.predictions[0].history_steps == 1
            assert stream.send(0.6).response.cache == "unavailable"
            assert server.metric("pop_cache_errors_total", reason="timeout") >= 1
        finally:
            os.kill(redis._proc.pid, signal.SIGCONT)
        time.sleep(RETRY_S + 0.1)
        thawed = stream.send(0.8).response
        assert thawed.cache == "hit"
        stream.close()

        # the cache now holds the points before the freeze, the new one, and perhaps the
        # frame whose write Redis ran after thawing: in time order, each once
        held = stored_points(redis, sid)
        times = held[:, 0].round(6).tolist()
        assert times == sorted(set(times)) and {0.0, 0.4, 0.8} <= set(times)
        assert set(times) <= {0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.8}
        # and the answer is exactly the stateless answer on those points
        stateless = server.predict(
            {
                "timestamp": 0.8,
                "agents": [{"id": "1", "type": "vehicle", "history": [point(t) for t in times]}],
            }
        )
        [expected] = stateless["predictions"]
        [got] = thawed.predictions
        assert got.history_steps == expected["history_steps"]
        np.testing.assert_allclose(
            np.reshape(got.modes[0].trajectory, (-1, 2)),
            expected["modes"][0]["trajectory"],
            atol=1e-4,
        )
        no_5xx(server)


def test_the_viewers_session_view_degrades_while_redis_is_frozen_or_gone(registry, redis):
    """Issue 20, finding 3: GET /ui/api/sessions/{id} answered 500 (with a traceback, and a
    reset keep-alive connection) whenever the track store did not answer."""
    sid = "viewed"
    with serve(registry, redis_url=redis.url, redis_timeout_s=0.2, redis_retry_s=RETRY_S) as server:
        for k in range(3):
            server.predict(body(0.1 * k, sid))
        view = server.http.get(f"/ui/api/sessions/{sid}")
        assert view.status_code == 200 and view.json()["cache"] == "hit"
        assert len(view.json()["agents"]) == 1
        errors_before = server.metric("pop_cache_errors_total", reason="timeout")

        os.kill(redis._proc.pid, signal.SIGSTOP)
        try:
            frozen = server.http.get(f"/ui/api/sessions/{sid}")
            assert frozen.status_code == 200, frozen.text
            assert frozen.json()["cache"] == "unavailable" and frozen.json()["agents"] == []
            # the same keep-alive connection serves the next request
            assert server.http.get("/livez").status_code == 200
            assert server.metric("pop_cache_errors_total", reason="timeout") > errors_before
        finally:
            os.kill(redis._proc.pid, signal.SIGCONT)

        redis.stop()  # gone: connection refused, then the retry back-off
        for _ in range(3):
            gone = server.http.get(f"/ui/api/sessions/{sid}")
            assert gone.status_code == 200 and gone.json()["cache"] == "unavailable"
        no_5xx(server)


def test_a_missing_model_file_keeps_the_service_unready_and_names_it(checkpoint_dir, tmp_path):
    from pop.model.checkpoint import shipped_checkpoint
    from pop.service.assembly import assemble
    from pop.service.ops.settings import Settings

    for suffix in (".pt", ".json"):
        shutil.copy(shipped_checkpoint("hivt").with_suffix(suffix), tmp_path)
    shutil.copy(shipped_checkpoint("pop").with_suffix(".json"), tmp_path)  # no pop.pt
    with LiveServer(assemble(Settings(checkpoint_dir=tmp_path)), wait_ready=False) as server:
        assert wait_until(lambda: server.http.get("/readyz").json()["status"] != "loading", 60)
        ready = server.http.get("/readyz")
        assert ready.status_code == 503 and ready.json()["status"] == "failed"
        error = ready.json()["models"]["pop"]["error"]
        # the file by its name, not the serving machine's directory
        assert error == "checkpoint pop.pt: checkpoint file not found"
        assert str(tmp_path) not in ready.text
        models = {m["name"]: m for m in server.http.get("/v1/models").json()["models"]}
        assert models["pop"]["error"] == error and models["hivt"]["ready"]


def test_sigterm_lets_an_http_request_in_flight_finish(tmp_path) -> None:
    with ServeProcess(tmp_path / "serve.log") as served:
        proc, port = served.proc, served.port
        served.wait_ready(90)
        import json

        payload = json.dumps(
            {
                "agents": [
                    {"id": "a", "type": "vehicle", "history": [point(0.1 * k) for k in range(20)]}
                ]
            }
        ).encode()
        head = (
            f"POST /v1/predict HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            f"Content-Length: {len(payload)}\r\nConnection: close\r\n\r\n"
        ).encode()
        with socket.create_connection(("127.0.0.1", port), timeout=30) as s:
            s.sendall(head + payload[: len(payload) // 2])  # the request is in flight
            time.sleep(0.3)
            proc.send_signal(signal.SIGTERM)
            time.sleep(0.5)  # the server is draining now, the client still sending
            s.sendall(payload[len(payload) // 2 :])
            answer = b""
            while chunk := s.recv(65536):
                answer += chunk
        status_line, _, rest = answer.partition(b"\r\n")
        assert status_line.startswith(b"HTTP/1.1 200"), answer[:300]
        assert b'"predictions"' in rest
        # uvicorn re-raises the signal once it has shut down cleanly: -SIGTERM, or 0
        assert proc.wait(30) in (0, -signal.SIGTERM)
        assert "Application shutdown complete" in served.log()
