"""The fast request and response paths give what the schemas give (pop/service/parse.py,
pop/service/resample.py's batched resampling, pop/service/results.py).

The columnar reader must accept only what ``PredictRequest`` accepts, read it the same way,
and leave every error's wording to pydantic: each mutation of a valid body below is parsed
both ways and the outcomes (the parsed arrays, or the error fields and messages) compared.
"""

from __future__ import annotations

import copy
import json
import random
import sys
from typing import Any

import numpy as np
import orjson
import pytest
from pydantic import ValidationError

from tests.helpers.paths import REPO

sys.path.insert(0, str(REPO / "bench"))
from scenes import request as standard_request  # noqa: E402

from pop.service.errors import ServiceError, from_pydantic  # noqa: E402
from pop.service.request.parse import (  # noqa: E402
    MapReader,
    ParsedRequest,
    from_schema,
    parse_body,
    parse_json,
    parse_plain,
)
from pop.service.request.planner import AgentsNow, autoware_paths, path_headings  # noqa: E402
from pop.service.request.resample import (  # noqa: E402
    complete_track,
    complete_tracks,
    history_times,
    resample,
    resample_tracks,
)
from pop.service.request.results import AgentModes, PredictResult  # noqa: E402
from pop.service.schemas import MapIn, PredictRequest, PredictResponse, Skipped  # noqa: E402
from tests.helpers.messages import packed, track_path  # noqa: E402


def small_body() -> dict[str, Any]:
    return {
        "model": "pop",
        "session_id": "s",
        "timestamp": 10.0,
        "num_modes": 3,
        "point_outputs": ["heading", "covariance"],
        "answer_shape": "modes",
        "agents": [
            {
                "id": "a",
                "type": "vehicle",
                "history": [
                    {"t": 9.8, "x": 0.0, "y": 0.0, "heading": 0.1, "vx": 1.0, "vy": 0.0},
                    {"t": 9.9, "x": 1, "y": 0.5},
                    {"t": 10.0, "x": 2.0, "y": 1.0, "heading": None, "vx": 2, "vy": -1},
                ],
            },
            {"id": "b", "type": "cyclist", "predict": False, "history": []},
        ],
        "map": {"lanes": [{"id": "l", "centerline": [[0, 0], [10.0, 0]]}]},
    }


def reference(body: Any) -> ParsedRequest | list[tuple[str, str]]:
    """What the schema alone makes of ``body``: the parsed request or the errors."""
    try:
        return from_schema(PredictRequest.model_validate(body))
    except ValidationError as e:
        return _errors(from_pydantic(e.errors()))


def ours(body: Any) -> ParsedRequest | list[tuple[str, str]]:
    try:
        return parse_body(body)
    except ServiceError as e:
        return _errors(e)


def _errors(e: ServiceError) -> list[tuple[str, str]]:
    return [(f.field, f.message) for f in e.errors]


def same(a: ParsedRequest | list, b: ParsedRequest | list) -> bool:
    if isinstance(a, list) or isinstance(b, list):
        return a == b
    head = ("model", "session_id", "timestamp", "map", "map_id", "num_modes",
            "packed_trajectories", "point_outputs", "answer_shape")  # fmt: skip
    if any(getattr(a, k) != getattr(b, k) for k in head) or len(a.agents) != len(b.agents):
        return False
    return all(
        (x.id, x.object_type, x.predict) == (y.id, y.object_type, y.predict)
        and x.points.shape == y.points.shape
        and np.array_equal(x.points, y.points, equal_nan=True)
        for x, y in zip(a.agents, b.agents, strict=True)
    )


def test_plain_bodies_take_the_columnar_reader_and_read_as_the_schema_does() -> None:
    for built in (small_body(), standard_request(), standard_request(session_id="x")):
        body = json.loads(json.dumps(built))  # as a JSON parser hands it over
        assert parse_plain(body) is not None
        assert same(ours(body), reference(body))
    # and through the JSON bytes, as HTTP receives them
    raw = json.dumps(standard_request()).encode()
    assert same(parse_json(raw), reference(json.loads(raw)))


ODD_VALUES: list[Any] = [
    "1.5", "x", True, False, None, float("nan"), float("inf"), -float("inf"), 1e13, -1e13,
    101.0, 7, 0, -1, 6.0, [], {}, [1.0], "", "a" * 65, "a" * 129, "VEHICLE", "vehicle",
    "pedestrian", "ab", "hivt", 10**30, "heading", "covariance", "autoware", "modes",
    ["heading"], ["heading", "speed"],
]  # fmt: skip


def _paths(value: Any, prefix: tuple = ()) -> list[tuple]:
    """Every path into a JSON value (dict keys and list indices)."""
    out = [prefix]
    if isinstance(value, dict):
        for k, v in value.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            out += _paths(v, (*prefix, i))
    return out


def _mutate(body: dict, rng: random.Random) -> dict:
    body = copy.deepcopy(body)
    path = rng.choice(_paths(body)[1:])
    *parents, last = path
    node: Any = body
    for p in parents:
        node = node[p]
    action = rng.random()
    if action < 0.15 and isinstance(node, dict):
        del node[last]
    elif action < 0.25 and isinstance(node, dict):
        node["unknown"] = 1.0
    else:
        node[last] = rng.choice(ODD_VALUES)
    return body


@pytest.mark.parametrize("seed", range(4))
def test_every_mutation_is_parsed_or_refused_as_the_schema_does(seed: int) -> None:
    rng = random.Random(seed)
    fast = 0
    for _ in range(400):
        body = _mutate(small_body(), rng)
        if rng.random() < 0.3:
            body = _mutate(body, rng)
        expected = reference(body)
        got = ours(body)
        assert same(got, expected), (body, got, expected)
        fast += parse_plain(body) is not None
    assert fast > 20  # the mutations that stay plain (e.g. 7 for 7.0) took the fast reader


def test_the_answer_options_are_read_and_refused_as_the_schema_does() -> None:
    """point_outputs and answer_shape: known values read alike, others refused at their
    path, and the autoware shape refuses packed trajectories (at packed_trajectories)."""
    base = small_body()
    cases = {
        "heading": ({"point_outputs": ["heading", "heading"]}, None),
        "none": ({"point_outputs": []}, None),
        "autoware": ({"answer_shape": "autoware", "packed_trajectories": False}, None),
        "unknown output": ({"point_outputs": ["heading", "speed"]}, "point_outputs[1]"),
        "not a list": ({"point_outputs": "heading"}, "point_outputs"),
        "unknown shape": ({"answer_shape": "ros"}, "answer_shape"),
        "packed autoware": (
            {"answer_shape": "autoware", "packed_trajectories": True},
            "packed_trajectories",
        ),
    }
    for name, (change, field) in cases.items():
        body = {**base, **change}
        got, expected = ours(body), reference(body)
        assert same(got, expected), (name, got, expected)
        if field is None:
            assert isinstance(got, ParsedRequest) and parse_plain(body) is not None, name
        else:
            assert isinstance(got, list) and got[0][0] == field, (name, got)
    parsed = parse_body({**base, "answer_shape": "autoware", "point_outputs": ["covariance"]})
    assert parsed.point_outputs == {"covariance"} and parsed.answer_shape == "autoware"
    assert parsed.wants_headings and parsed.wants_covariances  # autoware poses need headings
    plain = parse_body(
        {k: v for k, v in base.items() if k not in ("point_outputs", "answer_shape")}
    )
    assert plain.point_outputs == frozenset() and plain.answer_shape == "modes"
    assert not plain.wants_headings and not plain.wants_covariances
    [(field, message)] = ours({**base, "answer_shape": "autoware", "packed_trajectories": True})
    assert field == "packed_trajectories" and "no trajectories to pack" in message


def test_what_only_pydantic_parses_is_worded_by_pydantic() -> None:
    nan = b'{"agents": [{"id": "a", "type": "vehicle", "history": [{"t": NaN, "x": 0, "y": 0}]}]}'
    with pytest.raises(ServiceError) as e:
        parse_json(nan)
    assert e.value.errors[0].field == "agents[0].history[0].t"
    for broken in (b'{"agents": [', b"", b'{"agents": ' + b"[" * 5000 + b"]" * 5000 + b"}"):
        with pytest.raises(ServiceError) as e:
            parse_json(broken)
        assert e.value.code == "malformed_request" and e.value.errors[0].field == "body"


def _track(rng: np.random.Generator, now: float) -> np.ndarray:
    n = int(rng.integers(0, 25))
    t = np.unique(
        np.round(now + rng.choice([-1e6, -30.0, 0.0, 40.0], n) + rng.uniform(-6, 1, n), 3)
    )
    points = np.full((len(t), 6), np.nan)
    points[:, 0] = t
    points[:, 1:3] = rng.normal(0, 20, (len(t), 2))
    return complete_track(points, 0.5)


def test_batched_resampling_keeps_every_track_to_itself() -> None:
    """Tracks side by side (empty ones, ones far before or after the window, dense and
    sparse ones) resample as each does alone, for sorted and unsorted query times."""
    rng = np.random.default_rng(0)
    valid_steps = 0
    for trial in range(300):
        now = float(rng.choice([0.0, 1e6]))
        tracks = [_track(rng, now) for _ in range(int(rng.integers(1, 9)))]
        times = history_times(now) if trial % 2 else now + rng.uniform(-8, 8, 40)
        together = resample_tracks(tracks, times, 0.5, 0.3)
        for a, track in enumerate(tracks):
            alone = resample(track, times, 0.5, 0.3)
            for name in ("position", "heading", "velocity", "valid"):
                np.testing.assert_allclose(
                    getattr(together, name)[a], getattr(alone, name), rtol=0, atol=1e-9
                )
        valid_steps += int(together.valid.sum())
    assert valid_steps > 1000  # the tracks do reach the window, so values were compared


def test_batched_completion_keeps_every_track_to_itself() -> None:
    """Missing velocities and headings are derived per track, never from a neighbour in the
    track laid before or after it (empty tracks and lone points among them)."""
    rng = np.random.default_rng(1)
    for _ in range(300):
        tracks = []
        for _ in range(int(rng.integers(1, 7))):
            n = int(rng.choice([0, 1, 2, 5, 20]))
            points = np.full((n, 6), np.nan)
            points[:, 0] = np.sort(rng.uniform(0, 6, n))
            points[:, 1:3] = rng.normal(0, 5, (n, 2))
            points[rng.random(n) < 0.3, 3] = rng.normal()
            with_v = rng.random(n) < 0.4
            points[with_v, 4:6] = rng.normal(0, 2, (int(with_v.sum()), 2))
            tracks.append(points)
        for track, together in zip(tracks, complete_tracks(tracks, 0.5), strict=True):
            np.testing.assert_array_equal(together, complete_track(track.copy(), 0.5))


def _answer(assumed: list[str | None], skipped: list[Skipped]) -> tuple[PredictResult, np.ndarray]:
    """A result of three agents with random modes, and its trajectories."""
    rng = np.random.default_rng(0)
    traj, prob = rng.normal(0, 50, (3, 6, 60, 2)), rng.dirichlet(np.ones(6), 3)
    result = PredictResult(
        model="pop",
        model_version="v",
        session_id=None,
        timestamp=12.5,
        time_step=0.1,
        predictions=AgentModes.of(["a", "b", "c"], [50, 3, 1], assumed, traj, prob),
        skipped=skipped,
        cache="off",
    )
    return result, traj


def test_the_autoware_json_holds_the_paths_numbers_in_their_fields() -> None:
    """The autoware answer's poses, laid into a JSON template from one orjson pass, read back
    as the arrays they came from (awkward numbers too: -0.0, tiny, huge) and validate
    against the schema."""
    rng = np.random.default_rng(2)
    traj = rng.normal(0, 50, (3, 2, 60, 2))
    traj[0, 0, :4] = [[-0.0, 1e-7], [1e6, -1e-12], [123456.789, 5e-324], [0.1, 1 / 3]]
    modes = AgentModes.of(["a", "b", "c"], [50, 3, 1], [None] * 3, traj, np.full((3, 2), 0.5))
    now = AgentsNow.of(rng.normal(0, 50, (3, 2)), rng.uniform(-4, 4, 3), [0, 1, 9])
    modes.headings, modes.now = path_headings(modes.trajectories, now), now
    result = PredictResult("pop", "v", None, 12.5, 0.1, modes, [], "off", answer_shape="autoware")
    raw = result.json()
    PredictResponse.model_validate_json(raw)
    paths = autoware_paths(modes.trajectories, modes.headings, now, None)
    for i, obj in enumerate(orjson.loads(raw)["objects"]):
        for m, path in enumerate(obj["kinematics"]["predicted_paths"]):
            got = [
                [
                    p["position"]["x"],
                    p["position"]["y"],
                    p["orientation"]["z"],
                    p["orientation"]["w"],
                ]
                for p in path["path"]
            ]
            np.testing.assert_array_equal(got, paths.poses[i, m])
            assert all(p["position"]["z"] == 0.0 == p["orientation"]["x"] for p in path["path"])


def test_the_json_answer_is_the_documented_schema() -> None:
    result, traj = _answer([None, "vehicle", None], [Skipped(agent_id="d", reason="no history")])
    raw = result.json()
    value = orjson.loads(raw)
    # every field but those a request asks for (answer_shape, point_outputs) and the A/B
    # fallback, there only when an arm stood in for another
    assert set(value) == set(PredictResponse.model_fields) - {"objects", "ab_fallback_from"}
    answer = PredictResponse.model_validate_json(raw)
    assert set(value["predictions"][0]) == set(type(answer.predictions[0]).model_fields)
    mode = answer.predictions[0].modes[0]
    assert set(value["predictions"][0]["modes"][0]) == set(type(mode).model_fields) - {
        "heading",
        "covariance",
    }
    got = np.array([[m.trajectory for m in p.modes] for p in answer.predictions])
    np.testing.assert_array_equal(got, np.round(traj, 4))
    assert [p.history_steps for p in answer.predictions] == [50, 3, 1]
    assert [p.assumed_type for p in answer.predictions] == [None, "vehicle", None]
    assert answer.skipped[0].agent_id == "d"


def test_history_errors_in_order_and_never_across_agents() -> None:
    from pop.service.assembly import assemble
    from pop.service.ops.settings import Settings

    core = assemble(Settings(max_points=4)).core

    def agent(name: str, points: list[dict]) -> dict:
        return {"id": name, "type": "vehicle", "history": points}

    body = {
        "timestamp": 1.0,
        "agents": [
            agent("a", [{"t": 0.5, "x": 0, "y": 0}, {"t": 0.9, "x": 0, "y": 0, "vx": 1.0}]),
            # starts before "a" ends: no error, the agents' points are not one sequence
            agent(
                "b",
                [
                    {"t": 0.1, "x": 0, "y": 0},
                    {"t": 0.1, "x": 1, "y": 0},
                    {"t": 1.5, "x": 2, "y": 0, "vy": 0.0},
                ],
            ),  # fmt: skip
            agent("a", [{"t": 0.0, "x": 0, "y": 0}]),
            agent("c", [{"t": 0.1 * i, "x": 0, "y": 0} for i in range(5)]),
        ],
    }
    with pytest.raises(ServiceError) as e:
        core.validate(parse_body(body))
    assert _errors(e.value) == [
        ("agents[0].history[1].vy", "give vx and vy together"),
        (
            "agents[1].history[1].t",
            "0.1 is not after the previous point's t 0.1 "
            "(t must increase strictly, by more than 1 ms)",
        ),
        ("agents[1].history[2].vx", "give vx and vy together"),
        ("agents[1].history[2].t", "1.5 is after timestamp 1.0"),
        ("agents[2].id", "duplicate id 'a' (agents[0])"),
        ("agents[3].history", "at most 4 points, got 5"),
    ]


# -- packed histories (track columns) ------------------------------------------------------


def _random_body(rng: random.Random) -> dict[str, Any]:
    """A body whose agents give each optional field at all of their points or at none (what
    a track can say), with the history errors the core finds now and then: t not
    increasing, vx without vy, points after the timestamp, empty histories."""
    agents = []
    for i in range(rng.randint(1, 5)):
        n = rng.choice([0, 1, 2, 3, 6])
        t, history = 10.0, []
        heading, velocity = rng.random() < 0.5, rng.choice(["both", "both", "none", "vx"])
        for _ in range(n):
            t = round(t + rng.choice([0.1, 0.1, 0.05, 0.0, -0.2]), 6)
            point = {"t": t, "x": rng.uniform(-50, 50), "y": rng.choice([0, 1, -2.5])}
            if heading:
                point["heading"] = rng.uniform(-3, 3)
            if velocity != "none":
                point["vx"] = rng.uniform(-9, 9)
            if velocity == "both":
                point["vy"] = rng.uniform(-9, 9)
            history.append(point)
        agents.append({"id": f"a{i}", "type": "vehicle", "history": history})
    body: dict[str, Any] = {"agents": agents}
    if rng.random() < 0.5:
        body["session_id"] = "s"
    if rng.random() < 0.3:
        body["timestamp"] = 10.2
    return body


def _outcome(core, body: Any) -> ParsedRequest | list[tuple[str, str]]:
    """The parsed request, or the errors of parsing and then of the core's validation."""
    parsed = ours(body)
    if isinstance(parsed, list):
        return parsed
    try:
        core.validate(parsed)
    except ServiceError as e:
        return _errors(e)
    return parsed


def _same_forms(points: Any, packed: Any) -> None:
    """The point form's outcome and the packed form's: the same arrays, or the same errors
    with the packed form's paths (the packed form's errors come column by column, the point
    form's point by point: the same set)."""
    if isinstance(points, list) or isinstance(packed, list):
        assert isinstance(points, list) and isinstance(packed, list), (points, packed)
        assert sorted((track_path(f), m) for f, m in points) == sorted(packed)
        return
    assert same(points, packed)
    assert not any(a.packed for a in points.agents) and all(a.packed for a in packed.agents)


def test_packed_and_point_forms_read_and_fail_alike() -> None:
    """Random bodies and value mutations of them, each sent both ways: the same arrays (on
    both readers), else the same errors at the packed paths (``agents[i].track.t[j]``)."""
    from pop.service.assembly import assemble
    from pop.service.ops.settings import Settings

    core = assemble(Settings(max_points=5)).core
    rng = random.Random(7)
    fast = errors = 0
    for trial in range(1500):
        body = _random_body(rng)
        track = packed(body)
        if trial % 2:  # a value mutated in both forms: history[j][c] and track[c][j]
            i = rng.randrange(len(body["agents"]))
            columns = list(track["agents"][i]["track"])
            if not body["agents"][i]["history"]:
                continue
            j = rng.randrange(len(body["agents"][i]["history"]))
            column = rng.choice(columns)
            # a null is "not measured" in a point, and no value in a column: not compared
            value = rng.choice([v for v in ODD_VALUES if v is not None])
            body["agents"][i]["history"][j][column] = value
            track["agents"][i]["track"][column][j] = value
        expected = _outcome(core, body)
        _same_forms(expected, _outcome(core, track))
        # the packed form through the JSON bytes, as HTTP receives it (NaN: pydantic's parser)
        raw = json.dumps(track).encode()
        assert same(ours(track), _judged_json(raw))
        fast += parse_plain(track) is not None
        errors += isinstance(expected, list)
    assert fast > 300 and errors > 300  # both readers, both outcomes were compared


def _judged_json(raw: bytes) -> ParsedRequest | list[tuple[str, str]]:
    try:
        return parse_json(raw)
    except ServiceError as e:
        return _errors(e)


def _packed_small_body() -> dict[str, Any]:
    body = small_body()
    for p in body["agents"][0]["history"]:
        p.update(heading=0.5, vx=1.0, vy=0.0)
    return packed(body)


@pytest.mark.parametrize("seed", range(3))
def test_every_mutation_of_a_track_is_parsed_or_refused_as_the_schema_does(seed: int) -> None:
    """The columnar reader of tracks accepts only what the schema accepts (columns of other
    lengths, unknown or missing columns, a history beside the track, odd values anywhere)."""
    rng = random.Random(seed)
    fast = 0
    for _ in range(400):
        body = _packed_small_body()
        if rng.random() < 0.1:
            body["agents"][0]["history"] = []
        body = _mutate(body, rng)
        if rng.random() < 0.3:
            body = _mutate(body, rng)
        expected = reference(body)
        got = ours(body)
        assert same(got, expected), (body, got, expected)
        fast += parse_plain(body) is not None
    assert fast > 20


def test_track_errors_name_the_column_and_the_value() -> None:
    def agent(**track: Any) -> dict:
        return {"id": "a", "type": "vehicle", "track": track}

    cases = {
        "agents[0].track.x": agent(t=[0.0, 0.1], x=[0.0], y=[0.0, 0.0]),
        "agents[0].track.vy": agent(t=[0.0], x=[0.0], y=[0.0], vx=[1.0], vy=[1.0, 2.0]),
        "agents[0].track.y": agent(t=[0.0], x=[0.0]),
        "agents[0].track.z": agent(t=[0.0], x=[0.0], y=[0.0], z=[1.0]),
        "agents[0].track.t[1]": agent(t=[0.0, float("inf")], x=[0.0, 0.0], y=[0.0, 0.0]),
        "agents[0].track.heading[0]": agent(t=[0.0], x=[0.0], y=[0.0], heading=[1e3]),
        "agents[0].track": {**agent(t=[0.0], x=[0.0], y=[0.0]), "history": []},
    }
    for field, a in cases.items():
        with pytest.raises(ServiceError) as e:
            parse_body({"agents": [a]})
        assert e.value.errors[0].field == field, (field, e.value.errors)
    with pytest.raises(ServiceError) as e:
        parse_body({"agents": [cases["agents[0].track.x"]]})
    assert str(e.value) == (
        "agents[0].track.x: length 1, but t has length 2: every column has one value per time"
    )
    # null optional columns are absent ones; an empty track is an empty history
    parsed = parse_body({"agents": [agent(t=[0.0], x=[1.0], y=[2.0], heading=None, vx=None)]})
    np.testing.assert_array_equal(parsed.agents[0].points, [[0.0, 1.0, 2.0] + [np.nan] * 3])
    empty = parse_body({"session_id": "s", "agents": [agent(t=[], x=[], y=[])]})
    assert empty.agents[0].points.shape == (0, 6) and empty.agents[0].packed


def test_the_standard_request_packed_takes_the_columnar_reader() -> None:
    body = json.loads(json.dumps(standard_request()))
    track = packed(body)
    assert parse_plain(track) is not None
    assert same(parse_plain(track), parse_plain(body))
    assert same(parse_json(orjson.dumps(track)), reference(body))


def test_the_packed_json_answer_is_the_documented_schema_and_the_same_numbers() -> None:
    result, _ = _answer([None, None, None], [])
    pairs, columns = orjson.loads(result.json()), orjson.loads(result.json(packed=True))
    PredictResponse.model_validate(columns)
    for p, c in zip(pairs["predictions"], columns["predictions"], strict=True):
        assert {k: v for k, v in p.items() if k != "modes"} == {
            k: v for k, v in c.items() if k != "modes"
        }
        for mp, mc in zip(p["modes"], c["modes"], strict=True):
            assert mp["probability"] == mc["probability"] and set(mc["trajectory"]) == {"x", "y"}
            got = np.stack([mc["trajectory"]["x"], mc["trajectory"]["y"]], axis=-1)
            np.testing.assert_array_equal(got, mp["trajectory"])
    assert len(result.json(packed=True)) < 0.95 * len(result.json())  # no brackets a point


# -- registered maps, read as they arrive ----------------------------------------------------


def read_map(body: bytes, chunk: int, max_lane_points: int = 2000) -> list:
    reader = MapReader(max_lane_points)
    lanes = [lane for k in range(0, len(body), chunk) for lane in reader.feed(body[k : k + chunk])]
    return lanes + reader.close()


def test_a_map_body_reads_in_any_chunks_as_the_schema_reads_it_whole() -> None:
    lanes = [
        {"id": f"l{i} \u00e9 {{\"}}", "centerline": [[i * 1.5, -2.25e3], [3, 4e-2]],
         "left_boundary": [[0, 1]], "successors": ["l1"], "type": "bus", "is_intersection": True}
        for i in range(40)
    ]  # fmt: skip
    for body in (json.dumps({"lanes": lanes}, indent=2), json.dumps({"lanes": lanes})):
        whole = MapIn.model_validate_json(body).lanes
        for chunk in (1, 2, 7, 100, 4096, len(body)):
            assert read_map(body.encode(), chunk) == whole, chunk


MAP_ERRORS = {
    # body: (error class, the fields named)
    b'{"lanes": [{"id": "a", "centerline": [[0, 0]], "junk": 1}, {"id": 5, "centerline": []}]}': (
        None, ["lanes[0].junk", "lanes[1].id", "lanes[1].centerline"]),
    b'{"lanes": [{"id": "a", "centerline": [[0, NaN]]}, 7]}': (
        None, ["lanes[0].centerline[0][1]", "lanes[1]"]),
    b'{"x": 1}': ("RequestError", ["x"]),
    b'{"lanes": [], "x": 1}': ("RequestError", ["x"]),
    b'{"lanes": [], "lanes": []}': ("RequestError", ["lanes"]),
    b"{}": ("RequestError", ["lanes"]),
    b'{"lanes": 5}': ("RequestError", ["lanes"]),
    b"[]": ("RequestError", [""]),
    b"": ("MalformedRequest", ["body"]),
    b"{": ("MalformedRequest", ["body"]),
    b'{"lanes": [{"id": "a", "centerline": [[0, 0]]} oops]}': ("MalformedRequest", ["body"]),
    b'{"lanes": [{"id": "a", "centerline": [[0, 0]]},]}': ("MalformedRequest", ["body"]),
    b'{"lanes": []} x': ("MalformedRequest", ["body"]),
    b'{"lanes": [{"id": "a", "centerline": ' + b"[" * 5000 + b"]" * 5000 + b"}]}": (
        "MalformedRequest", ["body"]),
    b'{"lanes": [{"id": "a", "centerline": [' + b"[0, 0], " * 20_000 + b"[0, 0]]}]}": (
        "TooLarge", ["lanes[0]"]),
}  # fmt: skip


@pytest.mark.parametrize("body", MAP_ERRORS, ids=range(len(MAP_ERRORS)))
def test_a_map_body_that_is_no_map_is_refused_naming_what_is_wrong(body: bytes) -> None:
    """A lane the schema refuses comes back as its errors (the builder collects them), the
    rest is refused at once; whatever the chunks, the same answer."""
    kind, fields = MAP_ERRORS[body]
    answers = []
    for chunk in (1, 64, len(body) + 1):
        try:
            lanes = read_map(body, chunk, max_lane_points=10)
            answers.append(
                (None, [e.field for lane in lanes if isinstance(lane, list) for e in lane])
            )
        except ServiceError as e:
            answers.append((type(e).__name__, [f.field for f in e.errors]))
    assert answers == [(kind, fields)] * 3
