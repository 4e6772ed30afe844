"""TLS end to end: ``pop serve`` with a certificate made here (trustme) answers HTTPS and
secure gRPC, refuses plain connections, and with a client CA refuses clients without a
certificate it signed; the SDK connects with ``ca_file`` and ``client_cert``."""

from __future__ import annotations

import subprocess
import sys

import grpc
import httpx
import pytest
import trustme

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
    return out


def _serve(tmp_path, pki, mutual: bool) -> ServeProcess:
    env = {
        "POP_TLS_CERT_FILE": str(pki / "server.pem"),
        "POP_TLS_KEY_FILE": str(pki / "server.key"),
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


def _base_env() -> dict[str, str]:
    import os

    return {k: v for k, v in os.environ.items() if not k.startswith("POP_TLS_")}
