"""The HTTP API against real uvicorn servers on loopback, with the memory track store and
with a real Redis: predictions on a real AV2 scene, sessions, replays, TTL, isolation, bad
input, maps, compare, health, metrics and docs."""

from __future__ import annotations

import json
import shutil
import time
import uuid
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from tests.helpers.messages import packed
from tests.helpers.processes import LiveServer, serve, wait_until
from tests.helpers.scenes import av2_agents, av2_map

TENANT = "X-Pop-Tenant"
# small limits keep the over-limit requests small; the AV2 scene fits well within them
LIMITS = dict(
    max_agents=64,
    max_points=200,
    max_lanes=200,
    max_lane_points=100,
    max_body_bytes=512 << 10,
    tenant_header=TENANT,
)


def _start(registry, scene, **settings) -> Iterator[LiveServer]:
    with serve(registry, **LIMITS, **settings) as server:
        r = server.http.put("/v1/maps/av2", json=av2_map(scene))
        assert r.status_code == 201, r.text
        yield server


@pytest.fixture(scope="module")
def memory(registry, av2_scene) -> Iterator[LiveServer]:
    yield from _start(registry, av2_scene)


@pytest.fixture(scope="module")
def redis(registry, av2_scene, redis_server) -> Iterator[LiveServer]:
    yield from _start(registry, av2_scene, redis_url=redis_server.url)


@pytest.fixture(params=["memory", "redis"])
def server(request: pytest.FixtureRequest) -> LiveServer:
    return request.getfixturevalue(request.param)


def session() -> str:
    return f"test-{uuid.uuid4().hex[:8]}"


def focal_id(scene) -> str:
    return scene.agents.ids[scene.focal_index]


def trajectories(prediction: dict) -> np.ndarray:
    return np.array([m["trajectory"] for m in prediction["modes"]])


def probabilities(prediction: dict) -> np.ndarray:
    return np.array([m["probability"] for m in prediction["modes"]])


def only(response: dict) -> dict:
    [prediction] = response["predictions"]
    return prediction


# -- predictions -----------------------------------------------------------------------------


@pytest.mark.parametrize("model", ["hivt", "pop"])
def test_stateless_predict_on_a_real_av2_scene(memory, registry, av2_scene, model) -> None:
    scene = av2_scene
    body = {
        "model": model,
        "agents": av2_agents(scene, range(50), {focal_id(scene)}),
        "map": av2_map(scene),
    }
    response = memory.predict(body)
    assert response["model"] == model and response["cache"] == "off"
    assert response["model_version"] == registry.entries[model].version
    assert response["timestamp"] == pytest.approx(4.9) and response["time_step"] == 0.1
    prediction = only(response)
    assert prediction["agent_id"] == focal_id(scene) and prediction["history_steps"] == 50
    traj, prob = trajectories(prediction), probabilities(prediction)
    assert traj.shape == (6, 60, 2) and prob.sum() == pytest.approx(1.0)
    assert (np.diff(prob) <= 0).all()

    # the service's resampled scene gives what the model's door gives on the AV2 scene itself
    predictor = registry.entries[model].predictor
    [direct] = predictor.predict([scene], [np.array([scene.focal_index])])
    np.testing.assert_allclose(traj, direct.trajectories[0], atol=1e-3)
    np.testing.assert_allclose(prob, direct.probabilities[0], atol=1e-5)

    # the registered map, cropped around the agents, gives the same as the whole map inline
    by_id = memory.predict({**{k: v for k, v in body.items() if k != "map"}, "map_id": "av2"})
    np.testing.assert_allclose(trajectories(only(by_id)), traj, atol=1e-3)

    fewer = memory.predict({**body, "num_modes": 2})
    np.testing.assert_allclose(trajectories(only(fewer)), traj[:2], atol=1e-3)
    assert probabilities(only(fewer)).sum() == pytest.approx(1.0)


def test_a_session_fed_one_frame_per_call_matches_the_stateless_call(server, av2_scene) -> None:
    scene, sid = av2_scene, session()
    focal = focal_id(scene)

    def frame(step: int) -> dict:
        agents = av2_agents(scene, range(step, step + 1), {focal})
        return {"model": "pop", "session_id": sid, "map_id": "av2", "agents": agents}

    responses = [server.predict(frame(step)) for step in range(50)]
    assert [r["cache"] for r in responses[:2]] == ["miss", "hit"]
    assert [only(r)["history_steps"] for r in responses] == list(range(1, 51))

    stateless = server.predict(
        {"model": "pop", "map_id": "av2", "agents": av2_agents(scene, range(50), {focal})}
    )
    streamed = only(responses[-1])
    np.testing.assert_allclose(trajectories(streamed), trajectories(only(stateless)), atol=1e-3)
    np.testing.assert_allclose(probabilities(streamed), probabilities(only(stateless)), atol=1e-5)

    # replays: the last call again, an old one, and the last again: same answers, same cache
    again = server.predict(frame(49))
    np.testing.assert_allclose(trajectories(only(again)), trajectories(streamed), atol=1e-3)
    old = server.predict(frame(10))
    assert only(old)["history_steps"] == 11
    np.testing.assert_allclose(
        trajectories(only(old)), trajectories(only(responses[10])), atol=1e-3
    )
    check = server.predict(
        {
            "model": "pop",
            "session_id": sid,
            "map_id": "av2",
            "agents": [{"id": focal, "type": "vehicle", "history": []}],
        }
    )
    assert check["timestamp"] == pytest.approx(4.9) and only(check)["history_steps"] == 50


def test_idle_sessions_expire_and_requests_slide_the_ttl(registry, redis_server) -> None:
    with serve(registry, redis_url=redis_server.url, track_ttl_s=1.0) as server:
        sid = session()
        point = {"t": 0.0, "x": 1.0, "y": 2.0, "vx": 5.0, "vy": 0.0}
        agent = {"id": "1", "type": "vehicle", "history": [point]}
        empty = {"id": "1", "type": "vehicle", "history": []}
        assert server.predict({"session_id": sid, "agents": [agent]})["cache"] == "miss"
        for _ in range(3):
            time.sleep(0.5)
            kept = server.predict({"session_id": sid, "agents": [empty]})
            assert kept["cache"] == "hit" and only(kept)["history_steps"] == 1
        time.sleep(1.3)
        gone = server.predict({"session_id": sid, "agents": [empty]})
        assert gone["cache"] == "miss" and gone["predictions"] == []
        assert "holds none" in gone["skipped"][0]["reason"]


def test_sessions_and_tenants_are_isolated(server) -> None:
    sid = session()
    history = [{"t": 0.1 * k, "x": float(k), "y": 0.0} for k in range(5)]
    seeded = server.predict({"session_id": sid, "agents": [_agent("1", history)]})
    assert only(seeded)["history_steps"] == 5
    empty = [_agent("1", [])]
    for other_session, tenant in [(session(), None), (sid, "someone-else")]:
        headers = {TENANT: tenant} if tenant else {}
        other = server.predict({"session_id": other_session, "agents": empty}, headers=headers)
        assert other["cache"] == "miss" and other["predictions"] == [], (other_session, tenant)
    stateless = server.predict({"agents": [_agent("1", history[-1:])]})
    assert stateless["cache"] == "off" and only(stateless)["history_steps"] == 1
    own = server.predict({"session_id": sid, "agents": empty}, headers={TENANT: "default"})
    assert own["cache"] == "hit" and only(own)["history_steps"] == 5


def _agent(agent_id: str, history: list[dict], **extra: object) -> dict:
    return {"id": agent_id, "type": "vehicle", "history": history, **extra}


# -- bad input -------------------------------------------------------------------------------

P = {"t": 0.3, "x": 3.0, "y": 0.0}  # the next valid point of agent "a"
LANE = {"id": "l1", "centerline": [[0.0, 0.0], [50.0, 0.0]]}


def _with_b(**b: object) -> Callable[[dict], None]:
    def edit(body: dict) -> None:
        body["agents"][1].update(b)

    return edit


def _set(**fields: object) -> Callable[[dict], None]:
    return lambda body: body.update(fields)


def _track_b(**track: object) -> Callable[[dict], None]:
    """Agent "b" sends ``track`` (columns) instead of its history."""

    def edit(body: dict) -> None:
        del body["agents"][1]["history"]
        body["agents"][1]["track"] = track

    return edit


def _many_agents(body: dict) -> None:
    body["agents"] += [_agent(f"x{k}", [P]) for k in range(64)]


def _many_lanes(body: dict) -> None:
    body["map"] = {"lanes": [{**LANE, "id": f"l{k}"} for k in range(201)]}


BAD = {
    # name: (edit of a valid body, status, field named)
    "nan": (_with_b(history=[{**P, "x": float("nan")}]), 422, "agents[1].history[0].x"),
    "infinite": (_with_b(history=[{**P, "y": float("inf")}]), 422, "agents[1].history[0].y"),
    "huge": (_with_b(history=[{**P, "x": 1e300}]), 422, "agents[1].history[0].x"),
    "t_not_increasing": (
        _with_b(history=[P, {**P, "t": 0.3}]),
        422,
        "agents[1].history[1].t",
    ),
    "t_after_timestamp": (
        lambda body: body.update(timestamp=0.25),
        422,
        "agents[0].history[0].t",
    ),
    "unknown_type": (_with_b(type="spaceship"), 422, "agents[1].type"),
    "missing_y": (_with_b(history=[{"t": 0.3, "x": 1.0}]), 422, "agents[1].history[0].y"),
    "string_x": (_with_b(history=[{**P, "x": "east"}]), 422, "agents[1].history[0].x"),
    "unknown_field": (_with_b(history=[{**P, "z": 1.0}]), 422, "agents[1].history[0].z"),
    "vx_without_vy": (_with_b(history=[{**P, "vx": 1.0}]), 422, "agents[1].history[0].vy"),
    "duplicate_agent": (_with_b(id="a"), 422, "agents[1].id"),
    "no_agents": (_set(agents=[]), 422, "agents"),
    "too_many_agents": (_many_agents, 422, "agents"),
    "too_many_points": (
        _with_b(history=[{**P, "t": 0.01 * k} for k in range(201)]),
        422,
        "agents[1].history",
    ),
    "num_modes": (_set(num_modes=7), 422, "num_modes"),
    "unknown_model": (_set(model="gpt"), 422, "model"),
    "long_session": (_set(session_id="s" * 129), 422, "session_id"),
    "map_and_map_id": (_set(map={"lanes": [LANE]}, map_id="av2"), 422, "map_id"),
    "unknown_map": (_set(map_id="atlantis"), 404, "map_id"),
    "too_many_lanes": (_many_lanes, 422, "map.lanes"),
    "long_lane": (
        _set(map={"lanes": [{**LANE, "centerline": [[k, 0.0] for k in range(101)]}]}),
        422,
        "map.lanes[0].centerline",
    ),
    "empty_lane": (
        _set(map={"lanes": [{**LANE, "centerline": []}]}),
        422,
        "map.lanes[0].centerline",
    ),
    "duplicate_lane": (_set(map={"lanes": [LANE, LANE]}), 422, "map.lanes[1].id"),
    "lane_nan": (
        _set(map={"lanes": [{**LANE, "centerline": [[0.0, float("nan")]]}]}),
        422,
        "map.lanes[0].centerline[0][1]",
    ),
    # the same mistakes in a packed history: the paths name the column and the value
    "track_nan": (_track_b(t=[0.3], x=[float("nan")], y=[0.0]), 422, "agents[1].track.x[0]"),
    "track_t_not_increasing": (
        _track_b(t=[0.3, 0.3], x=[3.0, 3.0], y=[0.0, 0.0]),
        422,
        "agents[1].track.t[1]",
    ),
    "track_string_y": (_track_b(t=[0.3], x=[3.0], y=["north"]), 422, "agents[1].track.y[0]"),
    "track_vx_without_vy": (
        _track_b(t=[0.3], x=[3.0], y=[0.0], vx=[1.0]),
        422,
        "agents[1].track.vy[0]",
    ),
    "track_lengths": (_track_b(t=[0.3, 0.4], x=[3.0], y=[0.0, 0.0]), 422, "agents[1].track.x"),
    "track_missing_y": (_track_b(t=[0.3], x=[3.0]), 422, "agents[1].track.y"),
    "track_unknown_column": (
        _track_b(t=[0.3], x=[3.0], y=[0.0], z=[1.0]),
        422,
        "agents[1].track.z",
    ),
    "track_and_history": (
        _with_b(track={"t": [0.3], "x": [3.0], "y": [0.0]}),
        422,
        "agents[1].track",
    ),
    "track_too_long": (
        _track_b(t=[0.01 * k for k in range(201)], x=[0.0] * 201, y=[0.0] * 201),
        422,
        "agents[1].track",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_is_a_4xx_naming_the_field_and_leaves_the_cache_as_it_was(server, case) -> None:
    edit, status, field = BAD[case]
    sid = session()
    seed = [{"t": 0.1 * k, "x": float(k), "y": 0.0} for k in range(3)]
    assert only(server.predict({"session_id": sid, "agents": [_agent("a", seed)]}))
    inferences = server.metric("pop_inference_duration_seconds_count", model="pop")

    body = {"session_id": sid, "agents": [_agent("a", [P]), _agent("b", [P])]}
    edit(body)
    r = server.http.post("/v1/predict", content=json.dumps(body), headers=_JSON)
    assert r.status_code == status, r.text
    error = r.json()
    assert field in [d["field"] for d in error["details"]], error
    assert field in error["message"] and error["error"] in ("invalid_request", "not_found")
    assert server.metric("pop_inference_duration_seconds_count", model="pop") == inferences

    after = server.predict({"session_id": sid, "agents": [_agent("a", []), _agent("b", [])]})
    assert only(after)["agent_id"] == "a" and only(after)["history_steps"] == 3
    assert after["timestamp"] == pytest.approx(0.2)


_JSON = {"content-type": "application/json"}


def test_malformed_and_oversized_bodies(memory) -> None:
    r = memory.http.post("/v1/predict", content=b'{"agents": [', headers=_JSON)
    assert r.status_code == 400 and r.json()["field"] == "body"
    no_history = memory.http.post("/v1/predict", json={"agents": [_agent("a", [])]})
    assert no_history.status_code == 422
    assert no_history.json()["field"] == "agents[0].history"

    padding = {"agents": [_agent("a", [P])], "map": {"lanes": [LANE]}, "pad": "x" * (512 << 10)}
    big = memory.http.post("/v1/predict", json=padding)
    assert big.status_code == 413 and big.json()["error"] == "http_413"

    def chunks() -> Iterator[bytes]:  # no Content-Length: the server counts what arrives
        yield b'{"agents": [], "pad": "'
        for _ in range(64):
            yield b"x" * (16 << 10)
        yield b'"}'

    streamed = memory.http.post("/v1/predict", content=chunks(), headers=_JSON)
    assert streamed.status_code == 413 and "bytes" in streamed.json()["message"]
    assert memory.metric("pop_requests_total", route="/v1/predict", status="413") == 2


def test_unpredictable_agents_are_skipped_with_a_reason(memory) -> None:
    body = {
        "timestamp": 10.0,
        "agents": [
            _agent("now", [{"t": 9.9, "x": 0.0, "y": 0.0}, {"t": 10.0, "x": 1.0, "y": 0.0}]),
            _agent("stale", [{"t": 9.0, "x": 0.0, "y": 0.0}]),
            _agent("context", [{"t": 10.0, "x": 5.0, "y": 5.0}], predict=False),
        ],
    }
    response = memory.predict(body)
    assert [p["agent_id"] for p in response["predictions"]] == ["now"]
    [skipped] = response["skipped"]
    assert skipped["agent_id"] == "stale" and "1.000 s before now" in skipped["reason"]


# -- packed histories and answers ------------------------------------------------------------


def test_packed_histories_give_the_point_forms_answers(memory, av2_scene) -> None:
    """The AV2 scene with every history as track columns: the same predictions (predict and
    compare, stateless and through a session), and the packed answer holds the same numbers
    as the default one."""
    scene = av2_scene
    body = {"map_id": "av2", "agents": av2_agents(scene, range(50), set(scene.agents.ids))}
    points = memory.predict(body)
    track = memory.predict(packed(body))
    assert track == points and len(points["predictions"]) > 1

    columns = memory.predict({**packed(body), "packed_trajectories": True})
    assert {k: v for k, v in columns.items() if k != "predictions"} == {
        k: v for k, v in points.items() if k != "predictions"
    }
    for c, p in zip(columns["predictions"], points["predictions"], strict=True):
        assert (c["agent_id"], c["history_steps"]) == (p["agent_id"], p["history_steps"])
        assert [m["probability"] for m in c["modes"]] == [m["probability"] for m in p["modes"]]
        got = [np.stack([m["trajectory"]["x"], m["trajectory"]["y"]], -1) for m in c["modes"]]
        np.testing.assert_array_equal(np.array(got), trajectories(p))

    compared = memory.http.post("/v1/compare", json=packed(body)).json()
    assert compared == memory.http.post("/v1/compare", json=body).json()
    packed_compare = memory.http.post("/v1/compare", json={**body, "packed_trajectories": True})
    hivt = packed_compare.json()["results"]["hivt"]["predictions"][0]["modes"][0]["trajectory"]
    assert set(hivt) == {"x", "y"} and len(hivt["x"]) == 60

    # a session fed packed frames gets what one fed points gets
    focal = focal_id(scene)
    answers = []
    for form in (lambda b: b, packed):
        sid = session()
        for step in range(40, 50):
            frame = {"session_id": sid, "map_id": "av2"}
            frame["agents"] = av2_agents(scene, range(step, step + 1), {focal})
            last = memory.predict(form(frame))
        answers.append({k: v for k, v in last.items() if k != "session_id"})
    assert answers[0] == answers[1] and only(answers[0])["history_steps"] == 10


def test_the_openapi_document_describes_tracks_and_packed_trajectories(memory) -> None:
    schemas = memory.http.get("/openapi.json").json()["components"]["schemas"]
    track = schemas["AgentIn"]["properties"]["track"]
    assert {"$ref": "#/components/schemas/TrackIn"} in track["anyOf"] and track["description"]
    assert schemas["TrackIn"]["required"] == ["t", "x", "y"]
    assert set(schemas["TrackIn"]["properties"]) == {"t", "x", "y", "heading", "vx", "vy"}
    assert schemas["PredictRequest"]["properties"]["packed_trajectories"]["default"] is False
    trajectory = schemas["Mode"]["properties"]["trajectory"]["anyOf"]
    assert {"$ref": "#/components/schemas/TrajectoryColumns"} in trajectory


def _crowd(n: int, predicted: int) -> list[dict]:
    """``n`` agents 40 m apart, two points each; the first ``predicted`` are predicted."""
    return [
        _agent(
            f"c{k}",
            [{"t": 0.0, "x": 40.0 * k, "y": 0.0}, {"t": 0.1, "x": 40.0 * k + 1.0, "y": 0.0}],
            predict=k < predicted,
        )
        for k in range(n)
    ]


def test_the_default_limit_answers_1024_agents_and_refuses_1025(registry) -> None:
    from pop.service.ops.settings import Settings

    assert Settings().max_agents == 1024
    with serve(registry) as server:  # the default limits
        body = {"agents": _crowd(1024, 8)}
        answer = server.predict(body)
        assert [p["agent_id"] for p in answer["predictions"]] == [f"c{k}" for k in range(8)]
        assert server.predict(packed(body)) == answer
        over = server.http.post("/v1/predict", json=packed({"agents": _crowd(1025, 8)}))
        assert over.status_code == 422
        assert over.json()["field"] == "agents"
        assert over.json()["message"] == "agents: at most 1024 agents, got 1025"


# -- maps, compare, models, health, metrics, docs --------------------------------------------


def test_maps_register_replace_read_delete(memory, av2_scene) -> None:
    lanes = av2_map(av2_scene)
    created = memory.http.put("/v1/maps/city", json=lanes)
    assert created.status_code == 201
    info = created.json()
    assert info["map_id"] == "city" and info["lanes"] == len(av2_scene.lanes)
    assert info["points"] == len(av2_scene.lanes.points) and len(info["bounds"]) == 4
    assert memory.http.put("/v1/maps/city", json=lanes).status_code == 200
    assert memory.http.get("/v1/maps/city").json() == info
    bad = memory.http.put("/v1/maps/city", json={"lanes": [LANE, LANE]})
    assert bad.status_code == 422 and bad.json()["field"] == "lanes[1].id"
    garbled = memory.http.put("/v1/maps/city", content=b"{", headers=_JSON)
    assert garbled.status_code == 400
    assert memory.http.delete("/v1/maps/city").status_code == 204
    missing = memory.http.get("/v1/maps/city")
    assert missing.status_code == 404 and missing.json()["field"] == "map_id"


def test_compare_runs_both_models_and_measures_their_distance(memory, av2_scene) -> None:
    scene = av2_scene
    body = {"map_id": "av2", "agents": av2_agents(scene, range(50), {focal_id(scene), "AV"})}
    r = memory.http.post("/v1/compare", json=body)
    assert r.status_code == 200, r.text
    out = r.json()
    assert sorted(out["results"]) == ["hivt", "pop"]
    by_model = {m: {p["agent_id"]: p for p in v["predictions"]} for m, v in out["results"].items()}
    assert [d["agent_id"] for d in out["distances"]] == [focal_id(scene), "AV"]
    for d in out["distances"]:
        a = trajectories(by_model["hivt"][d["agent_id"]])[0]
        b = trajectories(by_model["pop"][d["agent_id"]])[0]
        gap = np.linalg.norm(a - b, axis=-1)
        assert d["mean_distance_m"] == pytest.approx(gap.mean(), abs=1e-3)
        assert d["final_distance_m"] == pytest.approx(gap[-1], abs=1e-3)


def test_models_health_metrics_and_docs(memory, registry) -> None:
    models = memory.http.get("/v1/models").json()
    assert models["default_model"] == "pop"
    assert {m["name"]: m["version"] for m in models["models"]} == {
        n: e.version for n, e in registry.entries.items()
    }
    assert all(m["ready"] and m["modes"] == 6 and m["manifest_metrics"] for m in models["models"])
    assert memory.http.get("/livez").json() == {"status": "alive"}
    ready = memory.http.get("/readyz").json()
    assert ready["status"] == "ready" and ready["track_store"] == {
        "kind": "memory",
        "reachable": True,
    }
    memory.predict({"model": "hivt", "agents": [_agent("a", [P])]})
    assert memory.metric("pop_requests_total", route="/v1/predict", model="hivt", status="200") >= 1
    assert memory.metric("pop_requests_total", route="/v1/predict", method="POST") >= 1
    assert memory.metric("pop_requests_total", route="/readyz", method="GET") >= 1
    assert memory.metric("pop_request_duration_seconds_count", route="/v1/predict") >= 1
    assert memory.metric("pop_model_ready", model="pop") == 1.0
    # the process's own metrics, for the operator's dashboards
    assert memory.metric("process_resident_memory_bytes") > 0
    assert memory.metric("process_cpu_seconds_total") > 0
    assert memory.metric("python_gc_collections_total", generation="0") >= 0
    spec = memory.http.get("/openapi.json").json()
    # no keys configured: the schemes are declared, no operation requires one
    assert set(spec["components"]["securitySchemes"]) == {"bearer", "apiKey"}
    assert spec["paths"]["/v1/predict"]["post"]["security"] == []
    assert {"/v1/predict", "/v1/compare", "/v1/maps/{map_id}", "/v1/ab/report"} <= set(
        spec["paths"]
    )
    assert memory.http.get("/docs").status_code == 200


def test_redis_cache_metrics_and_one_round_trip_per_request(redis, redis_server) -> None:
    sid = session()
    hits = redis.metric("pop_cache_lookups_total", result="hit")
    redis.predict({"session_id": sid, "agents": [_agent("a", [P])]})  # warm connection
    with redis_server.monitor() as lines:
        for k in range(5):
            point = {**P, "t": 0.4 + 0.1 * k}
            redis.predict(
                {"session_id": sid, "agents": [_agent("a", [point]), _agent("b", [point])]}
            )
    sent = [line for line in lines if " lua] " not in line]
    # the A/B scoreboard's once-a-second publication (pop/service/ab.py) may fall in the window:
    # it is no request's; every other command is one request's one script call
    merges = [line for line in sent if "pop:ab:" not in line]
    assert len(merges) == 5 and all('"evalsha"' in line.lower() for line in merges), sent
    assert redis.metric("pop_cache_lookups_total", result="hit") == hits + 5
    assert redis.http.get("/readyz").json()["track_store"] == {"kind": "redis", "reachable": True}


def test_an_unusable_checkpoint_keeps_the_service_unready_and_says_why(checkpoint_dir, tmp_path):
    from pop.service.assembly import assemble
    from pop.service.ops.settings import Settings

    source = Settings(checkpoint_dir=checkpoint_dir)
    for name in ("hivt", "pop"):
        shutil.copy(source.checkpoint_path(name), tmp_path / f"{name}.pt")
        shutil.copy(source.checkpoint_path(name).with_suffix(".json"), tmp_path / f"{name}.json")
    with open(tmp_path / "pop.pt", "r+b") as f:  # one flipped byte
        f.seek(100)
        byte = f.read(1)
        f.seek(100)
        f.write(bytes([byte[0] ^ 0xFF]))
    with LiveServer(assemble(Settings(checkpoint_dir=tmp_path)), wait_ready=False) as server:
        assert wait_until(lambda: server.http.get("/readyz").json()["status"] != "loading", 60)
        ready = server.http.get("/readyz")
        assert ready.status_code == 503 and ready.json()["status"] == "failed"
        error = ready.json()["models"]["pop"]["error"]
        # the file by its name and the reason in the service's words: no directory
        assert error.startswith("checkpoint pop.pt: sha256") and str(tmp_path) not in error
        assert ready.json()["models"]["hivt"]["ready"]
        listed = {m["name"]: m for m in server.http.get("/v1/models").json()["models"]}
        assert listed["pop"]["path"] == "pop.pt" and listed["pop"]["error"] == error
        assert listed["hivt"]["path"] == "hivt.pt"
        refused = server.http.post(
            "/v1/predict", json={"model": "pop", "agents": [_agent("a", [P])]}
        )
        assert refused.status_code == 503 and "sha256" in refused.json()["message"]
        assert str(tmp_path) not in refused.text
        served = server.predict({"model": "hivt", "agents": [_agent("a", [P])]})
        assert served["model"] == "hivt"


def test_every_answer_carries_a_request_id_and_logs_name_it(memory) -> None:
    """x-request-id: the client's own when usable, a fresh one otherwise, on errors too."""
    import logging

    from pop.service.ops import request_ids

    fresh = memory.http.get("/readyz").headers["x-request-id"]
    assert len(fresh) == 32 and fresh != memory.http.get("/readyz").headers["x-request-id"]
    kept = memory.http.post(
        "/v1/predict", json={"agents": []}, headers={"x-request-id": "car-17:42"}
    )
    assert kept.status_code == 422 and kept.headers["x-request-id"] == "car-17:42"
    replaced = memory.http.get("/livez", headers={"x-request-id": "bad id\twith spaces"})
    assert replaced.headers["x-request-id"] != "bad id\twith spaces"
    assert len(replaced.headers.get_list("x-request-id")) == 1
    record = logging.LogRecord("pop", logging.INFO, __file__, 1, "loaded", None, None)
    token = request_ids.current.set("car-17:42")
    try:
        assert request_ids.RequestIdFilter().filter(record) and record.request_id == "car-17:42"
    finally:
        request_ids.current.reset(token)
    request_ids.RequestIdFilter().filter(record)
    assert record.request_id == "-"
