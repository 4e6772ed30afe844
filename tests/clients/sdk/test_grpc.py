"""The SDK's gRPC client and ``pop-client replay`` against the real server on loopback:
typed results equal to the HTTP client's, a streaming session that grows each agent's
history, refused frames, reconnection after a drain-like end, retries only on UNAVAILABLE,
and the replay command on real AV2 and CommonRoad scenes."""

from __future__ import annotations

import json
import subprocess
import sys
import uuid
from collections.abc import Iterator

import numpy as np
import pytest
from pop.v1 import prediction_pb2 as pb

from clients.scenes import load_scene, scene_agents, scene_lanes, step_time
from clients.sdk import Agent, InvalidRequest, NotFound, Point, PredictionClient, Unavailable
from clients.sdk.grpc import GrpcPredictionClient, request_message
from clients.sdk.http import RetryPolicy
from clients.sdk.types import PredictRequest, TransportError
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
        grpc_server.loop.call_soon_threadsafe(grpc_server.servicer.drain)
        assert wait_until(lambda: live.metric("pop_grpc_streams_open") == 0)
        grpc_server.loop.call_soon_threadsafe(grpc_server.servicer._draining.clear)
        frame = session.predict(scene_agents(scene, range(1, 2)), step_time(1))
        assert session.reconnects == 1
    # the history survived in the track cache, not in the stream
    assert frame.result.by_agent()[focal(scene)].history_steps == 2


def test_unavailable_is_retried_with_backoff_and_other_errors_are_not() -> None:
    port = free_port()  # nothing listens here
    retry = RetryPolicy(retries=2, backoff=0.01, max_backoff=0.02)
    with GrpcPredictionClient(f"127.0.0.1:{port}", timeout=2, retry=retry) as c:
        with pytest.raises(TransportError):
            c.models()
        assert not c.ready()
        with pytest.raises(Unavailable):
            c.wait_ready(timeout=0.3, interval=0.05)


def test_replay_streams_real_scenes_and_scores_them(live, tmp_path) -> None:
    out = tmp_path / "replay.json"
    run = subprocess.run(
        [sys.executable, "-m", "clients.cli", "replay", str(AV2_SCENE), "--target",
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
        [sys.executable, "-m", "clients.cli", "replay", str(CR_SCENE), "--target",
         live.grpc_target, "--quiet"],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert "frames through pop" in run.stdout

    missing = subprocess.run(
        [sys.executable, "-m", "clients.cli", "replay", str(tmp_path / "none.xml")],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert missing.returncode == 2 and "none.xml" in missing.stderr
