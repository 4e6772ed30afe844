"""The SDK's HTTP clients and ``pop-client`` against real servers on loopback: the service
(uvicorn over the shipped checkpoints) for predictions, sessions, compare, models, maps and
errors; a small scripted HTTP server for the retry rules, which need exact attempt counts."""

from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

from pop.client import (
    Agent,
    AsyncPredictionClient,
    CompareResult,
    InternalError,
    InvalidRequest,
    Lane,
    NotFound,
    Point,
    PredictionClient,
    PredictRequest,
    PredictResult,
    RetryPolicy,
    ServiceError,
    Timeout,
    TransportError,
    Unavailable,
    cli,
)
from pop.client.http import retry_after_s
from tests.helpers.processes import LiveServer, free_port, serve
from tests.helpers.scenes import av2_agents, av2_map

# -- the scene as typed SDK inputs ---------------------------------------------------------


def agents_of(scene, steps: range, predict: set[str]) -> list[Agent]:
    return [
        Agent(a["id"], a["type"], tuple(Point(**p) for p in a["history"]), a["predict"])
        for a in av2_agents(scene, steps, predict)
    ]


def lanes_of(scene) -> list[Lane]:
    return [Lane(**lane) for lane in av2_map(scene)["lanes"]]


def focal_id(scene) -> str:
    return scene.agents.ids[scene.focal_index]


def session() -> str:
    return f"sdk-{uuid.uuid4().hex[:8]}"


@pytest.fixture(scope="module")
def server(registry, av2_scene) -> Iterator[LiveServer]:
    with serve(registry) as live:
        with PredictionClient(live.url) as client:
            client.put_map("av2", lanes_of(av2_scene))
        yield live


@pytest.fixture
def client(server: LiveServer) -> Iterator[PredictionClient]:
    with PredictionClient(server.url, timeout=30) as c:
        yield c


def assert_well_formed(result: PredictResult, agent_id: str, modes: int = 6) -> None:
    prediction = result.by_agent()[agent_id]
    assert len(prediction.modes) == modes
    assert all(m.trajectory.shape == (60, 2) for m in prediction.modes)
    assert prediction.trajectories.shape == (modes, 60, 2)
    assert np.isfinite(prediction.trajectories).all()
    assert prediction.probabilities.sum() == pytest.approx(1.0)
    assert (np.diff(prediction.probabilities) <= 0).all()  # most likely first


# -- against the service ---------------------------------------------------------------------


def test_sync_and_async_predict_on_a_real_av2_scene(server, client, registry, av2_scene) -> None:
    scene, focal = av2_scene, focal_id(av2_scene)
    agents = agents_of(scene, range(50), {focal})

    inline = client.predict(agents, model="pop", lanes=lanes_of(scene))
    assert isinstance(inline, PredictResult)
    assert inline.model == "pop" and inline.model_version == registry.entries["pop"].version
    assert inline.cache == "off" and inline.session_id is None
    assert inline.timestamp == pytest.approx(4.9) and inline.time_step == 0.1
    assert [p.agent_id for p in inline.predictions] == [focal] and inline.skipped == ()
    assert inline.by_agent()[focal].history_steps == 50
    assert_well_formed(inline, focal)

    # the typed inputs are the public JSON: the same answer as the raw body built by hand
    raw = server.predict(
        {"model": "pop", "agents": av2_agents(scene, range(50), {focal}), "map": av2_map(scene)}
    )
    np.testing.assert_allclose(
        inline.by_agent()[focal].trajectories,
        np.array([m["trajectory"] for m in raw["predictions"][0]["modes"]]),
        atol=1e-9,
    )

    by_id = client.predict(agents, model="hivt", map_id="av2", num_modes=3)
    assert by_id.model == "hivt"
    assert_well_formed(by_id, focal, modes=3)

    async def run() -> tuple[PredictResult, list[str]]:
        async with AsyncPredictionClient(server.url, timeout=30) as aclient:
            assert await aclient.ready()
            result = await aclient.predict(agents, model="hivt", map_id="av2", num_modes=3)
            models = await aclient.models()
            with pytest.raises(InvalidRequest) as bad:
                await aclient.predict(agents, num_modes=7)
            assert bad.value.field == "num_modes"
            return result, [m.name for m in models.models]

    async_result, names = asyncio.run(run())
    assert sorted(names) == ["hivt", "pop"]
    assert async_result.model_version == by_id.model_version
    np.testing.assert_allclose(
        async_result.by_agent()[focal].trajectories, by_id.by_agent()[focal].trajectories, atol=1e-9
    )


def test_a_session_accumulates_history_across_calls(client, av2_scene) -> None:
    scene, focal, sid = av2_scene, focal_id(av2_scene), session()
    results = [
        client.predict(agents_of(scene, range(s, s + 1), {focal}), session_id=sid, map_id="av2")
        for s in range(45, 50)
    ]
    assert [r.cache for r in results] == ["miss", "hit", "hit", "hit", "hit"]
    assert [r.by_agent()[focal].history_steps for r in results] == [1, 2, 3, 4, 5]
    assert all(r.session_id == sid for r in results)
    # an agent with no points: the session's cache holds its history
    cached = client.predict([Agent(focal)], session_id=sid, map_id="av2")
    assert cached.by_agent()[focal].history_steps == 5
    assert cached.timestamp == pytest.approx(4.9)


def test_compare_returns_both_models_and_their_distance(client, av2_scene) -> None:
    scene, focal = av2_scene, focal_id(av2_scene)
    result = client.compare(agents_of(scene, range(50), {focal, "AV"}), map_id="av2")
    assert isinstance(result, CompareResult) and sorted(result.results) == ["hivt", "pop"]
    assert [d.agent_id for d in result.distances] == [focal, "AV"]
    for d in result.distances:
        a = result.results["hivt"].by_agent()[d.agent_id].top.trajectory
        b = result.results["pop"].by_agent()[d.agent_id].top.trajectory
        gap = np.linalg.norm(a - b, axis=-1)
        assert d.mean_distance_m == pytest.approx(gap.mean(), abs=1e-3)
        assert d.final_distance_m == pytest.approx(gap[-1], abs=1e-3)


def test_models_and_ab_report(client, registry) -> None:
    models = client.models()
    assert models.default_model == "pop" and set(models.ab_weights) == {"hivt", "pop"}
    by_name = models.by_name()
    assert {n: m.version for n, m in by_name.items()} == {
        n: e.version for n, e in registry.entries.items()
    }
    assert all(m.ready and m.modes == 6 and m.error is None for m in models.models)
    report = client.ab_report()
    assert set(report.by_model()) == {"hivt", "pop"} and report.weights == models.ab_weights
    assert all(arm.requests >= 0 for arm in report.arms)
    assert report.scope == "local"  # the fixture's server runs without Redis


def test_maps_put_get_delete(client, av2_scene) -> None:
    lanes = lanes_of(av2_scene)
    name = f"city #{uuid.uuid4().hex[:6]}"  # "#" and " ": the id is quoted into the path
    info = client.put_map(name, lanes)
    assert info.map_id == name and info.lanes == len(lanes)
    assert info.bounds is not None and len(info.bounds) == 4
    assert client.put_map(name, lanes) == info  # replaced (200), same content
    assert client.get_map(name) == info
    client.delete_map(name)
    with pytest.raises(NotFound) as missing:
        client.get_map(name)
    assert missing.value.status == 404 and missing.value.field == "map_id"
    with pytest.raises(NotFound):
        client.delete_map(name)
    with pytest.raises(InvalidRequest) as duplicate:
        client.put_map(name, [lanes[0], lanes[0]])
    assert duplicate.value.field == "lanes[1].id"


def test_an_invalid_request_raises_with_the_field_path(client) -> None:
    agent = Agent("a", history=[Point(0.0, 0.0, 0.0), Point(0.0, 1.0, 0.0)])
    with pytest.raises(InvalidRequest) as repeated:
        client.predict([agent])
    e = repeated.value
    assert e.status == 422 and e.code == "invalid_request"
    assert e.field == "agents[0].history[1].t" and e.field in [d.field for d in e.details]
    assert e.field in str(e)

    # a NaN is sent as it is, so that the service names the field holding it
    with pytest.raises(InvalidRequest) as nan:
        client.predict([Agent("a", history=[Point(0.0, float("nan"), 0.0)])])
    assert nan.value.field == "agents[0].history[0].x"
    with pytest.raises(NotFound) as unknown_map:
        client.predict([Agent("a", history=[Point(0.0, 0.0, 0.0)])], map_id="atlantis")
    assert unknown_map.value.field == "map_id"


def test_histories_go_packed_and_answers_come_packed(client, av2_scene) -> None:
    """The body the client sends: tracks (a history whose points give an optional field
    only in part goes as points), packed trajectories asked for; the typed result is the one
    of the point form's answer, and an error of a packed history names the caller's point."""
    seen = [Point(0.0, 1.0, 2.0, vx=1.0, vy=0.0), Point(0.1, 1.1, 2.0, vx=1.0, vy=0.0)]
    mixed = [Point(0.0, 1.0, 2.0, heading=0.5), Point(0.1, 1.1, 2.0)]
    body = PredictRequest([Agent("a", history=seen), Agent("b", history=mixed)]).to_json()
    assert body["agents"][0]["track"] == {
        "t": [0.0, 0.1], "x": [1.0, 1.1], "y": [2.0, 2.0], "vx": [1.0, 1.0], "vy": [0.0, 0.0]
    }  # fmt: skip
    assert "track" not in body["agents"][1] and len(body["agents"][1]["history"]) == 2
    assert body["packed_trajectories"] is True

    agents = agents_of(av2_scene, range(30, 50), {focal_id(av2_scene)})
    result = client.predict(agents, map_id="av2", num_modes=3)
    points = [
        {
            "id": a.id,
            "type": a.type,
            "history": [p.to_json() for p in a.history],
            "predict": a.predict,
        }
        for a in agents
    ]
    raw = client.predict_json({"agents": points, "map_id": "av2", "num_modes": 3})
    [p] = result.predictions
    expected = np.array([m["trajectory"] for m in raw["predictions"][0]["modes"]])
    np.testing.assert_array_equal(p.trajectories, expected)
    assert p.probabilities.tolist() == [m["probability"] for m in raw["predictions"][0]["modes"]]

    with pytest.raises(InvalidRequest) as late:
        client.predict([Agent("a", history=seen)], timestamp=0.05)
    assert late.value.field == "agents[0].history[1].t"
    assert late.value.message == "agents[0].history[1].t: 0.1 is after timestamp 0.05"


def gated_registry(loaded, gate: threading.Event):
    """A registry whose load() waits for ``gate``, then serves the shared loaded models: a
    real server that is still loading until the test opens the gate."""
    from pop.service.inference.registry import ModelRegistry

    class Gated(ModelRegistry):
        def load(self) -> None:
            gate.wait(30)
            self.entries = loaded.entries
            self.loaded = True

    return Gated(loaded.settings)


def test_a_503_while_the_models_load_is_retried_until_they_are_ready(registry) -> None:
    from pop.service.assembly import assemble
    from pop.service.ops.settings import Settings

    gate = threading.Event()
    service = assemble(Settings(), registry=gated_registry(registry, gate))
    with LiveServer(service, wait_ready=False) as live:
        with PredictionClient(live.url, retries=40, backoff=0.05, max_backoff=0.2) as client:
            assert not client.ready()
            with pytest.raises(Unavailable, match="loading"):
                client.wait_ready(timeout=0.3, interval=0.05)
            assert not client.models().by_name()["pop"].ready
            threading.Timer(0.5, gate.set).start()
            point = Point(0.0, 0.0, 0.0, vx=5.0, vy=0.0)
            result = client.predict([Agent("a", history=[point])], model="pop")
            assert result.model == "pop" and result.by_agent()["a"].history_steps == 1
            client.wait_ready(timeout=5)
        assert live.metric("pop_requests_total", route="/v1/predict", status="503") >= 1
        assert live.metric("pop_requests_total", route="/v1/predict", status="200") == 1


# -- retries, against a scripted server ----------------------------------------------------

MODELS = {"default_model": "pop", "ab_weights": {"hivt": 0.5, "pop": 0.5}, "models": []}
LOADING = {
    "error": "model_unavailable",
    "message": "model: model 'pop' is not available: still loading",
    "field": "model",
    "details": [{"field": "model", "message": "model 'pop' is not available: still loading"}],
}


@dataclass
class Reply:
    status: int  # HANG_UP: read the request, then close the connection without an answer
    body: object = None
    headers: dict[str, str] = field(default_factory=dict)
    delay_s: float = 0.0


HANG_UP = 0
PREDICTED = {
    "model": "pop", "model_version": "v", "session_id": None, "timestamp": 0.0,
    "time_step": 0.1, "predictions": [], "cache": "off",
}  # fmt: skip


class ScriptedServer:
    """A real HTTP server on loopback answering the n-th request with ``script[n]`` (the
    last reply repeats) and counting the requests it got."""

    def __init__(self, script: list[Reply], port: int | None = None) -> None:
        self.script = script
        self.attempts = 0
        owner = self

        class Handler(BaseHTTPRequestHandler):
            def _answer(self) -> None:
                self.rfile.read(int(self.headers.get("content-length") or 0))
                reply = owner.script[min(owner.attempts, len(owner.script) - 1)]
                owner.attempts += 1
                time.sleep(reply.delay_s)
                if reply.status == HANG_UP:  # what a server that shuts down may do
                    self.close_connection = True
                    self.connection.shutdown(socket.SHUT_RDWR)
                    return
                body = b"" if reply.body is None else json.dumps(reply.body).encode()
                if isinstance(reply.body, str):
                    body = reply.body.encode()
                try:
                    self.send_response(reply.status)
                    for k, v in {"content-type": "application/json", **reply.headers}.items():
                        self.send_header(k, v)
                    self.send_header("content-length", str(len(body)))
                    self.end_headers()
                    self.wfile.write(body)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up waiting (the timeout test)

            do_GET = do_POST = do_PUT = do_DELETE = _answer

            def log_message(self, *args: object) -> None:
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", port or 0), Handler)
        self.httpd.daemon_threads = True
        self.httpd.block_on_close = False  # a reply still sleeping must not hold the test
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        # a short poll: shutdown() waits for it
        self.thread = threading.Thread(target=self.httpd.serve_forever, args=(0.05,), daemon=True)

    def __enter__(self) -> ScriptedServer:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


def test_503_is_retried_honouring_retry_after_then_succeeds() -> None:
    script = [Reply(503, LOADING), Reply(503, LOADING, {"Retry-After": "1"}), Reply(200, MODELS)]
    with ScriptedServer(script) as stub, PredictionClient(stub.url, backoff=0.01) as client:
        started = time.monotonic()
        assert client.models().default_model == "pop"
        assert stub.attempts == 3
        assert time.monotonic() - started >= 1.0  # the second wait was the server's 1 s


def test_async_client_retries_the_same_way() -> None:
    script = [Reply(503, LOADING), Reply(503, LOADING), Reply(200, MODELS)]

    async def run(url: str) -> str:
        async with AsyncPredictionClient(url, backoff=0.01) as client:
            return (await client.models()).default_model

    with ScriptedServer(script) as stub:
        assert asyncio.run(run(stub.url)) == "pop" and stub.attempts == 3


def test_retries_give_up_with_the_services_error() -> None:
    with (
        ScriptedServer([Reply(503, LOADING)]) as stub,
        PredictionClient(stub.url, retries=2, backoff=0.01) as client,
    ):
        with pytest.raises(Unavailable) as e:
            client.models()
        assert stub.attempts == 3
        assert e.value.status == 503 and e.value.field == "model" and "loading" in str(e.value)


def test_a_retry_after_beyond_the_cap_is_not_waited_for() -> None:
    with (
        ScriptedServer([Reply(503, LOADING, {"Retry-After": "120"}), Reply(200, MODELS)]) as stub,
        PredictionClient(stub.url, max_backoff=2.0) as client,
    ):
        with pytest.raises(Unavailable):
            client.models()
        assert stub.attempts == 1


@pytest.mark.parametrize(
    "reply, error",
    [
        (Reply(422, {**LOADING, "error": "invalid_request", "field": "agents"}), InvalidRequest),
        (Reply(400, {**LOADING, "error": "malformed_request", "field": "body"}), InvalidRequest),
        (Reply(404, {**LOADING, "error": "not_found", "field": "map_id"}), NotFound),
        (
            Reply(500, {"error": "internal", "message": "internal error", "field": ""}),
            InternalError,
        ),
        (Reply(502, "<html>Bad Gateway</html>", {"content-type": "text/html"}), InternalError),
    ],
    ids=["422", "400", "404", "500", "502-html"],
)
def test_other_errors_are_never_retried(reply: Reply, error: type[ServiceError]) -> None:
    with (
        ScriptedServer([reply, Reply(200, MODELS)]) as stub,
        PredictionClient(stub.url, retries=3, backoff=0.01) as client,
    ):
        with pytest.raises(error) as e:
            client.predict([Agent("a", history=[Point(0.0, 0.0, 0.0)])])
        assert stub.attempts == 1 and e.value.status == reply.status
        if isinstance(reply.body, dict):
            assert e.value.field == reply.body["field"] and e.value.code == reply.body["error"]
        else:
            assert "Bad Gateway" in e.value.message


def test_a_connection_lost_before_the_answer_is_retried_for_idempotent_calls_only() -> None:
    """Issue 31, finding 3: a server that shut down closed connections on which a request
    was under way (ReadError, RemoteProtocolError); the SDK gave up. Predict, compare, the
    GETs and a map's PUT may run twice (replayed points are ignored): they are sent again.
    A DELETE that ran would answer 404 the second time: it is not."""
    agent = Agent("a", history=[Point(0.0, 0.0, 0.0)])
    with (
        ScriptedServer([Reply(HANG_UP), Reply(HANG_UP), Reply(200, PREDICTED)]) as stub,
        PredictionClient(stub.url, retries=3, backoff=0.01) as client,
    ):
        assert client.predict([agent]).model == "pop"
        assert stub.attempts == 3

    async def predict_async(url: str) -> str:
        async with AsyncPredictionClient(url, retries=3, backoff=0.01) as client:
            return (await client.predict([agent])).model

    with ScriptedServer([Reply(HANG_UP), Reply(200, PREDICTED)]) as stub:
        assert asyncio.run(predict_async(stub.url)) == "pop" and stub.attempts == 2
    with (
        ScriptedServer([Reply(HANG_UP), Reply(204)]) as stub,
        PredictionClient(stub.url, retries=3, backoff=0.01) as client,
    ):
        with pytest.raises(TransportError):
            client.delete_map("m")
        assert stub.attempts == 1
    with (
        ScriptedServer([Reply(HANG_UP)]) as stub,
        PredictionClient(stub.url, retries=2, backoff=0.01) as client,
    ):
        with pytest.raises(TransportError):  # out of retries: the last attempt's error
            client.models()
        assert stub.attempts == 3


def test_a_slow_answer_times_out_without_a_retry() -> None:
    with (
        ScriptedServer([Reply(200, MODELS, delay_s=2.0)]) as stub,
        PredictionClient(stub.url, timeout=0.3, retries=3) as client,
    ):
        started = time.monotonic()
        with pytest.raises(Timeout, match="no answer within 0.3 s"):
            client.models()
        assert time.monotonic() - started < 1.5 and stub.attempts == 1


def test_a_refused_connection_is_retried_until_the_server_is_up() -> None:
    port = free_port()
    with PredictionClient(f"http://127.0.0.1:{port}", retries=0) as client:
        with pytest.raises(TransportError, match="ConnectError"):
            client.models()
        assert not client.ready()

    later: list[ScriptedServer] = []  # the server, once it is up

    def start() -> None:
        later.append(ScriptedServer([Reply(200, MODELS)], port=port).__enter__())

    threading.Timer(0.3, start).start()
    try:
        with PredictionClient(
            f"http://127.0.0.1:{port}", retries=30, backoff=0.05, max_backoff=0.1
        ) as client:
            assert client.models().default_model == "pop"
        assert later[0].attempts == 1
    finally:
        time.sleep(0.4)
        for s in later:
            s.__exit__()


def test_retry_policy_backoff_and_retry_after_parsing() -> None:
    import httpx

    policy = RetryPolicy(retries=5, backoff=0.1, max_backoff=0.5)
    refused = httpx.Response(503)
    delays = [policy.delay(n, refused) for n in range(5)]
    for n, d in enumerate(delays):
        cap = min(0.5, 0.1 * 2**n)
        assert d is not None and cap * 0.5 <= d <= cap
    assert policy.delay(5, refused) is None  # out of retries
    assert policy.delay(0, httpx.Response(500)) is None
    assert policy.delay(0, httpx.Response(429)) is None
    assert policy.delay(0, httpx.ReadTimeout("slow")) is None
    assert policy.delay(0, httpx.ReadTimeout("slow"), idempotent=True) is None  # may still run
    assert policy.delay(0, httpx.ReadError("reset")) is None
    assert policy.delay(0, httpx.RemoteProtocolError("closed"), idempotent=True) is not None
    assert policy.delay(0, httpx.ConnectError("refused")) is not None
    assert retry_after_s("3") == 3.0
    assert retry_after_s("Wed, 21 Oct 2015 07:28:10 GMT", now=1445412485.0) == 5.0
    assert retry_after_s("soon") is None and retry_after_s(None) is None


# -- pop-client ------------------------------------------------------------------------------


@pytest.fixture
def scene_file(tmp_path: Path, av2_scene) -> Path:
    body = {"agents": av2_agents(av2_scene, range(50), {focal_id(av2_scene)}), "map_id": "av2"}
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(body))
    return path


def test_cli_predict_prints_a_table_and_the_json(server, scene_file, av2_scene, capsys) -> None:
    focal = focal_id(av2_scene)
    argv = ["predict", str(scene_file), "--url", server.url, "--model", "hivt", "--num-modes", "3"]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("model hivt (") and "cache off" in out[0]
    assert out[1].split()[:3] == ["agent", "steps", "probabilities"]
    [row] = [line for line in out if line.startswith(focal)]
    cells = row.split()
    assert cells[1] == "50" and sum(float(p) for p in cells[2:5]) == pytest.approx(1.0, abs=0.02)

    sid = session()
    argv = ["predict", str(scene_file), "--url", server.url, "--session", sid, "--json"]
    assert cli.main(argv) == 0
    answer = json.loads(capsys.readouterr().out)
    assert answer["session_id"] == sid and answer["cache"] == "miss" and answer["model"] == "pop"
    assert len(answer["predictions"][0]["modes"][0]["trajectory"]) == 60


def test_cli_errors_name_the_field_and_set_the_exit_status(
    server, scene_file, tmp_path, capsys
) -> None:
    good = json.loads(scene_file.read_text())
    body = json.loads(scene_file.read_text())
    body["agents"][0]["history"][1]["t"] = body["agents"][0]["history"][0]["t"]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(body))
    assert cli.main(["predict", str(bad), "--url", server.url]) == 2
    err = capsys.readouterr().err
    assert err.startswith("pop-client: agents[0].history[1].t") and err.count("\n") == 1

    unknown_map = tmp_path / "unknown.json"
    unknown_map.write_text(json.dumps({**good, "map_id": "atlantis"}))
    assert cli.main(["predict", str(unknown_map), "--url", server.url]) == 2
    assert "map_id" in capsys.readouterr().err

    garbled = tmp_path / "garbled.json"
    garbled.write_text("{")
    assert cli.main(["predict", str(garbled), "--url", server.url]) == 2
    assert "not JSON" in capsys.readouterr().err
    assert cli.main(["predict", str(tmp_path / "absent.json"), "--url", server.url]) == 2
    assert "absent.json" in capsys.readouterr().err

    closed = f"http://127.0.0.1:{free_port()}"
    assert cli.main(["predict", str(scene_file), "--url", closed, "--retries", "0"]) == 1
    assert "ConnectError" in capsys.readouterr().err


def test_cli_models(server, capsys) -> None:
    assert cli.main(["models", "--url", server.url]) == 0
    out = capsys.readouterr().out
    rows = {line.split()[0]: line.split() for line in out.splitlines()[2:]}
    assert set(rows) == {"hivt", "pop"} and all(r[1] == "yes" for r in rows.values())
    assert cli.main(["models", "--url", server.url, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["default_model"] == "pop"


def test_the_installed_pop_client_command(server, scene_file) -> None:
    command = Path(sys.executable).with_name("pop-client")
    assert command.is_file(), "pip install -e . installs the pop-client script"
    done = subprocess.run(
        [str(command), "predict", str(scene_file), "--url", server.url, "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["predictions"][0]["history_steps"] == 50


def test_the_sdk_and_the_cli_import_nothing_of_the_service() -> None:
    code = (
        "import sys, pop.client, pop.client.cli; "
        "print(sorted({'.'.join(m.split('.')[:2]) for m in sys.modules} & "
        "{'pop.service', 'pop.model', 'torch', 'fastapi', 'pydantic'}))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"
