"""SIGTERM against a real ``pop serve`` process: the drain of ``pop/service/process.py``.

Every call the server began (admitted) finishes, whatever the mix of transports and however
much work waits in the shared inference batcher; every call it had not begun is told to go
elsewhere in a way the SDK retries (HTTP 503 with ``Retry-After``, gRPC UNAVAILABLE before any
header, so gRPC's retry policy may send it again); none ends CANCELLED or cut off. While it
drains, ``/readyz`` and the gRPC health service say it is not serving.
"""

from __future__ import annotations

import json
import signal
import socket
import sys
import threading
from dataclasses import dataclass

import grpc
import httpx
from grpc_health.v1 import health_pb2, health_pb2_grpc

from pop.client import Agent, GrpcPredictionClient, Point, PredictionClient, Unavailable
from pop.client.http import RetryPolicy
from pop.v1 import prediction_pb2 as pb
from pop.v1 import prediction_pb2_grpc as pb_grpc
from tests.helpers.messages import burst_body, request_message
from tests.helpers.paths import REPO
from tests.helpers.processes import ServeProcess, wait_until

NOT_SERVING = health_pb2.HealthCheckResponse.NOT_SERVING
SERVING = health_pb2.HealthCheckResponse.SERVING
DRAINING = "draining"  # the error code of a call refused because the server drains
NO_RETRIES = [("grpc.enable_retries", 0)]  # the server's own answer, not the client's retry


def health(target: str) -> int:
    with grpc.insecure_channel(target) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        return stub.Check(health_pb2.HealthCheckRequest(service=""), timeout=5).status


def readyz(port: int) -> httpx.Response | None:
    try:
        return httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=5)
    except httpx.TransportError:
        return None


def ready(served: ServeProcess) -> bool:
    answer = readyz(served.port)
    if answer is None or answer.status_code != 200:
        return False
    try:
        return health(served.grpc_target) == SERVING
    except grpc.RpcError:
        return False


def metric(port: int, name: str, **labels: str) -> float:
    from prometheus_client.parser import text_string_to_metric_families

    text = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=10).text
    return sum(
        s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
        if s.name == name and all(s.labels.get(k) == v for k, v in labels.items())
    )


@dataclass
class GrpcOutcome:
    code: grpc.StatusCode
    details: str
    began: bool  # the server's x-request-id came back in the initial metadata: it ran
    trailers: dict


def grpc_predict(stub: pb_grpc.PredictionServiceStub, message: pb.PredictRequest) -> GrpcOutcome:
    try:
        _, call = stub.Predict.with_call(message, timeout=60)
    except grpc.RpcError as e:
        assert isinstance(e, grpc.Call)
        began = "x-request-id" in dict(e.initial_metadata() or ())
        trailers = dict(e.trailing_metadata() or ())
        return GrpcOutcome(e.code(), e.details() or "", began, trailers)
    return GrpcOutcome(grpc.StatusCode.OK, "", "x-request-id" in dict(call.initial_metadata()), {})


def assert_sent_elsewhere(outcome: GrpcOutcome) -> None:
    """Refused before it ran, in a way gRPC's retry policy retries: UNAVAILABLE before any
    header was sent (a call that got headers is committed and never retried), with the
    service's error code and a pushback (gRPC's Retry-After)."""
    assert outcome.code == grpc.StatusCode.UNAVAILABLE, outcome
    assert not outcome.began, outcome
    assert outcome.trailers.get("pop-error-code") == DRAINING, outcome
    assert int(outcome.trailers["grpc-retry-pushback-ms"]) > 0, outcome


def test_sigterm_under_a_mixed_burst_loses_no_call(tmp_path) -> None:
    """Issue 20, finding 1: 20 gRPC calls behind 80 HTTP ones, then SIGTERM; before the fix
    most gRPC calls came back CANCELLED (never begun, killed by the gRPC server's shutdown)."""
    body = burst_body()
    raw, message = json.dumps(body).encode(), request_message(body)
    with ServeProcess(tmp_path / "serve.log") as served:
        assert wait_until(lambda: ready(served), 120), served.log()
        http_answers: list[httpx.Response | Exception] = []
        grpc_answers: list[GrpcOutcome] = []
        channel = grpc.insecure_channel(served.grpc_target, options=NO_RETRIES)
        stub = pb_grpc.PredictionServiceStub(channel)
        grpc.channel_ready_future(channel).result(timeout=10)

        def http_call() -> None:
            try:
                answer: httpx.Response | Exception = httpx.post(
                    f"http://127.0.0.1:{served.port}/v1/predict",
                    content=raw,
                    headers={"content-type": "application/json"},
                    timeout=60,
                )
            except httpx.HTTPError as e:
                answer = e
            http_answers.append(answer)

        def grpc_call() -> None:
            grpc_answers.append(grpc_predict(stub, message))

        threads = [threading.Thread(target=http_call) for _ in range(80)]
        threads += [threading.Thread(target=grpc_call) for _ in range(20)]
        for thread in threads:
            thread.start()
        # what the issue did: the signal while the burst is being taken in and run
        threading.Event().wait(0.2)
        served.proc.send_signal(signal.SIGTERM)
        for thread in threads:
            thread.join(60)
        channel.close()
        # uvicorn re-raises the signal once it has shut down cleanly: -SIGTERM, or 0
        assert served.proc.wait(30) in (0, -signal.SIGTERM), served.log()
    assert len(http_answers) == 80 and len(grpc_answers) == 20
    for answer in http_answers:
        assert isinstance(answer, httpx.Response), repr(answer)  # never cut off
        if answer.status_code != 200:
            assert answer.status_code == 503, answer.text
            assert answer.json()["error"] == DRAINING and answer.headers["retry-after"]
    for outcome in grpc_answers:
        if outcome.code != grpc.StatusCode.OK:
            assert_sent_elsewhere(outcome)  # never CANCELLED
    # every call the server began finished
    assert all(o.code == grpc.StatusCode.OK for o in grpc_answers if o.began)
    assert "Application shutdown complete" in served.log()


def test_a_draining_server_is_unready_and_sends_new_calls_elsewhere(tmp_path) -> None:
    """One HTTP request is held in flight (its body half sent) so that the drain lasts; in
    the meantime the server says it is not ready and refuses new calls retryably; the held
    request then finishes and the process exits."""
    body = burst_body(agents=1, points=20)
    payload = json.dumps(body).encode()
    with ServeProcess(tmp_path / "serve.log") as served:
        assert wait_until(lambda: ready(served), 120), served.log()
        head = (
            f"POST /v1/predict HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            f"Content-Length: {len(payload)}\r\n\r\n"
        ).encode()
        with socket.create_connection(("127.0.0.1", served.port), timeout=30) as held:
            held.sendall(head + payload[: len(payload) // 2])
            # the request has begun: the server counts it before the signal
            assert wait_until(
                lambda: metric(served.port, "pop_calls_in_flight", transport="http") == 1
            )
            served.proc.send_signal(signal.SIGTERM)
            assert wait_until(lambda: getattr(readyz(served.port), "status_code", 0) == 503)
            answer = readyz(served.port)
            assert answer is not None and answer.json()["status"] == DRAINING
            assert health(served.grpc_target) == NOT_SERVING

            refused = httpx.post(f"http://127.0.0.1:{served.port}/v1/predict", json=body)
            assert refused.status_code == 503 and refused.json()["error"] == DRAINING
            assert int(refused.headers["retry-after"]) >= 1
            assert refused.headers["connection"] == "close"  # reconnect, to another replica

            with grpc.insecure_channel(served.grpc_target, options=NO_RETRIES) as channel:
                stub = pb_grpc.PredictionServiceStub(channel)
                assert_sent_elsewhere(grpc_predict(stub, request_message(body)))

            # the SDK's clients retry what a draining server refuses (here it refuses again)
            agent = Agent("a0", history=[Point(0.0, 0.0, 0.0), Point(0.1, 1.0, 0.0)])
            policy = RetryPolicy(retries=1, backoff=0.05, max_backoff=5.0)
            with GrpcPredictionClient(served.grpc_target, retry=policy) as client:
                try:
                    client.predict([agent])
                    raise AssertionError("a draining server answered")
                except Unavailable as e:
                    assert e.code == DRAINING
            with PredictionClient(f"http://127.0.0.1:{served.port}", retries=1) as client:
                try:
                    client.predict([agent])
                    raise AssertionError("a draining server answered")
                except Unavailable as e:
                    assert e.code == DRAINING
            # one refusal each above, then the SDK's two attempts each
            assert metric(served.port, "pop_refused_total", transport="grpc", reason=DRAINING) == 3
            assert metric(served.port, "pop_refused_total", transport="http", reason=DRAINING) == 3

            held.sendall(payload[len(payload) // 2 :])
            answer_bytes = b""
            while chunk := held.recv(65536):
                answer_bytes += chunk
        status_line, _, rest = answer_bytes.partition(b"\r\n")
        assert status_line.startswith(b"HTTP/1.1 200"), answer_bytes[:300]
        assert b'"predictions"' in rest
        assert b"connection: close" in rest.lower()  # its connection is not kept
        assert served.proc.wait(30) in (0, -signal.SIGTERM), served.log()


def _read_answer(conn: socket.socket) -> bytes:
    """Everything the server sends until it closes (every draining answer closes)."""
    answer = b""
    while chunk := conn.recv(65536):
        answer += chunk
    return answer


def _post_head(length: int) -> bytes:
    return (
        f"POST /v1/predict HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
        f"Content-Length: {length}\r\n\r\n"
    ).encode()


def test_a_draining_server_answers_every_connection_it_had_and_every_request_begun(
    tmp_path,
) -> None:
    """Issue 31, finding 3: the server closed HTTP as soon as no call ran, and cut off
    requests still on their way: a connection opened before SIGTERM whose request came
    after, a request whose first bytes came before it and the rest after, and a refused
    upload whose body was still arriving (closed unread: reset). Each got a ReadError.
    Now the first is refused retryably (503), the second is served (it had begun), the
    third gets its 503 after its body."""
    small = json.dumps(burst_body(agents=1, points=20)).encode()
    big = json.dumps(burst_body(agents=48)).encode()  # past uvicorn's 64 KiB read buffer
    with ServeProcess(tmp_path / "serve.log") as served:
        assert wait_until(lambda: ready(served), 120), served.log()
        address = ("127.0.0.1", served.port)
        with (
            socket.create_connection(address, timeout=30) as silent,
            socket.create_connection(address, timeout=30) as begun,
        ):
            begun.sendall(b"POST /v1/predict HTTP/1.1\r\n")  # its first bytes only
            assert wait_until(lambda: metric(served.port, "pop_calls_in_flight") == 0)
            served.proc.send_signal(signal.SIGTERM)
            # a client slower than the 0.1 s of quiet after which the server used to close
            threading.Event().wait(0.3)

            silent.sendall(_post_head(len(small)) + small)
            answer = _read_answer(silent)
            assert answer.startswith(b"HTTP/1.1 503"), answer[:300]
            assert b'"draining"' in answer and b"connection: close" in answer.lower()

            rest = _post_head(len(small)).removeprefix(b"POST /v1/predict HTTP/1.1\r\n")
            begun.sendall(rest + small[:10])  # admitted, and in flight until the body is in
            with socket.create_connection(address, timeout=30) as upload:
                upload.sendall(_post_head(len(big)))
                for at in range(0, len(big), 32768):  # a refused upload still arriving
                    upload.sendall(big[at : at + 32768])
                    threading.Event().wait(0.01)
                answer = _read_answer(upload)
            assert answer.startswith(b"HTTP/1.1 503"), answer[:300]
            assert b'"draining"' in answer

            begun.sendall(small[10:])
            answer = _read_answer(begun)
        assert answer.startswith(b"HTTP/1.1 200"), answer[:300]
        assert b'"predictions"' in answer
        assert served.proc.wait(30) in (0, -signal.SIGTERM), served.log()
        # the begun request counts among the calls in flight at the signal
        assert "drain: 1 of the 1 calls in flight at the signal finished" in served.log()


def test_sigterm_under_a_heavier_burst_fails_no_call_begun_before_it(tmp_path) -> None:
    """Issue 31, finding 3, as it was found (``bench/drain_burst.py``, once): 4 gRPC streams
    writing every 50 ms, 2 slow HTTP uploads, then 120 HTTP + 40 gRPC predicts of 48 agents,
    all from one asyncio client, SIGTERM 0.5 s later. Every call finishes or is refused
    retryably, the uploads finish, every stream ends UNAVAILABLE (or, in grpc.aio's own
    words, INTERNAL for a write of its client as the status came: the bench's WRITE_RACE)."""
    sys.path.insert(0, str(REPO / "bench"))
    from drain_burst import Burst, run_once, table

    outcome = run_once(Burst(), tmp_path / "serve.log")
    print("\n" + table([outcome]))
    assert outcome.failures() == {}, (outcome, (tmp_path / "serve.log").read_text()[-3000:])
    assert outcome.uploads == {"ok": 2}
    assert outcome.exit_code in (0, -signal.SIGTERM)
