"""The point estimate (issue 28, item 6) against a real server on loopback: the first
trajectory of every answer, over HTTP and gRPC, is the network's single best guess (its
point head), the modes after it are the network's in order of probability, and one mode
asked for is the point estimate."""

from __future__ import annotations

from collections.abc import Iterator

import grpc
import numpy as np
import orjson
import pytest

from pop.v1 import prediction_pb2_grpc as pb_grpc
from tests.helpers.messages import request_message
from tests.helpers.processes import LiveServer, serve
from tests.helpers.scenes import av2_agents, av2_map


@pytest.fixture(scope="module")
def live(registry) -> Iterator[LiveServer]:
    with serve(registry) as server:
        yield server


@pytest.fixture(scope="module")
def stub(live) -> Iterator[pb_grpc.PredictionServiceStub]:
    with grpc.insecure_channel(live.grpc_target) as channel:
        yield pb_grpc.PredictionServiceStub(channel)


@pytest.mark.parametrize("model", ["hivt", "pop"])
def test_the_first_answer_trajectory_is_the_point_estimate(
    live, stub, registry, av2_scene, model: str
) -> None:
    scene = av2_scene
    focal = scene.agents.ids[scene.focal_index]
    request = {
        "model": model,
        "map": av2_map(scene),
        "agents": av2_agents(scene, range(50), {focal}),
    }
    r = live.http.post("/v1/predict", json=request)
    assert r.status_code == 200, r.text
    [answer] = orjson.loads(r.content)["predictions"]
    predictor = registry.entries[model].predictor
    assert predictor.network.point_head is not None  # the shipped models have one
    [raw] = predictor.predict([scene], [np.array([scene.focal_index])], point_first=False)
    assert raw.point is not None
    http = np.array([m["trajectory"] for m in answer["modes"]])  # (6, 60, 2)
    # the service resamples the request, so its scene is not bit for bit this one
    np.testing.assert_allclose(http[0], raw.point[0], atol=0.05)
    np.testing.assert_allclose(http[1:], raw.trajectories[0, 1:], atol=0.05)
    # the head's guess is its own trajectory, not the most probable mode's
    assert np.abs(raw.point[0] - raw.trajectories[0, 0]).max() > 0.05
    probabilities = [m["probability"] for m in answer["modes"]]
    assert probabilities == sorted(probabilities, reverse=True)

    message = stub.Predict(request_message(request))
    grpc_modes = np.array([np.reshape(m.trajectory, (60, 2)) for m in message.predictions[0].modes])
    np.testing.assert_allclose(grpc_modes, http, atol=1e-4)

    one = live.http.post("/v1/predict", json={**request, "num_modes": 1})
    [only] = orjson.loads(one.content)["predictions"][0]["modes"]
    np.testing.assert_allclose(only["trajectory"], http[0], atol=1e-4)
