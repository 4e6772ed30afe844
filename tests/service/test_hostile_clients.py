"""Hostile clients against a real ``pop serve`` process (issue 20): a client that hangs up in the
middle of its body, and gRPC garbage without a key on a server with keys. Each is answered as
what it is (499 in the metrics, UNAUTHENTICATED), never as the service's own failure: no 5xx,
no traceback in the log."""

from __future__ import annotations

import socket
import time

import grpc
import httpx
import pytest

from tests.helpers.processes import ServeProcess, wait_until


def requests_by_status(url: str, path: str) -> dict[str, float]:
    from prometheus_client.parser import text_string_to_metric_families

    counts: dict[str, float] = {}
    for family in text_string_to_metric_families(httpx.get(f"{url}/metrics").text):
        for sample in family.samples:
            if sample.name == "pop_requests_total" and sample.labels.get("route") == path:
                status = sample.labels["status"]
                counts[status] = counts.get(status, 0.0) + sample.value
    return counts


def hang_up_mid_body(port: int, path: str = "/v1/predict", declared: int = 200_000) -> None:
    with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
        head = (
            f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            f"Authorization: Bearer k1\r\nContent-Length: {declared}\r\n\r\n"
        )
        sock.sendall(head.encode() + b'{"agents": [{"id": "1", "type": "vehicle", "history"')
        time.sleep(0.05)  # the server has begun reading the body


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory):
    log = tmp_path_factory.mktemp("hostile") / "serve.log"
    with ServeProcess(log, {"POP_API_KEYS": "k1=tenant-a"}) as served:
        served.wait_ready()
        yield served


def test_a_client_that_hangs_up_mid_body_is_a_499_and_one_log_line(served) -> None:
    url = f"http://127.0.0.1:{served.port}"
    for _ in range(20):
        hang_up_mid_body(served.port)
    assert wait_until(lambda: requests_by_status(url, "/v1/predict").get("499", 0) == 20), (
        requests_by_status(url, "/v1/predict")
    )
    counts = requests_by_status(url, "/v1/predict")
    assert not any(status.startswith("5") for status in counts), counts
    log = served.log()
    assert "Traceback" not in log, log[-3000:]
    assert log.count("client disconnected before its request was read") == 20
    # the service still answers
    assert httpx.get(f"{url}/livez").status_code == 200


def test_grpc_garbage_without_a_key_is_unauthenticated(served) -> None:
    """Undecodable bytes sent to Predict by a caller with no key: the key is checked first."""
    with grpc.insecure_channel(served.grpc_target) as channel:
        call = channel.unary_unary(
            "/pop.v1.PredictionService/Predict",
            request_serializer=lambda b: b,
            response_deserializer=lambda b: b,
        )
        for garbage in (b"\xff\xff\xff\xff", b"\x0a\x05abc", bytes(range(256))):
            with pytest.raises(grpc.RpcError) as caught:
                call(garbage, timeout=10)
            assert caught.value.code() == grpc.StatusCode.UNAUTHENTICATED, caught.value.details()
            assert "Error" not in (caught.value.details() or "")  # no Python exception class
            # with the key, the same bytes are the caller's mistake, named as such
            with pytest.raises(grpc.RpcError) as keyed:
                call(garbage, timeout=10, metadata=[("authorization", "Bearer k1")])
            assert keyed.value.code() == grpc.StatusCode.INVALID_ARGUMENT, keyed.value.details()
    log = served.log()
    assert "Traceback" not in log and " ERROR " not in log, log[-3000:]
    metrics = httpx.get(f"http://127.0.0.1:{served.port}/metrics").text
    assert 'code="UNKNOWN"' not in metrics and 'code="INTERNAL"' not in metrics
