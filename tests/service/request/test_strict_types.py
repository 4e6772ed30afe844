"""Strict types (issue 20, finding 6): a number is a JSON number and a boolean a JSON boolean,
as the OpenAPI schema says. ``"x": true``, ``"y": "2.5"``, ``"predict": "yes"`` and
``"num_modes": true`` were accepted and converted (200); now each is a 422 naming the field,
in points and in packed tracks alike, in predict bodies, registered maps and the viewer's
scoring, on a real server too."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest

from pop.service.errors import ServiceError
from pop.service.request.parse import parse_body
from tests.helpers.processes import LiveServer, serve


def point(t: float = 0.0, **values: Any) -> dict:
    return {"t": t, "x": 1.0, "y": 2.0, **values}


def body(agent: dict | None = None, **request: Any) -> dict:
    agent = agent or {"id": "a", "type": "vehicle", "history": [point(0.0), point(0.1)]}
    return {"agents": [agent], **request}


def history(*points: dict) -> dict:
    return {"id": "a", "type": "vehicle", "history": list(points)}


def track(**columns: list) -> dict:
    return {"id": "a", "type": "vehicle", "track": {"t": [0.0], "x": [1.0], "y": [2.0], **columns}}


# field -> a body whose value there is of the wrong JSON type
WRONG = {
    "agents[0].history[1].x": body(history(point(0.0), point(0.1, x=True))),
    "agents[0].history[0].y": body(history(point(0.0, y="2.5"))),
    "agents[0].history[0].t": body(history(point("0.0"))),
    "agents[0].history[0].heading": body(history(point(0.0, heading=False))),
    "agents[0].history[0].vx": body(history(point(0.0, vx="1", vy=1.0))),
    "agents[0].predict": body({**history(point(0.0)), "predict": "yes"}),
    "num_modes": body(num_modes=True),
    "timestamp": body(timestamp="0.1"),
    "packed_trajectories": body(packed_trajectories=1),
    "agents[0].track.x[0]": body(track(x=[True])),
    "agents[0].track.t[0]": body(track(t=["0.0"])),
    "map.lanes[0].centerline[1][0]": body(
        map={"lanes": [{"id": "l", "centerline": [[0.0, 0.0], ["5", 0.0]]}]}
    ),
    "map.lanes[0].is_intersection": body(
        map={"lanes": [{"id": "l", "centerline": [[0.0, 0.0]], "is_intersection": "true"}]}
    ),
}


@pytest.mark.parametrize("field", list(WRONG))
def test_a_value_of_the_wrong_json_type_is_an_error_naming_it(field: str) -> None:
    with pytest.raises(ServiceError) as caught:
        parse_body(WRONG[field])
    assert [e.field for e in caught.value.errors] == [field], caught.value.errors
    assert "valid" in caught.value.errors[0].message  # "Input should be a valid number", ...


def test_what_the_schema_allows_is_still_taken() -> None:
    """An int where a float goes (JSON has one number type), null for an optional field."""
    parsed = parse_body(body(history(point(0, x=1, y=-2, heading=None)), num_modes=3))
    assert parsed.num_modes == 3
    assert parse_body(body(track(t=[0], x=[1], y=[2]))).agents[0].points[0, 1] == 1.0


@pytest.fixture(scope="module")
def live(registry) -> Iterator[LiveServer]:
    with serve(registry) as server:
        yield server


def test_over_http_each_is_a_422_and_nothing_is_converted(live: LiveServer) -> None:
    for field in ("agents[0].history[1].x", "agents[0].predict", "num_modes", "timestamp"):
        answer = live.http.post("/v1/predict", json=WRONG[field])
        assert answer.status_code == 422, (field, answer.text)
        assert answer.json()["field"] == field
    lanes = {"lanes": [{"id": "l", "centerline": [[0.0, 0.0], [5.0, True]]}]}
    put = live.http.put("/v1/maps/strict", json=lanes)
    assert put.status_code == 422 and put.json()["field"] == "lanes[0].centerline[1][1]", put.text
    assert live.http.get("/v1/maps/strict").status_code == 404  # nothing was registered
    score = {
        "truth": [[0.0, 0.0]],
        "models": {"pop": [{"probability": "1", "trajectory": [[0, 0]]}]},
    }
    scored = live.http.post("/ui/api/score", json=score)
    assert scored.status_code == 422, scored.text
    assert scored.json()["field"] == "models.pop[0].probability"
