"""Settings from the environment, the ``serve`` command, and README's serve + curl as a new
user runs them (the server in its own process, the request taken from README.md)."""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from pop.model.checkpoint import shipped_checkpoint
from pop.service.cli import add_serve_command, serve_main
from pop.service.ops.settings import Settings, SettingsError
from tests.helpers.paths import REPO
from tests.helpers.processes import ServeProcess, free_port, wait_until

README = REPO / "README.md"


def test_settings_default_to_a_laptop_and_read_the_environment() -> None:
    defaults = Settings.from_env({})
    assert defaults.redis_url is None and defaults.checkpoint_dir is None
    assert defaults.checkpoint_path("pop") == shipped_checkpoint("pop")
    assert (defaults.host, defaults.port, defaults.track_ttl_s) == ("127.0.0.1", 8000, 30.0)
    env = {
        "POP_PORT": "9000",
        "REDIS_URL": "redis://example:6379/1",
        "POP_CHECKPOINT_DIR": "/ckpt",
        "POP_AB_WEIGHTS": "hivt=1, pop=3",
        "POP_DEFAULT_MODEL": "ab",
        "POP_TRACK_TTL_S": "2.5",
        "POP_MAX_AGENTS": "16",
        "POP_TENANT_HEADER": "X-Tenant",
        "POP_REDIS_CLUSTER": "true",
    }
    s = Settings.from_env(env, port=9001)
    assert s.port == 9001 and s.redis_url == "redis://example:6379/1"
    assert s.checkpoint_path("hivt") == Path("/ckpt/hivt.pt")
    assert dict(s.ab_weights) == {"hivt": 1.0, "pop": 3.0} and s.default_model == "ab"
    assert (s.track_ttl_s, s.max_agents, s.tenant_header) == (2.5, 16, "X-Tenant")
    assert s.redis_cluster and not defaults.redis_cluster
    assert not Settings.from_env({"POP_REDIS_CLUSTER": "0"}).redis_cluster
    assert (
        defaults.probe_port is None
        and Settings.from_env({"POP_PROBE_PORT": "8081"}).probe_port == 8081
    )
    for bad in (
        {"POP_PORT": "eighty"},
        {"POP_AB_WEIGHTS": "hivt"},
        {"POP_AB_WEIGHTS": "gpt=1"},
        {"POP_DEFAULT_MODEL": "best"},
        {"POP_TRACK_TTL_S": "0"},
        {"POP_REDIS_CLUSTER": "maybe"},
        {"POP_PROBE_PORT": "70000"},
        {"POP_PROBE_PORT": "8000"},  # POP_PORT's
    ):
        with pytest.raises(SettingsError) as e:
            Settings.from_env(bad)
        assert next(iter(bad)) in str(e.value)


def test_a_cluster_url_with_a_database_is_refused_at_startup() -> None:
    """Redis Cluster has database 0 only: the server does not start, naming REDIS_URL."""
    from pop.service.assembly import assemble

    with pytest.raises(SettingsError) as e:
        assemble(Settings(redis_url="redis://127.0.0.1:7000/2", redis_cluster=True))
    assert "REDIS_URL" in str(e.value)


def test_serve_plugs_into_the_pop_command() -> None:
    parser = argparse.ArgumentParser(prog="pop")
    commands = parser.add_subparsers(dest="command", required=True)
    add_serve_command(commands)
    args = parser.parse_args(["serve", "--port", "9", "--default-model", "ab"])
    assert args.handler is serve_main and args.port == 9 and args.default_model == "ab"


def readme_curl() -> tuple[str, dict]:
    """The URL and JSON body of the curl in README's Serve section."""
    serve = README.read_text().split("### Serve", 1)[1]
    match = re.search(r"curl -s (\S+) -H '[^']*' -d '(.*?)'", serve, re.DOTALL)
    assert match, "README's Serve section has no curl -s URL ... -d '...'"
    return match.group(1), json.loads(match.group(2))


def test_readme_serve_and_curl_work(checkpoint_dir) -> None:
    port = free_port()
    env = {**os.environ, "POP_PORT": str(port), "POP_TORCH_THREADS": "1"}
    if checkpoint_dir is not None:
        env["POP_CHECKPOINT_DIR"] = str(checkpoint_dir)
    env.pop("REDIS_URL", None)
    proc = subprocess.Popen(
        [sys.executable, "-m", "pop.service.cli", "--log-level", "warning"],
        env=env,
        cwd=README.parent,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 90
        while True:
            assert proc.poll() is None, proc.communicate()[0]
            try:
                if httpx.get(f"{base}/readyz").status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "the server never became ready"
            time.sleep(0.2)
        url, body = readme_curl()
        assert url.startswith("http://127.0.0.1:8000/")
        r = httpx.post(url.replace(":8000", f":{port}"), json=body)
        assert r.status_code == 200, r.text
        [prediction] = r.json()["predictions"]
        assert len(prediction["modes"]) == body.get("num_modes", 6)
        assert len(prediction["modes"][0]["trajectory"]) == 60
    finally:
        proc.terminate()
        output = proc.communicate(timeout=20)[0]
    # uvicorn shuts down gracefully, then re-raises SIGTERM so the exit status tells why
    assert proc.returncode in (0, -15) and "Traceback" not in output, output


def test_json_logs_are_one_object_a_line_with_the_request_id(tmp_path) -> None:
    """POP_LOG_FORMAT=json: the service's lines and uvicorn's alike; a request's lines name
    the id its answer carries."""
    with ServeProcess(tmp_path / "serve.log", {"POP_LOG_FORMAT": "json"}) as served:
        base = served.url
        served.wait_ready(90)
        answer = httpx.get(f"{base}/v1/models", headers={"x-request-id": "log-check-1"})
        assert answer.headers["x-request-id"] == "log-check-1"
        assert wait_until(lambda: "log-check-1" in served.log(), 10), served.log()
        served.proc.terminate()
        served.proc.wait(20)
    lines = [line for line in served.log().splitlines() if line.strip()]
    entries = [json.loads(line) for line in lines]  # every line is one JSON object
    assert all({"time", "level", "logger", "request_id", "message"} <= set(e) for e in entries)
    assert any(e["logger"] == "pop.service.inference.registry" for e in entries)  # models loaded
    access = [
        e for e in entries if e["logger"] == "uvicorn.access" and "/v1/models" in e["message"]
    ]
    assert access and access[0]["time"].endswith("Z")
