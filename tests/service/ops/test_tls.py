"""TLS end to end: ``pop serve`` with a certificate made here (trustme) answers HTTPS and
secure gRPC, refuses plain connections, and with a client CA refuses clients without a
certificate it signed; the SDK connects with ``ca_file`` and ``client_cert``. A file it
cannot use, or an expired certificate, stops it with one line naming the variable; a
certificate about to expire starts it with a warning."""

from __future__ import annotations

import json
import subprocess
import sys
from datetime import UTC, datetime, timedelta

import grpc
import httpx
import pytest
import trustme
from cryptography.hazmat.primitives import serialization  # trustme's own dependency

from pop.client import GrpcPredictionClient, PredictionClient, RetryPolicy, ServiceError
from tests.helpers.paths import REPO
from tests.helpers.processes import ServeProcess, free_port, wait_until


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """A CA, a server certificate for 127.0.0.1 and a client certificate, as PEM files."""
    out = tmp_path_factory.mktemp("pki")
    ca = trustme.CA()
    ca.cert_pem.write_to_path(out / "ca.pem")
    server = ca.issue_cert("127.0.0.1", "localhost")
    server.private_key_pem.write_to_path(out / "server.key")
    (out / "server.pem").write_bytes(b"".join(c.bytes() for c in server.cert_chain_pems))
    client = ca.issue_cert("client.example")
    client.private_key_pem.write_to_path(out / "client.key")
    (out / "client.pem").write_bytes(b"".join(c.bytes() for c in client.cert_chain_pems))
    stranger = trustme.CA().issue_cert("client.example")  # signed by another CA
    stranger.private_key_pem.write_to_path(out / "stranger.key")
    (out / "stranger.pem").write_bytes(b"".join(c.bytes() for c in stranger.cert_chain_pems))
    # files `pop serve` must refuse, or warn about
    now = datetime.now(UTC)
    for name, not_after in (("expired", now - timedelta(days=1)), ("expiring", now + _SOON)):
        cert = ca.issue_cert("127.0.0.1", not_before=now - timedelta(days=30), not_after=not_after)
        cert.private_key_pem.write_to_path(out / f"{name}.key")
        (out / f"{name}.pem").write_bytes(b"".join(c.bytes() for c in cert.cert_chain_pems))
    (out / "empty.pem").write_bytes(b"")
    (out / "garbage.pem").write_text(
        "-----BEGIN CERTIFICATE-----\nbm90IGEgY2VydGlmaWNhdGU=\n-----END CERTIFICATE-----\n"
    )
    key = serialization.load_pem_private_key(server.private_key_pem.bytes(), password=None)
    (out / "encrypted.key").write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.BestAvailableEncryption(b"secret"),
        )
    )
    return out


_SOON = timedelta(days=3)  # within pop.service.ops.tls.EXPIRY_WARNING_DAYS


def _serve(tmp_path, pki, mutual: bool, more: dict[str, str] | None = None) -> ServeProcess:
    env = {
        "POP_TLS_CERT_FILE": str(pki / "server.pem"),
        "POP_TLS_KEY_FILE": str(pki / "server.key"),
        **(more or {}),
    }
    if mutual:
        env["POP_TLS_CLIENT_CA_FILE"] = str(pki / "ca.pem")
    return ServeProcess(tmp_path / "serve.log", env)


def _ready(url: str, **tls) -> bool:
    try:
        with PredictionClient(url, retries=0, timeout=2, **tls) as client:
            return client.ready()
    except ServiceError:
        return False


def test_https_and_secure_grpc_answer_and_plain_connections_do_not(tmp_path, pki) -> None:
    with _serve(tmp_path, pki, mutual=False) as served:
        url = f"https://127.0.0.1:{served.port}"
        assert wait_until(lambda: _ready(url, ca_file=pki / "ca.pem"), 90), served.log()
        with PredictionClient(url, ca_file=pki / "ca.pem") as client:
            assert {m.name for m in client.models().models} == {"hivt", "pop"}
        with GrpcPredictionClient(served.grpc_target, ca_file=pki / "ca.pem") as client:
            assert {m.name for m in client.models().models} == {"hivt", "pop"}
        # plain HTTP on the TLS port, and a client that does not trust the CA, are refused
        with pytest.raises(httpx.HTTPError):
            httpx.get(f"http://127.0.0.1:{served.port}/livez", timeout=5)
        with pytest.raises(httpx.ConnectError):
            httpx.get(f"{url}/livez", timeout=5)  # the system's roots do not know this CA
        with (
            GrpcPredictionClient(
                served.grpc_target, timeout=3, retry=RetryPolicy(retries=0)
            ) as plain,
            pytest.raises(ServiceError) as refused,
        ):
            plain.models()
        assert refused.value.status == grpc.StatusCode.UNAVAILABLE.name


def test_mutual_tls_wants_a_client_certificate_the_ca_signed(tmp_path, pki) -> None:
    mine = (pki / "client.pem", pki / "client.key")
    theirs = (pki / "stranger.pem", pki / "stranger.key")
    with _serve(tmp_path, pki, mutual=True) as served:
        url = f"https://127.0.0.1:{served.port}"
        tls = {"ca_file": pki / "ca.pem", "client_cert": mine}
        assert wait_until(lambda: _ready(url, **tls), 90), served.log()
        with PredictionClient(url, **tls) as client:
            assert client.models().models
        with GrpcPredictionClient(served.grpc_target, **tls) as client:
            assert client.models().models
        for cert in (None, theirs):
            with (
                pytest.raises(ServiceError),
                PredictionClient(url, ca_file=pki / "ca.pem", client_cert=cert, retries=0) as c,
            ):
                c.models()
            with pytest.raises(ServiceError), GrpcPredictionClient(
                served.grpc_target, ca_file=pki / "ca.pem", client_cert=cert, timeout=3,
                retry=RetryPolicy(retries=0),
            ) as c:  # fmt: skip
                c.models()


@pytest.mark.parametrize(
    "env, says",
    [
        ({"POP_TLS_CERT_FILE": "server.pem"}, "POP_TLS_CERT_FILE and POP_TLS_KEY_FILE"),
        ({"POP_TLS_CLIENT_CA_FILE": "ca.pem"}, "POP_TLS_CLIENT_CA_FILE"),
        ({"POP_TLS_CERT_FILE": "missing.pem", "POP_TLS_KEY_FILE": "server.key"}, "missing.pem"),
    ],
)
def test_bad_tls_settings_stop_pop_serve_with_the_variable_named(pki, env, says) -> None:
    full = {k: str(pki / v) for k, v in env.items()}
    done = subprocess.run(
        [sys.executable, "-m", "pop.service.cli", "--port", str(free_port())],
        cwd=REPO, env={**_base_env(), **full}, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 2 and says in done.stderr, done.stderr


@pytest.mark.parametrize(
    "cert, key, client_ca, variable, says",
    [
        ("server.pem", "client.key", None, "POP_TLS_KEY_FILE", "does not match"),
        ("garbage.pem", "server.key", None, "POP_TLS_CERT_FILE", "no readable PEM certificate"),
        ("server.pem", "garbage.pem", None, "POP_TLS_KEY_FILE", "no readable PEM private key"),
        ("empty.pem", "server.key", None, "POP_TLS_CERT_FILE", "empty"),
        ("server.pem", "empty.pem", None, "POP_TLS_KEY_FILE", "empty"),
        ("server.key", "server.pem", None, "POP_TLS_CERT_FILE", "swapped"),
        ("server.pem", "encrypted.key", None, "POP_TLS_KEY_FILE", "encrypted"),
        ("server.pem", "server.key", "garbage.pem", "POP_TLS_CLIENT_CA_FILE", "no readable PEM"),
        ("server.pem", "server.key", "empty.pem", "POP_TLS_CLIENT_CA_FILE", "empty"),
        ("expired.pem", "expired.key", None, "POP_TLS_CERT_FILE", "expired on"),
    ],
)
def test_a_tls_file_pop_serve_cannot_use_stops_it_with_one_line(
    pki, cert, key, client_ca, variable, says
) -> None:
    env = {"POP_TLS_CERT_FILE": str(pki / cert), "POP_TLS_KEY_FILE": str(pki / key)}
    if client_ca is not None:
        env["POP_TLS_CLIENT_CA_FILE"] = str(pki / client_ca)
    done = subprocess.run(
        [sys.executable, "-m", "pop.service.cli", "--port", str(free_port())],
        cwd=REPO, env={**_base_env(), **env}, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    lines = done.stderr.splitlines()
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    assert len(lines) == 1 and lines[0].startswith(f"pop serve: {variable}="), done.stderr
    assert says in lines[0], done.stderr


def test_a_certificate_about_to_expire_serves_with_a_warning(tmp_path, pki) -> None:
    env = {
        "POP_TLS_CERT_FILE": str(pki / "expiring.pem"),
        "POP_TLS_KEY_FILE": str(pki / "expiring.key"),
    }
    with ServeProcess(tmp_path / "serve.log", env) as served:
        url = f"https://127.0.0.1:{served.port}"
        assert wait_until(lambda: _ready(url, ca_file=pki / "ca.pem"), 90), served.log()
        warnings = [
            line
            for line in served.log().splitlines()
            if line.startswith("WARNING") and "POP_TLS_CERT_FILE=" in line
        ]
        expiry = (datetime.now(UTC) + _SOON).strftime("%Y-%m-%d")
        assert len(warnings) == 1 and f"expires on {expiry}" in warnings[0], served.log()


def _base_env() -> dict[str, str]:
    import os

    return {k: v for k, v in os.environ.items() if not k.startswith("POP_TLS_")}


def test_with_json_logs_a_failed_handshake_still_writes_only_json(tmp_path, pki) -> None:
    """Issue 31, finding 7: gRPC's C core wrote its own text line to stderr for a failed
    TLS handshake, so a log pipeline expecting one JSON object a line choked on it."""
    import json as _json
    import signal
    import socket

    env = {
        "POP_TLS_CERT_FILE": str(pki / "server.pem"),
        "POP_TLS_KEY_FILE": str(pki / "server.key"),
        "POP_LOG_FORMAT": "json",
    }
    env.pop("GRPC_VERBOSITY", None)
    with ServeProcess(tmp_path / "serve.log", env) as served:
        url = f"https://127.0.0.1:{served.port}"
        assert wait_until(lambda: _ready(url, ca_file=pki / "ca.pem"), 90), served.log()
        for port in (served.grpc_port, served.port):  # plaintext on both TLS ports
            with socket.create_connection(("127.0.0.1", port), timeout=5) as raw:
                raw.sendall(b"GET /livez HTTP/1.1\r\nHost: x\r\n\r\n")
                raw.recv(100)
        served.proc.send_signal(signal.SIGTERM)
        served.proc.wait(timeout=60)
        lines = [line for line in served.log().splitlines() if line.strip()]
    assert lines
    not_json = []
    for line in lines:
        try:
            _json.loads(line)
        except ValueError:
            not_json.append(line)
    assert not not_json, not_json[:3]


def _kubelet_probe(probe: dict, ports: dict[str, int]) -> bool:
    """One probe of a manifest, as the kubelet runs it: an HTTP GET (``scheme`` HTTP unless
    it says HTTPS, then without checking the certificate and without a client certificate)
    that passes on 200-399, or a plaintext gRPC health check that passes on SERVING."""
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    if "httpGet" in probe:
        get = probe["httpGet"]
        port = ports[get["port"]] if isinstance(get["port"], str) else get["port"]
        scheme = get.get("scheme", "HTTP").lower()
        try:
            answer = httpx.get(f"{scheme}://127.0.0.1:{port}{get['path']}", verify=False, timeout=2)
        except httpx.HTTPError:
            return False
        return 200 <= answer.status_code < 400
    port = probe["grpc"]["port"]
    with grpc.insecure_channel(f"127.0.0.1:{ports.get(port, port)}") as channel:
        try:
            check = health_pb2_grpc.HealthStub(channel).Check(
                health_pb2.HealthCheckRequest(service=probe["grpc"].get("service", "")), timeout=2
            )
        except grpc.RpcError:
            return False
        return check.status == health_pb2.HealthCheckResponse.SERVING


@pytest.mark.parametrize("mutual", [False, True], ids=["tls", "mutual-tls"])
def test_the_shipped_probes_pass_with_tls_on(tmp_path, pki, mutual: bool) -> None:
    """Issue 31, finding 5: with TLS on, the image's HEALTHCHECK (plain HTTP to POP_PORT) got
    a disconnect, the Deployment's gRPC startup probe (plaintext) UNAVAILABLE, and under
    mutual TLS /livez wanted a client certificate. Now every shipped probe goes to the plain
    probe port (POP_PROBE_PORT): the Dockerfile's HEALTHCHECK command as the image runs it,
    and the Deployment's startup, readiness and liveness probes as the kubelet runs them."""
    from tests.deploy.test_deploy import deployment, dockerfile_env, instructions

    probe_port = free_port()
    served = _serve(tmp_path, pki, mutual, {"POP_PROBE_PORT": str(probe_port)})
    with served:
        (health,) = [rest for w, rest in instructions() if w == "HEALTHCHECK"]
        check = json.loads(health[health.index("CMD") + 3 :].strip())
        assert check[0] == "python"  # the image's venv python; here, this interpreter
        check[0] = sys.executable
        image_env = {k: v for k, v in dockerfile_env().items() if k != "PATH"}
        env = {**_base_env(), **image_env, "POP_PROBE_PORT": str(probe_port)}

        def healthcheck() -> bool:
            return subprocess.run(check, env=env, capture_output=True, timeout=10).returncode == 0

        assert wait_until(healthcheck, 90), served.log()
        (container,) = deployment()["spec"]["template"]["spec"]["containers"]
        ports = {"http": served.port, "grpc": served.grpc_port, "probe": probe_port}
        for kind in ("startupProbe", "readinessProbe", "livenessProbe"):
            assert _kubelet_probe(container[kind], ports), (kind, container[kind])
        # the probe port serves the probes and nothing else; the TLS ports stay TLS only
        plain = f"http://127.0.0.1:{probe_port}"
        assert httpx.get(f"{plain}/readyz", timeout=5).json()["status"] == "ready"
        assert httpx.get(f"{plain}/metrics", timeout=5).status_code == 404
        assert httpx.post(f"{plain}/v1/predict", json={}, timeout=5).status_code == 404
        with pytest.raises(httpx.HTTPError):
            httpx.get(f"http://127.0.0.1:{served.port}/livez", timeout=5)
