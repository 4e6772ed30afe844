"""API keys from every client: the SDK's ``api_key`` (else ``$POP_API_KEY``) on HTTP, async
HTTP and gRPC, and ``pop-client --api-key``, against a real server that has keys."""

from __future__ import annotations

import asyncio

import pytest

from pop.client import (
    AsyncPredictionClient,
    GrpcPredictionClient,
    PredictionClient,
    RetryPolicy,
    ServiceError,
    cli,
)
from tests.helpers.processes import serve

KEY = "key-sdk"


@pytest.fixture(scope="module")
def keyed(registry):
    with serve(registry, api_keys=f"{KEY}=tenant-sdk") as server:
        yield server


def test_every_client_sends_its_key_and_is_refused_without_one(keyed, monkeypatch) -> None:
    monkeypatch.delenv("POP_API_KEY", raising=False)
    with PredictionClient(keyed.url, api_key=KEY, retries=0) as client:
        assert client.models().models
    with GrpcPredictionClient(keyed.grpc_target, api_key=KEY) as client:
        assert client.models().models

    async def asynchronous() -> int:
        async with AsyncPredictionClient(keyed.url, api_key=KEY, retries=0) as client:
            return len((await client.models()).models)

    assert asyncio.run(asynchronous()) == 2
    with PredictionClient(keyed.url, retries=0) as client, pytest.raises(ServiceError) as http:
        client.models()
    assert http.value.status == 401
    with (
        GrpcPredictionClient(keyed.grpc_target, retry=RetryPolicy(retries=0)) as client,
        pytest.raises(ServiceError) as rpc,
    ):
        client.models()
    assert rpc.value.code == "unauthenticated"


def test_the_key_comes_from_the_environment_when_not_given(keyed, monkeypatch) -> None:
    monkeypatch.setenv("POP_API_KEY", KEY)
    with PredictionClient(keyed.url, retries=0) as client:
        assert client.models().models
    with GrpcPredictionClient(keyed.grpc_target) as client:
        assert client.models().models
    # an explicit empty key sends none, whatever the environment says
    with PredictionClient(keyed.url, api_key="", retries=0) as client, pytest.raises(ServiceError):
        client.models()


def test_pop_client_takes_the_key_as_a_flag_or_from_the_environment(
    keyed, monkeypatch, capsys
) -> None:
    monkeypatch.delenv("POP_API_KEY", raising=False)
    assert cli.main(["models", "--url", keyed.url, "--retries", "0"]) != 0
    assert "API key" in capsys.readouterr().err
    assert cli.main(["models", "--url", keyed.url, "--api-key", KEY]) == 0
    assert "pop" in capsys.readouterr().out
    monkeypatch.setenv("POP_API_KEY", KEY)
    assert cli.main(["models", "--url", keyed.url]) == 0
