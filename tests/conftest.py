"""Fixtures of the service suites (tests/test_service_*.py): real checkpoints, a real
``redis-server`` of the test's own, and real uvicorn servers on loopback ports.

Checkpoints: the shipped ones in ``model/checkpoints``.
"""

from __future__ import annotations

import contextlib
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from model.checkpoint import shipped_checkpoint

SERVED = ("hivt", "pop")
AV2_DIR = Path(__file__).parent / "fixtures" / "av2"
AV2_SCENE = AV2_DIR / "0a0a2bb7-c4f4-44cd-958a-9ee15cb34aca"  # six agents seen all 11 s


def wait_until(condition, timeout_s: float = 10.0) -> bool:
    """Polls ``condition`` until it holds (True) or ``timeout_s`` passes (False)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.02)
    return False


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def checkpoint_dir() -> Path | None:
    """None: the service serves the shipped checkpoints, which every clone carries."""
    missing = [str(shipped_checkpoint(n)) for n in SERVED if not shipped_checkpoint(n).is_file()]
    assert not missing, f"shipped checkpoints missing: {missing}"
    return None


@pytest.fixture(scope="session")
def registry(checkpoint_dir: Path | None):
    """Both models loaded and warmed once, shared by every server of the run."""
    from service.registry import ModelRegistry
    from service.settings import Settings

    loaded = ModelRegistry(Settings(checkpoint_dir=checkpoint_dir))
    loaded.load()
    assert loaded.ready, {n: e.error for n, e in loaded.entries.items()}
    return loaded


class RedisProcess:
    """A ``redis-server`` of the test's own (no persistence), which a test may stop."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.url = f"redis://127.0.0.1:{port}/0"
        self._proc: subprocess.Popen | None = None

    def start(self) -> None:
        self._proc = subprocess.Popen(
            ["redis-server", "--port", str(self.port), "--bind", "127.0.0.1"]
            + ["--save", "", "--appendonly", "no"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2) as s:
                    s.sendall(b"PING\r\n")
                    if s.recv(16).startswith(b"+PONG"):
                        return
            except OSError:
                time.sleep(0.05)
        raise RuntimeError(f"redis-server did not start on port {self.port}")

    def stop(self) -> None:
        if self._proc is not None:
            self._proc.terminate()
            self._proc.wait(10)
            self._proc = None

    def client(self):
        import redis

        return redis.Redis(port=self.port, decode_responses=True)

    @contextlib.contextmanager
    def monitor(self) -> Iterator[list[str]]:
        """Every command the server receives while the block runs (MONITOR: the ones a
        script runs are tagged "lua"), in the yielded list once the block has ended."""
        proc = subprocess.Popen(
            ["redis-cli", "-p", str(self.port), "monitor"], stdout=subprocess.PIPE, text=True
        )
        lines: list[str] = []
        try:
            time.sleep(0.3)  # MONITOR is on before the block's first command
            yield lines
            time.sleep(0.3)  # and has seen its last
        finally:
            proc.terminate()
            lines += proc.communicate(timeout=5)[0].splitlines()[1:]  # after its "OK"


def start_redis() -> RedisProcess:
    # the Redis tests are the point of these suites: without a server they fail, never skip
    assert shutil.which("redis-server"), "redis-server not on PATH: apt-get install redis-server"
    proc = RedisProcess(free_port())
    proc.start()
    return proc


@pytest.fixture(scope="session")
def redis_server() -> Iterator[RedisProcess]:
    proc = start_redis()
    yield proc
    proc.stop()


class LiveServer:
    """The real server of ``pop serve`` (uvicorn hosting gRPC) in a thread, on free loopback
    ports, ready on entry: HTTP at ``url``, gRPC at ``grpc_target``."""

    def __init__(self, app, wait_ready: bool = True) -> None:
        from service.server import Server

        self.app = app
        self.wait_ready = wait_ready
        self.port = free_port()
        self.grpc_port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.grpc_target = f"127.0.0.1:{self.grpc_port}"
        self.server = Server(app, "127.0.0.1", self.port, self.grpc_port, log_level="warning")
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> LiveServer:
        import httpx

        self.thread.start()
        self.http = httpx.Client(base_url=self.url, timeout=30)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            assert self.server.failure is None, self.server.failure
            try:
                up = self.http.get("/readyz" if self.wait_ready else "/livez").status_code == 200
            except httpx.TransportError:
                up = False
            # gRPC starts right after HTTP's startup
            if up and self.server.grpc is not None:
                return self
            time.sleep(0.05)
        raise RuntimeError("server did not come up")

    def __exit__(self, *exc: object) -> None:
        self.http.close()
        self.server.should_exit = True
        self.thread.join(15)

    def predict(self, body: dict, **kwargs) -> dict:
        r = self.http.post("/v1/predict", json=body, **kwargs)
        assert r.status_code == 200, r.text
        return r.json()

    def metric(self, name: str, **labels: str) -> float:
        """A sample of /metrics (0 when absent)."""
        from prometheus_client.parser import text_string_to_metric_families

        for family in text_string_to_metric_families(self.http.get("/metrics").text):
            for sample in family.samples:
                if sample.name == name and all(
                    sample.labels.get(k) == v for k, v in labels.items()
                ):
                    return sample.value
        return 0.0


class ServeProcess:
    """``python -m service.cli`` (what ``pop serve`` runs) as a process of the test's own, on
    free loopback ports, its output in ``log_path``, ``env`` added to the environment;
    killed on exit if still running."""

    def __init__(self, log_path: Path, env: dict[str, str] | None = None) -> None:
        import os
        import sys

        self.port, self.grpc_port = free_port(), free_port()
        self.grpc_target = f"127.0.0.1:{self.grpc_port}"
        self.log_path = log_path
        self._log = log_path.open("w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "--port", str(self.port),
             "--grpc-port", str(self.grpc_port)],
            cwd=Path(__file__).resolve().parents[1],
            env={**os.environ, "POP_TORCH_THREADS": "1", **(env or {})},
            stdout=self._log,
            stderr=subprocess.STDOUT,
        )  # fmt: skip

    def log(self) -> str:
        return self.log_path.read_text()

    def __enter__(self) -> ServeProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._log.close()


def serve(registry, **settings) -> LiveServer:
    """A server over the shared models; ``settings`` override Settings' defaults."""
    from service.app import create_app
    from service.settings import Settings

    return LiveServer(create_app(Settings(**settings), registry=registry))


# -- AV2 scenes as requests ------------------------------------------------------------------


@pytest.fixture(scope="session")
def av2_scene():
    from model.data.av2 import load_av2_scenario

    return load_av2_scenario(AV2_SCENE)


def av2_map(scene) -> dict:
    from model.scene import LaneType

    lanes = scene.lanes
    out = []
    for i, lane_id in enumerate(lanes.ids):
        out.append(
            {
                "id": lane_id,
                "centerline": lanes.centerline(i).astype(float).tolist(),
                "left_boundary": lanes.left_boundary(i).astype(float).tolist(),
                "right_boundary": lanes.right_boundary(i).astype(float).tolist(),
                "type": LaneType(int(lanes.lane_type[i])).name.lower(),
                "is_intersection": bool(lanes.is_intersection[i]),
                "successors": [lanes.ids[j] for j in lanes.successors_of(i)],
            }
        )
    return {"lanes": out}


def av2_agents(scene, steps: range, predict: set[str]) -> list[dict]:
    """The agents seen during ``steps``, with their points there (t = step * 0.1 s)."""
    from model.scene import TIME_STEP, ObjectType

    a = scene.agents
    agents = []
    for i, agent_id in enumerate(a.ids):
        seen = [s for s in steps if a.valid[i, s]]
        if not seen:
            continue
        history = [
            {
                "t": s * TIME_STEP,
                "x": float(a.position[i, s, 0]),
                "y": float(a.position[i, s, 1]),
                "heading": float(a.heading[i, s]),
                "vx": float(a.velocity[i, s, 0]),
                "vy": float(a.velocity[i, s, 1]),
            }
            for s in seen
        ]
        agents.append(
            {
                "id": agent_id,
                "type": ObjectType(int(a.object_type[i])).name.lower(),
                "history": history,
                "predict": agent_id in predict,
            }
        )
    return agents
