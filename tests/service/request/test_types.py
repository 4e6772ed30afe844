"""Agent types end to end, over real HTTP and gRPC servers on loopback with the shipped
checkpoints: the answer names the type an agent was predicted as where the models have no
training examples of the type it was sent with (``assumed_type``), and a pedestrian is
predicted as one."""

from __future__ import annotations

from collections.abc import Iterator

import grpc
import numpy as np
import pytest

from pop.v1 import prediction_pb2 as pb
from pop.v1 import prediction_pb2_grpc as pb_grpc
from tests.helpers.processes import LiveServer, serve

SPEED_MPS = 1.4
STEPS = 21  # 2 s of history at 10 Hz, "now" included
APART_M = 200.0  # agents this far apart do not interact
# sent type -> the assumed_type of the answer (None: predicted as sent)
ASSUMED = {
    "unknown": "vehicle",
    "other": "vehicle",  # the evaluation format's name for an agent of none of its types
    "riderless_bicycle": "pedestrian",
    "pedestrian": None,
    "vehicle": None,
}


def straight(agent_id: str, agent_type: str, y: float) -> dict:
    """An agent moving along +x at SPEED_MPS for the whole history, at height y."""
    history = [
        {"t": k * 0.1, "x": SPEED_MPS * k * 0.1, "y": y, "heading": 0.0, "vx": SPEED_MPS, "vy": 0.0}
        for k in range(STEPS)
    ]
    return {"id": agent_id, "type": agent_type, "history": history}


def typed_body() -> dict:
    return {
        "model": "pop",
        "agents": [straight(t, t, APART_M * i) for i, t in enumerate(ASSUMED)],
    }


def message(body: dict) -> pb.PredictRequest:
    agents = [
        pb.Agent(id=a["id"], type=a["type"], history=[pb.Point(**p) for p in a["history"]])
        for a in body["agents"]
    ]
    return pb.PredictRequest(model=body["model"], agents=agents)


def grpc_assumed(prediction: pb.AgentPrediction) -> str | None:
    return prediction.assumed_type if prediction.HasField("assumed_type") else None


@pytest.fixture(scope="module")
def live(registry) -> Iterator[LiveServer]:
    with serve(registry) as server:
        yield server


@pytest.fixture(scope="module")
def stub(live) -> Iterator[pb_grpc.PredictionServiceStub]:
    with grpc.insecure_channel(live.grpc_target) as channel:
        yield pb_grpc.PredictionServiceStub(channel)


def test_the_answer_names_the_type_an_agent_was_predicted_as_over_http(live) -> None:
    body = typed_body()
    answer = live.predict(body)
    assert {p["agent_id"]: p["assumed_type"] for p in answer["predictions"]} == ASSUMED

    compared = live.http.post("/v1/compare", json=body)
    assert compared.status_code == 200, compared.text
    for name, result in compared.json()["results"].items():
        got = {p["agent_id"]: p["assumed_type"] for p in result["predictions"]}
        assert got == ASSUMED, name

    spec = live.http.get("/openapi.json").json()
    field = spec["components"]["schemas"]["AgentPrediction"]["properties"]["assumed_type"]
    assert "unknown as vehicle" in field["description"]
    assert "riderless_bicycle as pedestrian" in field["description"]


def test_the_answer_names_the_type_an_agent_was_predicted_as_over_grpc(stub) -> None:
    request = message(typed_body())
    answer = stub.Predict(request)
    assert {p.agent_id: grpc_assumed(p) for p in answer.predictions} == ASSUMED

    compared = stub.Compare(request)
    assert set(compared.results) == {"hivt", "pop"}
    for name, result in compared.results.items():
        assert {p.agent_id: grpc_assumed(p) for p in result.predictions} == ASSUMED, name


def test_type_handling_end_to_end_a_pedestrian_is_predicted_at_pedestrian_scale(live) -> None:
    """The same straight 1.4 m/s history as a pedestrian and as a car, far apart: the
    pedestrian's modes stay at walking scale and spread less than the car's."""
    body = {
        "model": "pop",
        "agents": [straight("walker", "pedestrian", 0.0), straight("car", "vehicle", APART_M)],
    }
    answer = live.predict(body)
    by_agent = {p["agent_id"]: p for p in answer["predictions"]}
    assert set(by_agent) == {"walker", "car"}

    def endpoints(agent_id: str) -> np.ndarray:
        return np.array([m["trajectory"][-1] for m in by_agent[agent_id]["modes"]])

    def spread(ends: np.ndarray) -> float:
        return float(np.linalg.norm(ends[:, None] - ends[None], axis=-1).max())

    now = np.array([SPEED_MPS * (STEPS - 1) * 0.1, 0.0])
    walker, car = endpoints("walker"), endpoints("car")
    displacement = np.linalg.norm(walker - now, axis=-1)
    assert (displacement < 15.0).all(), f"the pedestrian's 6 s displacements: {displacement}"
    assert spread(walker) < spread(car), (spread(walker), spread(car))
