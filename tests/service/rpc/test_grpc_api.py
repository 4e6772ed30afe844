"""The gRPC face against the real server of ``pop serve`` (uvicorn hosting grpc.aio) on
loopback ports, with the raw generated stubs: parity with HTTP, status codes, streaming,
deadlines and cancellation, health, reflection, limits, and a SIGTERM drain of a real
``pop serve`` process."""

from __future__ import annotations

import filecmp
import json
import shutil
import signal
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import grpc
import numpy as np
import pytest
from google.rpc import error_details_pb2
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from grpc_status import rpc_status

from pop.v1 import prediction_pb2 as pb
from pop.v1 import prediction_pb2_grpc as pb_grpc
from tests.helpers.messages import packed, request_message, track_path
from tests.helpers.paths import REPO
from tests.helpers.processes import LiveServer, ServeProcess, serve, wait_until
from tests.helpers.scenes import av2_agents, av2_map

SERVING = health_pb2.HealthCheckResponse.SERVING
NOT_SERVING = health_pb2.HealthCheckResponse.NOT_SERVING


# -- JSON bodies (the HTTP contract) as messages -----------------------------------------------


def mode_arrays(prediction: pb.AgentPrediction) -> tuple[np.ndarray, np.ndarray]:
    traj = np.array([np.reshape(m.trajectory, (-1, 2)) for m in prediction.modes])
    return traj, np.array([m.probability for m in prediction.modes])


def json_arrays(prediction: dict) -> tuple[np.ndarray, np.ndarray]:
    traj = np.array([m["trajectory"] for m in prediction["modes"]])
    return traj, np.array([m["probability"] for m in prediction["modes"]])


# -- fixtures ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def live(registry, av2_scene) -> Iterator[LiveServer]:
    with serve(registry, max_body_bytes=512 << 10) as server:
        assert server.http.put("/v1/maps/av2", json=av2_map(av2_scene)).status_code == 201
        yield server


@pytest.fixture(scope="module")
def stub(live) -> Iterator[pb_grpc.PredictionServiceStub]:
    with grpc.insecure_channel(live.grpc_target) as channel:
        yield pb_grpc.PredictionServiceStub(channel)


def session() -> str:
    return f"grpc-{uuid.uuid4().hex[:8]}"


def focal_id(scene) -> str:
    return scene.agents.ids[scene.focal_index]


def frames(
    scene, sid: str, steps: range, focal: str, packed_tracks: bool = False
) -> Iterator[pb.StreamFrame]:
    """The scene replayed as a sensor stream: each frame carries the one point per agent
    seen at that step (``packed_tracks``: as a one-value ``Track``)."""
    for step in steps:
        body = {
            "model": "pop",
            "session_id": sid,
            "timestamp": round(step * 0.1, 6),
            "map_id": "av2",
            "agents": av2_agents(scene, range(step, step + 1), {focal}),
        }
        if packed_tracks:
            body = packed(body)
        yield pb.StreamFrame(sequence=step, request=request_message(body))


def rpc_error(call, *args, **kwargs) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as caught:
        call(*args, **kwargs)
    return caught.value


# -- the contract ------------------------------------------------------------------------------


def test_committed_stubs_match_the_proto_sources(tmp_path: Path) -> None:
    sys.path.insert(0, str(REPO / "proto"))
    try:
        from generate import generate
    finally:
        sys.path.pop(0)
    fresh = generate(tmp_path)
    assert fresh, "protoc generated nothing"
    for path in fresh:
        committed = REPO / "clients" / path.relative_to(tmp_path)
        assert committed.is_file(), f"{committed} missing: run make proto"
        assert filecmp.cmp(path, committed, shallow=False), f"{committed} is stale: make proto"


def test_http_and_grpc_give_the_same_predictions(live, stub, av2_scene) -> None:
    scene = av2_scene
    body = {
        "model": "hivt",
        "num_modes": 3,
        "map": av2_map(scene),
        "agents": av2_agents(scene, range(20, 50), set(scene.agents.ids)),
    }
    over_http = live.predict(body)
    over_grpc = stub.Predict(request_message(body))
    assert (over_grpc.model, over_grpc.cache) == ("hivt", "off")
    assert over_grpc.model_version == over_http["model_version"]
    assert over_grpc.timestamp == pytest.approx(over_http["timestamp"])
    assert len(over_grpc.predictions) == len(over_http["predictions"]) > 1
    for g, h in zip(over_grpc.predictions, over_http["predictions"], strict=True):
        assert (g.agent_id, g.history_steps) == (h["agent_id"], h["history_steps"])
        assert (g.assumed_type if g.HasField("assumed_type") else None) == h["assumed_type"]
        g_traj, g_prob = mode_arrays(g)
        h_traj, h_prob = json_arrays(h)
        assert g_traj.shape == (3, 60, 2)
        np.testing.assert_allclose(g_traj, h_traj, atol=1e-6)
        np.testing.assert_allclose(g_prob, h_prob, atol=1e-9)

    compared = stub.Compare(request_message(body))
    over_http = live.http.post("/v1/compare", json=body).json()
    assert set(compared.results) == {"hivt", "pop"}
    for name in ("hivt", "pop"):
        for g, h in zip(
            compared.results[name].predictions,
            over_http["results"][name]["predictions"],
            strict=True,
        ):
            np.testing.assert_allclose(mode_arrays(g)[0], json_arrays(h)[0], atol=1e-6)
    assert [d.agent_id for d in compared.distances] == [
        d["agent_id"] for d in over_http["distances"]
    ]


def test_models_maps_and_ab_report(stub, av2_scene) -> None:
    models = stub.ListModels(pb.ListModelsRequest())
    assert {m.name for m in models.models} == {"hivt", "pop"}
    assert all(m.ready and m.modes == 6 for m in models.models)
    assert models.models[0].manifest_metrics["val"]["complete"]["minFDE6"] > 0
    map_id = f"m-{uuid.uuid4().hex[:6]}"
    lanes = request_message({"agents": [], "map": av2_map(av2_scene)}).map
    put = stub.PutMap(pb.PutMapRequest(map_id=map_id, map=lanes))
    assert put.created and put.info.lanes == len(lanes.lanes) and put.info.HasField("bounds")
    assert not stub.PutMap(pb.PutMapRequest(map_id=map_id, map=lanes)).created
    assert stub.GetMap(pb.GetMapRequest(map_id=map_id)).points == put.info.points
    stub.DeleteMap(pb.DeleteMapRequest(map_id=map_id))
    assert (
        rpc_error(stub.GetMap, pb.GetMapRequest(map_id=map_id)).code() == grpc.StatusCode.NOT_FOUND
    )
    report = stub.GetABReport(pb.GetABReportRequest())
    assert {a.model for a in report.arms} == {"hivt", "pop"}
    assert report.scope == "local"  # no REDIS_URL: this process's report


def test_reflection_lists_the_services(live) -> None:
    with grpc.insecure_channel(live.grpc_target) as channel:
        stub = reflection_pb2_grpc.ServerReflectionStub(channel)
        request = reflection_pb2.ServerReflectionRequest(list_services="")
        [answer] = list(stub.ServerReflectionInfo(iter([request])))
    names = {s.name for s in answer.list_services_response.service}
    assert {"pop.v1.PredictionService", "grpc.health.v1.Health"} <= names


BAD = {
    "nan": (
        {
            "agents": [
                {"id": "a", "type": "vehicle", "history": [{"t": 0, "x": float("nan"), "y": 0}]}
            ]
        },
        grpc.StatusCode.INVALID_ARGUMENT,
        "agents[0].history[0].x",
    ),
    "infinity": (
        {
            "agents": [
                {"id": "a", "type": "vehicle", "history": [{"t": 0, "x": 0, "y": float("inf")}]}
            ]
        },
        grpc.StatusCode.INVALID_ARGUMENT,
        "agents[0].history[0].y",
    ),
    "duplicate agent": (
        {"agents": [{"id": "a", "type": "vehicle", "history": [{"t": 0, "x": 0, "y": 0}]}] * 2},
        grpc.StatusCode.INVALID_ARGUMENT,
        "agents[1].id",
    ),
    "unknown type": (
        {"agents": [{"id": "a", "type": "tank", "history": [{"t": 0, "x": 0, "y": 0}]}]},
        grpc.StatusCode.INVALID_ARGUMENT,
        "agents[0].type",
    ),
    "time going back": (
        {
            "agents": [
                {
                    "id": "a",
                    "type": "vehicle",
                    "history": [{"t": 1, "x": 0, "y": 0}, {"t": 0.5, "x": 1, "y": 0}],
                }
            ]
        },
        grpc.StatusCode.INVALID_ARGUMENT,
        "agents[0].history[1].t",
    ),
    "no agents": ({"agents": []}, grpc.StatusCode.INVALID_ARGUMENT, "agents"),
    "unknown model": (
        {
            "model": "gpt",
            "agents": [{"id": "a", "type": "vehicle", "history": [{"t": 0, "x": 0, "y": 0}]}],
        },
        grpc.StatusCode.NOT_FOUND,
        "model",
    ),
    "unknown map": (
        {
            "map_id": "nowhere",
            "agents": [{"id": "a", "type": "vehicle", "history": [{"t": 0, "x": 0, "y": 0}]}],
        },
        grpc.StatusCode.NOT_FOUND,
        "map_id",
    ),
    "too many modes": (
        {
            "num_modes": 7,
            "agents": [{"id": "a", "type": "vehicle", "history": [{"t": 0, "x": 0, "y": 0}]}],
        },
        grpc.StatusCode.INVALID_ARGUMENT,
        "num_modes",
    ),
}


def _track(**columns: list[float]) -> dict:
    return {"agents": [{"id": "a", "type": "vehicle", "track": columns}]}


BAD |= {
    # the same mistakes in a packed Track: the paths name the column and the value
    "track nan": (
        _track(t=[0.0], x=[float("nan")], y=[0.0]),
        grpc.StatusCode.INVALID_ARGUMENT,
        "agents[0].track.x[0]",
    ),
    "track time going back": (
        _track(t=[1.0, 0.5], x=[0.0, 1.0], y=[0.0, 0.0]),
        grpc.StatusCode.INVALID_ARGUMENT,
        "agents[0].track.t[1]",
    ),
    "track lengths": (
        _track(t=[0.0, 0.1], x=[0.0, 1.0], y=[0.0]),
        grpc.StatusCode.INVALID_ARGUMENT,
        "agents[0].track.y",
    ),
    "track vx without vy": (
        _track(t=[0.0, 0.1], x=[0.0, 1.0], y=[0.0, 0.0], vx=[1.0, 1.0]),
        grpc.StatusCode.INVALID_ARGUMENT,
        "agents[0].track.vy[0]",
    ),
    "track and history": (
        {
            "agents": [
                {
                    "id": "a",
                    "type": "vehicle",
                    "history": [{"t": 0, "x": 0, "y": 0}],
                    "track": {"t": [0.0], "x": [0.0], "y": [0.0]},
                }
            ]
        },
        grpc.StatusCode.INVALID_ARGUMENT,
        "agents[0].track",
    ),
    "empty track": (_track(t=[], x=[], y=[]), grpc.StatusCode.INVALID_ARGUMENT, "agents[0].track"),
}


@pytest.mark.parametrize("case", BAD)
def test_bad_requests_get_a_status_naming_the_field(stub, case) -> None:
    body, code, field = BAD[case]
    error = rpc_error(stub.Predict, request_message(body))
    assert error.code() == code, error.details()
    assert error.details().startswith(field)
    assert dict(error.trailing_metadata())["pop-error-field"] == field


def test_odd_coordinates_and_oversized_messages(stub) -> None:
    agent = pb.Agent(id="a", type="vehicle", history=[pb.Point(t=0, x=0, y=0)])
    odd = pb.PredictRequest(
        agents=[agent], map=pb.Map(lanes=[pb.Lane(id="l", centerline=[0, 0, 1])])
    )
    error = rpc_error(stub.Predict, odd)
    assert error.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert error.details().startswith("map.lanes[0].centerline")
    # over POP_MAX_BODY_BYTES (512 KiB here) but under the transport's limit
    big = pb.PredictRequest(
        agents=[
            pb.Agent(
                id="a", type="vehicle", history=[pb.Point(t=i, x=i, y=0) for i in range(30000)]
            )
        ]
    )
    assert rpc_error(stub.Predict, big).code() == grpc.StatusCode.RESOURCE_EXHAUSTED


# -- the rich status of INVALID_ARGUMENT ------------------------------------------------------


def _point(t: float, x: float = 0.0) -> dict:
    return {"t": t, "x": x, "y": 0.0}


def _agents(*histories: tuple[str, list[dict]]) -> list[dict]:
    return [{"id": i, "type": "vehicle", "history": h} for i, h in histories]


# bodies with several mistakes each: found by the request core, by the schema, past the cap
MANY_MISTAKES = {
    "core": {
        "agents": _agents(
            ("a", [_point(1.0), _point(0.5, 1.0)]),
            ("a", [_point(0.0)]),
            ("c", [_point(0.0), _point(0.0005, 1.0)]),
        )
    },
    "schema": {"agents": _agents(("", [_point(0.0)]), ("b", [_point(0.0)])), "num_modes": 9},
    "past the cap": {
        "agents": _agents(*((f"a{i}", [_point(1.0), _point(0.5)]) for i in range(25)))
    },
}


def bad_request(error: grpc.RpcError) -> list[tuple[str, str]]:
    """The field violations of the call's ``google.rpc.Status`` (``grpc-status-details-bin``)."""
    status = rpc_status.from_call(error)  # checks its code and message against the call's
    assert status is not None, "no grpc-status-details-bin trailer"
    assert status.code == error.code().value[0]
    [detail] = status.details
    assert detail.Is(error_details_pb2.BadRequest.DESCRIPTOR)
    found = error_details_pb2.BadRequest()
    detail.Unpack(found)
    return [(v.field, v.description) for v in found.field_violations]


@pytest.mark.parametrize("case", MANY_MISTAKES)
@pytest.mark.parametrize("packed_tracks", [False, True], ids=["points", "tracks"])
def test_invalid_argument_lists_every_field_as_http_details_do(
    live, stub, case, packed_tracks
) -> None:
    body = packed(MANY_MISTAKES[case]) if packed_tracks else MANY_MISTAKES[case]
    answer = live.http.post("/v1/predict", json=body)
    assert answer.status_code == 422, answer.text
    over_http = [(d["field"], d["message"]) for d in answer.json()["details"]]
    assert len(over_http) > 1
    error = rpc_error(stub.Predict, request_message(body))
    assert error.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert bad_request(error) == over_http  # same fields, same order, same cap
    # the trailers of before are still there, unchanged
    trailers = dict(error.trailing_metadata())
    assert trailers["pop-error-field"] == over_http[0][0]
    assert trailers["pop-error-code"] == "invalid_request"
    assert error.details().startswith(over_http[0][0])
    if case == "past the cap":
        assert len(over_http) == 20  # pop.service.errors.MAX_REPORTED_ERRORS


def test_the_rich_status_fits_the_trailers_however_long_the_errors() -> None:
    """Twenty 64-character ids, each repeated (each error quotes it): the message names the
    first fields only, the rich status still every one, and both stay within the budget; ids
    of four-byte characters (twelve bytes each on the wire) keep the call answerable too."""
    from pop.service.errors import FieldError, RequestError
    from pop.service.rpc.status import TRAILER_BUDGET_BYTES, error_status

    for char, listed in (("x", 20), ("\N{GRINNING FACE}", 13)):
        errors = [
            FieldError(f"agents[{i}].id", f"duplicate id {char * 64!r} (agents[0])")
            for i in range(1, 21)
        ]
        message, status = error_status(RequestError(errors), grpc.StatusCode.INVALID_ARGUMENT)
        assert status is not None and status.message == message
        assert message.startswith(str(errors[0])) and message.endswith("more: see the details")
        found = error_details_pb2.BadRequest()
        status.details[0].Unpack(found)
        assert [v.field for v in found.field_violations] == [e.field for e in errors[:listed]]
        # on the wire: grpc-message percent-encoded, the status in base64
        wire = sum(1 if 0x20 <= b <= 0x7E and b != 0x25 else 3 for b in message.encode())
        assert wire + status.ByteSize() * 4 / 3 < TRAILER_BUDGET_BYTES


def test_odd_coordinate_lists_are_reported_under_the_cap(stub) -> None:
    agent = pb.Agent(id="a", type="vehicle", history=[pb.Point(t=0, x=0, y=0)])
    lanes = [pb.Lane(id=f"l{i}", centerline=[0, 0, 1]) for i in range(25)]
    error = rpc_error(stub.Predict, pb.PredictRequest(agents=[agent], map=pb.Map(lanes=lanes)))
    assert error.code() == grpc.StatusCode.INVALID_ARGUMENT
    fields = [field for field, _ in bad_request(error)]
    assert fields == [f"map.lanes[{i}].centerline" for i in range(20)]


def test_other_codes_carry_no_rich_status(stub) -> None:
    body = {"agents": _agents(("a", [_point(0.0)])), "map_id": "nowhere"}
    error = rpc_error(stub.Predict, request_message(body))
    assert error.code() == grpc.StatusCode.NOT_FOUND
    assert rpc_status.from_call(error) is None
    assert dict(error.trailing_metadata())["pop-error-field"] == "map_id"


# -- connections -------------------------------------------------------------------------------


def test_keepalive_and_connection_age_come_from_the_settings() -> None:
    from pop.service.ops.settings import Settings
    from pop.service.rpc.server import MIN_CLIENT_PING_INTERVAL_MS, server_options

    defaults = dict(server_options(Settings()))
    assert defaults["grpc.keepalive_time_ms"] == 30_000
    assert defaults["grpc.keepalive_timeout_ms"] == 10_000
    assert defaults["grpc.max_connection_age_ms"] == 300_000
    assert defaults["grpc.max_connection_age_grace_ms"] == 30_000
    # the SDK's keepalive pings (every 30 s, idle or not) are welcome
    assert defaults["grpc.keepalive_permit_without_calls"] == 1
    assert defaults["grpc.http2.min_ping_interval_without_data_ms"] == MIN_CLIENT_PING_INTERVAL_MS
    env = {
        "POP_GRPC_KEEPALIVE_TIME_S": "5",
        "POP_GRPC_KEEPALIVE_TIMEOUT_S": "2.5",
        "POP_GRPC_MAX_CONNECTION_AGE_S": "60",
        "POP_GRPC_MAX_CONNECTION_AGE_GRACE_S": "0.5",
    }
    options = dict(server_options(Settings.from_env(env)))
    assert options["grpc.keepalive_time_ms"] == 5000
    assert options["grpc.keepalive_timeout_ms"] == 2500
    assert options["grpc.max_connection_age_ms"] == 60_000
    assert options["grpc.max_connection_age_grace_ms"] == 500


def test_the_server_ends_a_connection_past_its_age_and_the_client_reconnects(registry) -> None:
    with (
        serve(registry, grpc_max_connection_age_s=0.5, grpc_max_connection_age_grace_s=0.2) as live,
        grpc.insecure_channel(live.grpc_target) as channel,
    ):
        states: list[grpc.ChannelConnectivity] = []
        channel.subscribe(states.append)
        stub = pb_grpc.PredictionServiceStub(channel)
        stub.ListModels(pb.ListModelsRequest(), timeout=5)
        # the channel reports its states from a thread of its own: wait for READY to arrive
        assert wait_until(lambda: grpc.ChannelConnectivity.READY in states, 5)
        ready = states.index(grpc.ChannelConnectivity.READY)
        # GOAWAY after 0.5 s (+-10 %): the channel drops to IDLE until its next call
        assert wait_until(lambda: grpc.ChannelConnectivity.IDLE in states[ready:], 5)
        assert stub.ListModels(pb.ListModelsRequest(), timeout=5).models
        channel.unsubscribe(states.append)


# -- packed histories and the answer option ---------------------------------------------------


def test_packed_tracks_give_the_point_forms_answers(live, stub, av2_scene) -> None:
    """Every history as a ``Track``: the same answer message as points; the HTTP answer with
    ``packed_trajectories`` holds the same numbers; on gRPC the option changes nothing."""
    scene = av2_scene
    body = {
        "model": "hivt",
        "num_modes": 3,
        "map_id": "av2",
        "agents": av2_agents(scene, range(20, 50), set(scene.agents.ids)),
    }
    points = stub.Predict(request_message(body))
    track = stub.Predict(request_message(packed(body)))
    assert track == points and len(points.predictions) > 1
    assert request_message(packed(body)).agents[0].HasField("track")
    assert stub.Predict(request_message({**packed(body), "packed_trajectories": True})) == points
    assert stub.Compare(request_message(packed(body))) == stub.Compare(request_message(body))

    columns = live.predict({**packed(body), "packed_trajectories": True})
    for g, h in zip(points.predictions, columns["predictions"], strict=True):
        assert g.agent_id == h["agent_id"]
        xy = [np.stack([m["trajectory"]["x"], m["trajectory"]["y"]], -1) for m in h["modes"]]
        np.testing.assert_allclose(mode_arrays(g)[0], np.array(xy), atol=1e-6)


def test_packed_and_point_messages_convert_and_fail_alike() -> None:
    """Random messages sent both ways (points, and the same values as a ``Track``), with odd
    numbers put in both: the same arrays, or the same errors at the packed paths."""
    from pop.service.assembly import assemble
    from pop.service.errors import ServiceError
    from pop.service.ops.settings import Settings
    from pop.service.rpc.convert import predict_request

    core = assemble(Settings(max_points=5)).core

    def outcome(body: dict) -> tuple[list, list[tuple[str, str]]]:
        """(the agents' arrays, []) or ([], the errors, sorted)."""
        try:
            parsed = predict_request(request_message(body))
            core.validate(parsed)
        except ServiceError as e:
            return [], sorted((f.field, f.message) for f in e.errors)
        return [a.points for a in parsed.agents], []

    rng = np.random.default_rng(3)
    odd = [float("nan"), float("inf"), 1e13, 101.0, -1e4, 7.0, 0.0]
    refused = 0
    for _ in range(300):
        agents = []
        for i in range(int(rng.integers(1, 4))):
            n = int(rng.choice([0, 1, 3]))
            t = np.round(10 + np.cumsum(rng.choice([0.1, 0.1, 0.0, -0.2], n)), 6)
            history = [{"t": float(v), "x": float(rng.normal()), "y": 0.0} for v in t]
            for p in history:
                p |= {"heading": 0.5, "vx": 1.0} if i % 2 else {}
            if history and rng.random() < 0.5:
                rng.choice(history)[str(rng.choice(["t", "x", "y"]))] = float(rng.choice(odd))
            agents.append({"id": f"a{i}", "type": "vehicle", "history": history})
        body: dict = {"agents": agents, "session_id": "s"}  # empty histories are fine
        if rng.random() < 0.3:
            body["timestamp"] = 10.2
        (arrays, errors), (packed_arrays, packed_errors) = outcome(body), outcome(packed(body))
        assert sorted((track_path(f), m) for f, m in errors) == packed_errors
        assert len(arrays) == len(packed_arrays)
        for a, b in zip(arrays, packed_arrays, strict=True):
            np.testing.assert_array_equal(a, b)
        refused += bool(errors)
    assert 50 < refused < 250  # both outcomes were compared


def test_a_stream_of_packed_frames_answers_as_one_of_points(stub, av2_scene) -> None:
    scene = av2_scene
    focal = focal_id(scene)
    points = list(stub.StreamPredict(frames(scene, session(), range(20), focal)))
    tracks = list(stub.StreamPredict(frames(scene, session(), range(20), focal, True)))
    assert [r.response.predictions[0].history_steps for r in tracks] == list(range(1, 21))
    for p, t in zip(points, tracks, strict=True):
        assert t.response.predictions == p.response.predictions
    # a refused packed frame names the value inside the frame
    bad = next(frames(scene, session(), range(1), focal, True))
    bad.request.agents[0].track.x[0] = float("inf")
    [refused] = list(stub.StreamPredict(iter([bad])))
    assert refused.error.field == "request.agents[0].track.x[0]"


def _crowd(n: int, predicted: int) -> pb.PredictRequest:
    """``n`` agents 40 m apart, two points each as a ``Track``; the first ``predicted`` are
    predicted."""
    return pb.PredictRequest(
        agents=[
            pb.Agent(
                id=f"c{k}",
                type="vehicle",
                predict=k < predicted,
                track=pb.Track(t=[0.0, 0.1], x=[40.0 * k, 40.0 * k + 1.0], y=[0.0, 0.0]),
            )
            for k in range(n)
        ]
    )


def test_the_default_limit_answers_1024_agents_and_refuses_1025(stub) -> None:
    answer = stub.Predict(_crowd(1024, 8))  # the live server keeps the default POP_MAX_AGENTS
    assert [p.agent_id for p in answer.predictions] == [f"c{k}" for k in range(8)]
    error = rpc_error(stub.Predict, _crowd(1025, 8))
    assert error.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert error.details() == "agents: at most 1024 agents, got 1025"
    assert dict(error.trailing_metadata())["pop-error-field"] == "agents"


def test_the_transport_takes_any_message_the_body_limit_allows(registry) -> None:
    """gRPC's message limit is the larger of POP_MAX_BODY_BYTES and POP_MAX_MAP_BYTES: a
    request under the body limit is not cut by the transport for being over the map's."""
    crowd = _crowd(1024, 1)
    assert 16 << 10 < crowd.ByteSize() < 512 << 10
    with (
        serve(registry, max_map_bytes=16 << 10, max_body_bytes=512 << 10) as server,
        grpc.insecure_channel(server.grpc_target) as channel,
    ):
        answer = pb_grpc.PredictionServiceStub(channel).Predict(crowd)
    assert [p.agent_id for p in answer.predictions] == ["c0"]


# -- streaming ---------------------------------------------------------------------------------


def test_a_replayed_av2_scene_streams_in_order_and_grows_the_history(live, stub, av2_scene) -> None:
    scene, sid = av2_scene, session()
    focal = focal_id(scene)
    # the client writes every frame at once: answers must still come one per frame, in order
    results = list(stub.StreamPredict(frames(scene, sid, range(50), focal)))
    assert [r.sequence for r in results] == list(range(50))
    assert all(r.WhichOneof("outcome") == "response" for r in results)
    assert [r.response.predictions[0].history_steps for r in results] == list(range(1, 51))
    assert [r.response.cache for r in results[:2]] == ["miss", "hit"]
    assert all(r.response.session_id == sid and r.server_ms > 0 for r in results)
    # the stream's last answer is the stateless answer from the whole history
    stateless = live.predict(
        {"model": "pop", "map_id": "av2", "agents": av2_agents(scene, range(50), {focal})}
    )
    last = results[-1].response.predictions[0]
    np.testing.assert_allclose(
        mode_arrays(last)[0], json_arrays(stateless["predictions"][0])[0], atol=1e-3
    )


def test_a_bad_frame_is_answered_with_an_error_and_changes_nothing(stub, av2_scene) -> None:
    scene = av2_scene
    focal = focal_id(scene)
    clean = list(stub.StreamPredict(frames(scene, session(), range(10), focal)))

    sid = session()
    good = list(frames(scene, sid, range(10), focal))
    nan = pb.StreamFrame()
    nan.CopyFrom(good[5])
    nan.sequence = 100
    nan.request.agents[0].history[0].x = float("nan")
    duplicate = pb.StreamFrame()
    duplicate.CopyFrom(good[5])
    duplicate.sequence = 101
    duplicate.request.agents.append(duplicate.request.agents[0])
    stale = pb.StreamFrame()
    stale.CopyFrom(good[2])
    stale.sequence = 102
    other = pb.StreamFrame()
    other.CopyFrom(good[5])
    other.sequence = 103
    other.request.session_id = "someone-else"
    sent = [*good[:5], nan, duplicate, stale, other, *good[5:]]
    results = list(stub.StreamPredict(iter(sent)))
    assert [r.sequence for r in results] == [f.sequence for f in sent]
    errors = {r.sequence: r.error for r in results if r.WhichOneof("outcome") == "error"}
    assert set(errors) == {100, 101, 102, 103}
    assert all(e.code == "INVALID_ARGUMENT" for e in errors.values())
    assert errors[100].field == "request.agents[0].history[0].x"
    assert errors[101].field.startswith("request.agents[") and errors[101].field.endswith("].id")
    assert errors[102].field == "request.timestamp"
    assert errors[103].field == "request.session_id"
    # the refused frames left no trace: the answers are those of the clean stream
    answered = [r for r in results if r.WhichOneof("outcome") == "response"]
    for a, b in zip(answered, clean, strict=True):
        assert a.response.predictions[0].history_steps == b.response.predictions[0].history_steps
        np.testing.assert_allclose(
            mode_arrays(a.response.predictions[0])[0],
            mode_arrays(b.response.predictions[0])[0],
            atol=1e-6,
        )


def streams_open(server: LiveServer) -> float:
    return server.metric("pop_grpc_streams_open")


def test_deadline_exceeded_and_cancelled_streams_leave_nothing_open(live, stub, av2_scene) -> None:
    scene = av2_scene
    focal = focal_id(scene)
    hold = threading.Event()

    def slow_frames(sid: str) -> Iterator[pb.StreamFrame]:
        yield from frames(scene, sid, range(3), focal)
        hold.wait(10)  # the client keeps the stream open without sending

    stream = stub.StreamPredict(slow_frames(session()), timeout=1.5)
    answered = []
    with pytest.raises(grpc.RpcError) as caught:
        for result in stream:
            answered.append(result.sequence)
    assert caught.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    assert answered == [0, 1, 2]
    assert wait_until(lambda: streams_open(live) == 0)

    stream = stub.StreamPredict(slow_frames(session()))
    assert next(stream).sequence == 0
    assert wait_until(lambda: streams_open(live) == 1)
    stream.cancel()
    assert wait_until(lambda: streams_open(live) == 0)
    hold.set()
    assert live.metric("pop_grpc_requests_total", method="StreamPredict", code="CANCELLED") >= 1
    # the server is fine afterwards
    assert len(list(stub.StreamPredict(frames(scene, session(), range(2), focal)))) == 2


def test_calls_past_the_concurrency_limit_are_refused(registry, av2_scene) -> None:
    hold = threading.Event()

    def held(sid: str) -> Iterator[pb.StreamFrame]:
        yield from frames(av2_scene, sid, range(1), focal_id(av2_scene))
        hold.wait(10)

    with serve(registry, grpc_max_concurrent_rpcs=1) as server:
        assert server.http.put("/v1/maps/av2", json=av2_map(av2_scene)).status_code == 201
        with grpc.insecure_channel(server.grpc_target) as channel:
            stub = pb_grpc.PredictionServiceStub(channel)
            stream = stub.StreamPredict(held(session()))
            assert next(stream).sequence == 0
            error = rpc_error(stub.ListModels, pb.ListModelsRequest())
            assert error.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            hold.set()
            stream.cancel()
            assert wait_until(lambda: _ok(stub))


def _ok(stub) -> bool:
    try:
        stub.ListModels(pb.ListModelsRequest())
        return True
    except grpc.RpcError:
        return False


# -- health and lifecycle ----------------------------------------------------------------------


def health(target: str, service: str = "") -> int:
    with grpc.insecure_channel(target) as channel:
        return (
            health_pb2_grpc.HealthStub(channel)
            .Check(health_pb2.HealthCheckRequest(service=service), timeout=5)
            .status
        )


def test_health_says_not_serving_until_the_models_are_ready(checkpoint_dir) -> None:
    from pop.service.assembly import assemble
    from pop.service.inference.registry import ModelRegistry
    from pop.service.ops.settings import Settings

    release = threading.Event()

    class SlowRegistry(ModelRegistry):
        """The real registry, whose loading waits for the test."""

        def load(self) -> None:
            release.wait(30)
            super().load()

    settings = Settings(checkpoint_dir=checkpoint_dir)
    service = assemble(settings, registry=SlowRegistry(settings))
    with (
        LiveServer(service, wait_ready=False) as server,
        grpc.insecure_channel(server.grpc_target) as ch,
    ):
        assert health(server.grpc_target) == NOT_SERVING
        assert health(server.grpc_target, "pop.v1.PredictionService") == NOT_SERVING
        stub = pb_grpc.PredictionServiceStub(ch)
        body = {"agents": [{"id": "a", "type": "vehicle", "history": [{"t": 0, "x": 0, "y": 0}]}]}
        error = rpc_error(stub.Predict, request_message(body))
        assert error.code() == grpc.StatusCode.UNAVAILABLE
        release.set()
        assert wait_until(lambda: health(server.grpc_target) == SERVING, 30)
        assert stub.Predict(request_message(body)).predictions


def test_an_unusable_checkpoint_keeps_grpc_not_serving(checkpoint_dir, tmp_path) -> None:
    from pop.model.checkpoint import sha256_of, shipped_checkpoint
    from pop.service.assembly import assemble
    from pop.service.ops.settings import Settings

    for name in ("hivt", "pop"):
        for suffix in (".pt", ".json"):
            shutil.copy(shipped_checkpoint(name).with_suffix(suffix), tmp_path)
    (tmp_path / "pop.pt").write_bytes(b"not a checkpoint")
    # its manifest vouches for it, so that torch itself has to fail reading it
    manifest = json.loads((tmp_path / "pop.json").read_text())
    manifest["sha256"] = sha256_of(tmp_path / "pop.pt")
    (tmp_path / "pop.json").write_text(json.dumps(manifest))
    with LiveServer(assemble(Settings(checkpoint_dir=tmp_path)), wait_ready=False) as server:
        assert wait_until(lambda: server.http.get("/readyz").json()["status"] == "failed", 30)
        time.sleep(0.2)
        assert health(server.grpc_target) == NOT_SERVING
        with grpc.insecure_channel(server.grpc_target) as channel:
            listed = pb_grpc.PredictionServiceStub(channel).ListModels(pb.ListModelsRequest())
        models = {m.name: m for m in listed.models}
        # the file's name and the reason in the service's words, not torch's error text
        assert models["pop"].path == "pop.pt" and models["hivt"].path == "hivt.pt"
        assert models["pop"].error == "checkpoint pop.pt: cannot be read as a checkpoint"


def test_sigterm_ends_open_streams_cleanly_and_the_process_exits(av2_scene, tmp_path) -> None:
    with ServeProcess(tmp_path / "serve.log") as served:
        proc, target = served.proc, served.grpc_target
        assert wait_until(lambda: _serving(target), 60), served.log()
        hold = threading.Event()
        scene, focal = av2_scene, focal_id(av2_scene)

        def open_frames() -> Iterator[pb.StreamFrame]:
            body = {
                "session_id": "drain",
                "timestamp": 4.9,
                "agents": av2_agents(scene, range(40, 50), {focal}),
            }
            yield pb.StreamFrame(sequence=1, request=request_message(body))
            hold.wait(30)

        with grpc.insecure_channel(target) as channel:
            stream = pb_grpc.PredictionServiceStub(channel).StreamPredict(open_frames())
            assert next(stream).response.predictions
            proc.send_signal(signal.SIGTERM)
            with pytest.raises(grpc.RpcError) as caught:
                next(stream)
            hold.set()
        assert caught.value.code() == grpc.StatusCode.UNAVAILABLE
        assert "shutting down" in caught.value.details()
        proc.wait(30)
        assert "Application shutdown complete" in served.log()


def test_cancelled_and_timed_out_streams_end_cleanly(av2_scene, tmp_path) -> None:
    """Issue 20, finding 8: a stream the client cancels, or whose 1-5 ms deadline passes,
    while the server waits for its next frame ends DEADLINE_EXCEEDED or CANCELLED, and the
    server logs nothing about it (it logged "Task exception was never retrieved ...
    StopAsyncIteration": the read of the next frame, left behind when the call ended)."""
    scene, focal = av2_scene, focal_id(av2_scene)
    with ServeProcess(tmp_path / "serve.log") as served:
        proc, target = served.proc, served.grpc_target
        assert wait_until(lambda: _serving(target), 60), served.log()
        codes = set()
        with grpc.insecure_channel(target) as channel:
            stub = pb_grpc.PredictionServiceStub(channel)
            for k in range(20):
                hold = threading.Event()

                def open_frames(sid: str, hold: threading.Event = hold) -> Iterator[pb.StreamFrame]:
                    yield from frames(scene, sid, range(1), focal)
                    hold.wait(30)

                stream = stub.StreamPredict(open_frames(session()))
                assert next(stream).sequence == 0
                stream.cancel()  # the server is waiting for the next frame
                hold.set()
                deadline_s = (1 + k % 5) / 1000
                try:
                    list(
                        stub.StreamPredict(
                            frames(scene, session(), range(3), focal), timeout=deadline_s
                        )
                    )
                    codes.add(grpc.StatusCode.OK)
                except grpc.RpcError as e:
                    codes.add(e.code())
        assert codes <= {
            grpc.StatusCode.OK,
            grpc.StatusCode.DEADLINE_EXCEEDED,
            grpc.StatusCode.CANCELLED,
        }, codes
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
        log = served.log()
    assert "Application shutdown complete" in log
    assert "never retrieved" not in log and "Traceback" not in log, log[-3000:]


def _serving(target: str) -> bool:
    try:
        return health(target) == SERVING
    except grpc.RpcError:
        return False


def test_every_call_answers_with_a_request_id(stub) -> None:
    """x-request-id in the initial metadata: the client's own when usable, else a new one."""
    _, call = stub.ListModels.with_call(pb.ListModelsRequest(), timeout=10)
    fresh = dict(call.initial_metadata())["x-request-id"]
    _, again = stub.ListModels.with_call(pb.ListModelsRequest(), timeout=10)
    assert len(fresh) == 32 and dict(again.initial_metadata())["x-request-id"] != fresh
    _, kept = stub.ListModels.with_call(
        pb.ListModelsRequest(), metadata=(("x-request-id", "car-17:42"),), timeout=10
    )
    assert dict(kept.initial_metadata())["x-request-id"] == "car-17:42"
    with pytest.raises(grpc.RpcError) as refused:
        stub.Predict(pb.PredictRequest(), metadata=(("x-request-id", "car-17:43"),), timeout=10)
    assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert dict(refused.value.initial_metadata())["x-request-id"] == "car-17:43"
