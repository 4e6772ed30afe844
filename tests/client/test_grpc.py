"""The SDK's gRPC client and ``pop-client replay`` against the real server on loopback:
typed results equal to the HTTP client's, a streaming session that grows each agent's
history, refused frames, reconnection after a drain-like end, retries only on UNAVAILABLE,
and the replay command on real AV2 and CommonRoad scenes."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from concurrent import futures

import grpc
import numpy as np
import pytest

from pop.client import (
    Agent,
    InvalidRequest,
    Lane,
    NotFound,
    Point,
    PredictionClient,
    Unavailable,
)
from pop.client.grpc import (
    KEEPALIVE_TIME_MS,
    GrpcPredictionClient,
    channel_options,
    request_message,
    service_config,
)
from pop.client.http import RetryPolicy
from pop.client.types import PredictRequest, Timeout, TransportError
from pop.replay.scenes import load_scene, scene_agents, scene_lanes, step_time
from pop.v1 import prediction_pb2 as pb
from pop.v1 import prediction_pb2_grpc as pb_grpc
from tests.helpers.paths import REPO
from tests.helpers.processes import LiveServer, free_port, serve, wait_until
from tests.helpers.scenes import AV2_SCENE

CR_SCENE = REPO / "tests" / "fixtures" / "commonroad" / "USA_Lanker-1_1_T-1.xml"


@pytest.fixture(scope="module")
def live(registry) -> Iterator[LiveServer]:
    with serve(registry) as server:
        yield server


@pytest.fixture(scope="module")
def client(live) -> Iterator[GrpcPredictionClient]:
    with GrpcPredictionClient(live.grpc_target, timeout=30) as c:
        yield c


@pytest.fixture(scope="module")
def scene():
    return load_scene(AV2_SCENE)


def focal(scene) -> str:
    return str(scene.agents.ids[scene.focal_index])


def test_grpc_and_http_clients_return_the_same_typed_results(live, client, scene) -> None:
    lanes = scene_lanes(scene.lanes)
    agents = scene_agents(scene, range(30, 50))
    over_grpc = client.predict(agents, model="pop", lanes=lanes, num_modes=3)
    with PredictionClient(live.url, timeout=30) as http:
        over_http = http.predict(agents, model="pop", lanes=lanes, num_modes=3)
    assert over_grpc.model == over_http.model == "pop"
    assert over_grpc.cache == "off" and over_grpc.session_id is None
    assert len(over_grpc.predictions) == len(over_http.predictions) > 1
    for g, h in zip(over_grpc.predictions, over_http.predictions, strict=True):
        assert g.agent_id == h.agent_id and g.history_steps == h.history_steps
        assert g.trajectories.shape == (3, 60, 2)
        np.testing.assert_allclose(g.trajectories, h.trajectories, atol=1e-6)
        assert g.probabilities.sum() == pytest.approx(1.0)

    compared = client.compare(agents, lanes=lanes)
    assert set(compared.results) == {"hivt", "pop"} and compared.distances
    models = client.models()
    assert {m.name for m in models.models} == {"hivt", "pop"}
    assert models.by_name()["pop"].manifest_metrics["val"]["complete"]["minFDE6"] > 0
    assert client.ready()
    map_id = f"sdk-{uuid.uuid4().hex[:6]}"
    info = client.put_map(map_id, lanes)
    assert info.lanes == len(lanes) and client.get_map(map_id).points == info.points
    client.delete_map(map_id)
    with pytest.raises(NotFound):
        client.get_map(map_id)
    report = client.ab_report()
    assert {a.model for a in report.arms} == {"hivt", "pop"} and report.scope == "local"


def test_both_clients_ask_for_and_read_the_planner_outputs(live, client, scene) -> None:
    """point_outputs and answer_shape from either client: headings (60,) and covariance
    matrices (60, 2, 2) of the service's [xx, xy, yy], the autoware shape's objects as
    typed paths; the same values from both transports, and those of the raw answer."""
    lanes = scene_lanes(scene.lanes)
    agents = scene_agents(scene, range(30, 50))
    outputs = ["heading", "covariance"]
    body = PredictRequest(agents, "pop", lanes=lanes, num_modes=2, point_outputs=outputs)
    assert body.to_json()["point_outputs"] == outputs and body.to_json()["packed_trajectories"]
    shaped = PredictRequest(agents, lanes=lanes, answer_shape="autoware").to_json()
    assert shaped["answer_shape"] == "autoware" and "packed_trajectories" not in shaped
    raw = live.predict({**body.to_json(), "packed_trajectories": False})
    common = dict(model="pop", lanes=lanes, num_modes=2)
    autoware = dict(point_outputs=["covariance"], answer_shape="autoware")
    with PredictionClient(live.url, timeout=30) as http:
        over_http = http.predict(agents, **common, point_outputs=outputs)
        objects_http = http.predict(agents, **common, **autoware)
    over_grpc = client.predict(agents, **common, point_outputs=outputs)
    objects_grpc = client.predict(agents, **common, **autoware)
    assert len(over_http.predictions) == len(raw["predictions"]) > 1
    for h, g, r in zip(over_http.predictions, over_grpc.predictions, raw["predictions"],
                       strict=True):  # fmt: skip
        for mh, mg, mr in zip(h.modes, g.modes, r["modes"], strict=True):
            assert mh.heading is not None and mh.covariance is not None
            assert mh.heading.shape == (60,) and mh.covariance.shape == (60, 2, 2)
            np.testing.assert_array_equal(mh.heading, mr["heading"])
            xx, xy, yy = np.array(mr["covariance"]).T
            np.testing.assert_array_equal(mh.covariance[:, 0, 0], xx)
            np.testing.assert_array_equal(mh.covariance[:, 0, 1], xy)
            np.testing.assert_array_equal(mh.covariance[:, 1, 0], xy)
            np.testing.assert_array_equal(mh.covariance[:, 1, 1], yy)
            np.testing.assert_array_equal(mg.heading, mh.heading)
            np.testing.assert_array_equal(mg.covariance, mh.covariance)
    plain = client.predict(agents, model="pop", lanes=lanes, num_modes=2)
    assert plain.predictions[0].modes[0].heading is None and not plain.objects
    assert not objects_http.predictions and not objects_grpc.predictions
    assert [o.agent_id for o in objects_http.objects] == [p.agent_id for p in over_http.predictions]
    for oh, og, p in zip(objects_http.objects, objects_grpc.objects, over_http.predictions,
                         strict=True):  # fmt: skip
        assert oh.agent_id == og.agent_id and oh.object_id == og.object_id
        assert len(oh.object_id) == 16 and oh.classification == og.classification
        assert oh.initial_pose == og.initial_pose
        for ph, pg, mode in zip(oh.predicted_paths, og.predicted_paths, p.modes, strict=True):
            assert ph.positions.shape == (61, 3) and ph.orientations.shape == (61, 4)
            assert ph.time_step == pg.time_step == pytest.approx(0.1)
            assert ph.confidence == pg.confidence == mode.probability
            np.testing.assert_array_equal(ph.positions[1:, :2], mode.trajectory)
            np.testing.assert_array_equal(ph.positions, pg.positions)
            np.testing.assert_array_equal(ph.orientations, pg.orientations)
            assert ph.covariance is not None and ph.covariance.shape == (61, 2, 2)
            np.testing.assert_array_equal(ph.covariance[1:], mode.covariance)
            np.testing.assert_array_equal(ph.covariance, pg.covariance)


def test_an_invalid_request_names_the_field(client) -> None:
    bad = [Agent("a", history=[Point(1.0, 0, 0), Point(0.5, 1, 0)])]
    with pytest.raises(InvalidRequest) as caught:
        client.predict(bad)
    assert caught.value.field == "agents[0].history[1].t"
    assert caught.value.status == "INVALID_ARGUMENT"
    assert caught.value.message.startswith("agents[0].history[1].t: 0.5 is not after")


def test_histories_go_as_tracks(client) -> None:
    """A history goes as a ``Track``; one whose points give an optional field only in part
    goes as points (a column cannot say that); the answers are the same."""
    seen = [Point(0.0, 1.0, 2.0, heading=0.0), Point(0.1, 1.5, 2.0, heading=0.0)]
    mixed = [Point(0.0, 1.0, 2.0, heading=0.0), Point(0.1, 1.5, 2.0)]
    message = request_message(PredictRequest([Agent("a", history=seen), Agent("b", history=mixed)]))
    a, b = message.agents
    assert a.HasField("track") and not a.history and list(a.track.x) == [1.0, 1.5]
    assert list(a.track.heading) == [0.0, 0.0] and not a.track.vx
    assert not b.HasField("track") and len(b.history) == 2
    as_points = pb.Agent(
        id="a", type="vehicle", history=[pb.Point(t=p.t, x=p.x, y=p.y, heading=0.0) for p in seen]
    )
    packed = client.stub.Predict(pb.PredictRequest(agents=[a]))
    assert packed == client.stub.Predict(pb.PredictRequest(agents=[as_points]))
    assert packed.predictions[0].history_steps == 2


def test_a_streaming_session_grows_each_agents_history(client, scene) -> None:
    map_id = f"sdk-{uuid.uuid4().hex[:6]}"
    client.put_map(map_id, scene_lanes(scene.lanes))
    sid = f"sdk-{uuid.uuid4().hex[:8]}"
    steps = {}
    with client.stream(sid, model="hivt", map_id=map_id, num_modes=2) as session:
        for step in range(30):
            frame = session.predict(scene_agents(scene, range(step, step + 1)), step_time(step))
            assert frame.sequence == step and frame.round_trip_ms >= frame.server_ms > 0
            assert frame.result.model == "hivt" and frame.result.session_id == sid
            steps[step] = frame.result.by_agent()[focal(scene)].history_steps
        # a refused frame raises, names the field, and the stream goes on unharmed
        with pytest.raises(InvalidRequest) as caught:
            session.predict(scene_agents(scene, range(29, 30)), step_time(29))
        assert caught.value.field == "request.timestamp"
        after = session.predict(scene_agents(scene, range(30, 31)), step_time(30))
    assert list(steps.values()) == list(range(1, 31))
    assert after.result.by_agent()[focal(scene)].history_steps == 31
    client.delete_map(map_id)


def test_a_session_reconnects_when_its_stream_is_ended_by_the_server(client, live, scene) -> None:
    sid = f"sdk-{uuid.uuid4().hex[:8]}"
    grpc_server = live.server.grpc
    with client.stream(sid, model="pop") as session:
        session.predict(scene_agents(scene, range(0, 1)), step_time(0))
        # what a draining server does to open streams: end them with UNAVAILABLE
        admission = grpc_server.admission
        grpc_server.loop.call_soon_threadsafe(admission.drain)
        assert wait_until(lambda: live.metric("pop_grpc_streams_open") == 0)
        grpc_server.loop.call_soon_threadsafe(admission._draining.clear)
        frame = session.predict(scene_agents(scene, range(1, 2)), step_time(1))
        assert session.reconnects == 1
    # the history survived in the track cache, not in the stream
    assert frame.result.by_agent()[focal(scene)].history_steps == 2


def test_a_frame_past_its_timeout_raises_and_the_next_frame_gets_its_own_answer(
    client, live, scene
) -> None:
    """Issue 20, finding 8: a frame not answered within ``frame_timeout`` is a Timeout
    (DEADLINE_EXCEEDED), and the session goes on. It kept the cancelled stream: the next frame
    got that stream's CANCELLED, or the late answer of the frame before ("answer 0 to frame
    1", INTERNAL)."""
    release = threading.Event()
    held = asyncio.run_coroutine_threadsafe(
        live.service.batcher.call(lambda: release.wait(30)), live.server.grpc.loop
    )  # the inference worker is busy: no frame is answered until it is released
    sid = f"sdk-{uuid.uuid4().hex[:8]}"
    with client.stream(sid, model="pop", frame_timeout=0.5) as session:
        with pytest.raises(Timeout) as caught:
            session.predict(scene_agents(scene, range(0, 1)), step_time(0))
        assert caught.value.status == "DEADLINE_EXCEEDED"
        release.set()
        held.result(10)
        session.frame_timeout = 30
        frame = session.predict(scene_agents(scene, range(1, 2)), step_time(1))
    assert frame.sequence == 1 and session.reconnects == 1
    assert frame.result.by_agent()[focal(scene)].history_steps == 2  # both frames' points


def test_unavailable_is_retried_with_backoff_and_other_errors_are_not() -> None:
    port = free_port()  # nothing listens here
    retry = RetryPolicy(retries=2, backoff=0.01, max_backoff=0.02)
    with GrpcPredictionClient(f"127.0.0.1:{port}", timeout=2, retry=retry) as c:
        with pytest.raises(TransportError):
            c.models()
        assert not c.ready()
        with pytest.raises(Unavailable):
            c.wait_ready(timeout=0.3, interval=0.05)


def test_an_invalid_request_lists_every_field_as_the_http_client_does(live, client) -> None:
    """The gRPC error's ``details`` come from the rich status (``google.rpc.BadRequest``):
    every field, in the order and with the messages the HTTP client's error has."""
    bad = [
        Agent("a", history=[Point(1.0, 0, 0), Point(0.5, 1, 0)]),
        Agent("a", history=[Point(0.0, 0, 0)]),
        Agent("c", history=[Point(0.0, 0, 0), Point(0.0005, 1, 0)]),
    ] + [Agent(f"d{i}", history=[Point(1.0, 0, 0), Point(0.5, 1, 0)]) for i in range(25)]
    for agents, count in ((bad[:3], 3), (bad, 20)):  # 20: the service's cap
        with pytest.raises(InvalidRequest) as over_grpc:
            client.predict(agents)
        with (
            PredictionClient(live.url, timeout=30) as http,
            pytest.raises(InvalidRequest) as over_http,
        ):
            http.predict(agents)
        assert len(over_grpc.value.details) == count
        assert over_grpc.value.details == over_http.value.details
        assert over_grpc.value.field == over_http.value.field == "agents[0].history[1].t"
        assert over_grpc.value.code == "invalid_request"
    assert [d.field for d in over_grpc.value.details[:3]] == [
        "agents[0].history[1].t",  # the caller's point form, not the track it was sent as
        "agents[1].id",
        "agents[2].history[1].t",
    ]


def test_a_refused_frame_lists_every_field_as_a_unary_call_does(client) -> None:
    """A stream's ``FrameError`` has always carried every field: the same list as the unary
    call's rich status, under the frame's ``request.`` prefix."""
    bad = [
        Agent("a", history=[Point(1.0, 0, 0), Point(0.5, 1, 0)]),
        Agent("a", history=[Point(0.0, 0, 0)]),
    ]
    with pytest.raises(InvalidRequest) as unary:
        client.predict(bad, timestamp=2.0)
    with (
        client.stream(f"sdk-{uuid.uuid4().hex[:8]}") as session,
        pytest.raises(InvalidRequest) as framed,
    ):
        session.predict(bad, 2.0)
    assert len(unary.value.details) == 2
    assert [(d.field, d.message) for d in framed.value.details] == [
        (f"request.{d.field}", d.message) for d in unary.value.details
    ]


def test_the_channel_keeps_alive_within_what_the_service_accepts() -> None:
    from pop.service.rpc.server import MIN_CLIENT_PING_INTERVAL_MS

    options = dict(channel_options(RetryPolicy()))
    assert options["grpc.keepalive_time_ms"] == KEEPALIVE_TIME_MS >= MIN_CLIENT_PING_INTERVAL_MS
    assert options["grpc.keepalive_permit_without_calls"] == 1
    assert options["grpc.enable_retries"] == 1
    [method] = json.loads(options["grpc.service_config"])["methodConfig"]
    assert {n["method"] for n in method["name"]} == {
        "Predict", "Compare", "ListModels", "PutMap", "GetMap", "DeleteMap", "GetABReport"
    }  # fmt: skip
    # the defaults of RetryPolicy: 3 retries from 0.2 s, doubling, at most 5 s apart
    assert method["retryPolicy"] == {
        "maxAttempts": 4,
        "initialBackoff": "0.2s",
        "maxBackoff": "5s",
        "backoffMultiplier": 2,
        "retryableStatusCodes": ["UNAVAILABLE"],
    }
    no_retries = json.loads(service_config(RetryPolicy(retries=0)))["methodConfig"][0]
    assert "retryPolicy" not in no_retries


def test_a_client_outlives_the_servers_connection_age(registry, scene) -> None:
    """The server ends each connection after POP_GRPC_MAX_CONNECTION_AGE_S (0.5 s here) and
    its grace (0.3 s); the same client's next unary call and the next frame of an open
    session are answered on a new connection."""
    with (
        serve(registry, grpc_max_connection_age_s=0.5, grpc_max_connection_age_grace_s=0.3) as live,
        GrpcPredictionClient(live.grpc_target, timeout=10) as c,
    ):
        states: list[grpc.ChannelConnectivity] = []
        c.channel.subscribe(states.append)
        assert c.models().models
        sid = f"sdk-{uuid.uuid4().hex[:8]}"
        with c.stream(sid, model="pop") as session:
            session.predict(scene_agents(scene, range(0, 1)), step_time(0))
            ready = states.index(grpc.ChannelConnectivity.READY)
            # GOAWAY, then, past the grace, the connection and the stream on it are closed
            assert wait_until(lambda: grpc.ChannelConnectivity.IDLE in states[ready:], 5)
            assert wait_until(lambda: not session._reader.is_alive(), 5)
            assert c.models().models
            frame = session.predict(scene_agents(scene, range(1, 2)), step_time(1))
            assert session.reconnects == 1
        assert frame.result.by_agent()[focal(scene)].history_steps == 2
        c.channel.unsubscribe(states.append)


class _Flaky(pb_grpc.PredictionServiceServicer):
    """A stand-in service that answers UNAVAILABLE to the first ``failures`` calls of each
    method (every call when None) and counts the attempts that reached it."""

    def __init__(self, failures: int | None, code: grpc.StatusCode = grpc.StatusCode.UNAVAILABLE):
        self.failures, self.code = failures, code
        self.attempts: dict[str, int] = {}

    def _attempt(self, method: str, context: grpc.ServicerContext) -> None:
        n = self.attempts[method] = self.attempts.get(method, 0) + 1
        if self.failures is None or n <= self.failures:
            context.abort(self.code, "models loading")

    def ListModels(self, request, context):
        self._attempt("ListModels", context)
        return pb.ListModelsResponse(default_model="pop")

    def PutMap(self, request, context):
        self._attempt("PutMap", context)
        return pb.PutMapResponse(info=pb.MapInfo(map_id=request.map_id), created=True)

    def StreamPredict(self, request_iterator, context):
        self._attempt("StreamPredict", context)
        yield from ()


def _flaky_server(service: _Flaky, port: int = 0) -> tuple[grpc.Server, int]:
    server = grpc.server(
        futures.ThreadPoolExecutor(4), options=[("grpc.max_receive_message_length", 64 << 20)]
    )
    pb_grpc.add_PredictionServiceServicer_to_server(service, server)
    port = server.add_insecure_port(f"127.0.0.1:{port}")
    server.start()
    return server, port


FAST = RetryPolicy(retries=3, backoff=0.01, max_backoff=0.05)


def test_the_service_config_retries_unavailable_unary_calls() -> None:
    service = _Flaky(failures=2)
    server, port = _flaky_server(service)
    try:
        with GrpcPredictionClient(f"127.0.0.1:{port}", timeout=5, retry=FAST) as c:
            assert c.models().default_model == "pop"
            assert service.attempts["ListModels"] == 3  # two refused, the third answered
            # a request past gRPC's default retry buffer (256 KiB) is retried as well
            lanes = [Lane(f"l{i}", [(float(j), 0.0) for j in range(200)]) for i in range(100)]
            assert c.put_map("city", lanes).map_id == "city"
            assert service.attempts["PutMap"] == 3
        # retries=3: four attempts, then the error
        service.failures, service.attempts = None, {}
        with GrpcPredictionClient(f"127.0.0.1:{port}", timeout=5, retry=FAST) as c:
            with pytest.raises(Unavailable) as caught:
                c.models()
            assert caught.value.status == "UNAVAILABLE" and service.attempts["ListModels"] == 4
        # no retries: one attempt
        service.attempts = {}
        with GrpcPredictionClient(f"127.0.0.1:{port}", retry=RetryPolicy(retries=0)) as c:
            with pytest.raises(Unavailable):
                c.models()
            assert service.attempts["ListModels"] == 1
    finally:
        server.stop(0)


def test_other_codes_and_streams_are_not_retried_by_the_service_config() -> None:
    service = _Flaky(failures=None, code=grpc.StatusCode.INVALID_ARGUMENT)
    server, port = _flaky_server(service)
    try:
        with GrpcPredictionClient(f"127.0.0.1:{port}", timeout=5, retry=FAST) as c:
            with pytest.raises(InvalidRequest):
                c.models()
            assert service.attempts["ListModels"] == 1
            # a stream refused with UNAVAILABLE is reopened by the session alone: one attempt
            # per opening (gRPC itself does not retry it), the first and three retries
            service.code = grpc.StatusCode.UNAVAILABLE
            with c.stream("s", model="pop") as session, pytest.raises(Unavailable):
                session.predict([Agent("a", history=[Point(0.0, 0, 0)])], 0.0)
            assert session.reconnects == 3
            assert wait_until(lambda: service.attempts["StreamPredict"] == 4, 2)
    finally:
        server.stop(0)


def test_a_call_is_retried_until_a_server_that_started_late_answers() -> None:
    """The first attempt finds nothing listening (the channel in TRANSIENT_FAILURE); the
    server starts; a later attempt of the same call is answered. The channel reconnects
    within 0.12 s; the retries wait up to 0.5, 1, 1 and 1 s."""
    port = free_port()
    retry = RetryPolicy(retries=4, backoff=0.5, max_backoff=1.0)
    with GrpcPredictionClient(f"127.0.0.1:{port}", timeout=8, retry=retry) as c:
        states: list[grpc.ChannelConnectivity] = []
        c.channel.subscribe(states.append)
        assert not c.ready()
        assert wait_until(lambda: grpc.ChannelConnectivity.TRANSIENT_FAILURE in states, 2)
        service = _Flaky(failures=0)
        server, _ = _flaky_server(service, port)
        try:
            started = time.monotonic()
            assert c.models().default_model == "pop"
            assert time.monotonic() - started < 5
        finally:
            server.stop(0)
        c.channel.unsubscribe(states.append)


def test_replay_streams_real_scenes_and_scores_them(live, tmp_path) -> None:
    out = tmp_path / "replay.json"
    run = subprocess.run(
        [sys.executable, "-m", "pop.client.cli", "replay", str(AV2_SCENE), "--target",
         live.grpc_target, "--model", "pop", "--json", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert run.stdout.count("frame ") == 50 and "minADE" in run.stdout
    result = json.loads(out.read_text())
    assert [f["step"] for f in result["frames"]] == list(range(50))
    [focal_score] = [s for s in result["scores"] if s["focal"]]
    assert focal_score["history_steps"] == 50 and focal_score["future_steps"] == 60
    assert 0 < focal_score["min_fde"] < 20

    run = subprocess.run(
        [sys.executable, "-m", "pop.client.cli", "replay", str(CR_SCENE), "--target",
         live.grpc_target, "--quiet"],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert "frames through pop" in run.stdout

    missing = subprocess.run(
        [sys.executable, "-m", "pop.client.cli", "replay", str(tmp_path / "none.xml")],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert missing.returncode == 2 and "none.xml" in missing.stderr
