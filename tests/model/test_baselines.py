"""The constant-velocity baseline: exact on constant-velocity motion, blind to hidden steps."""

from __future__ import annotations

import numpy as np
import pytest

from pop.model.baselines import ConstantVelocityPredictor
from pop.model.observation import observe
from pop.model.prediction import Predictor
from pop.model.scene import CURRENT_STEP, NUM_FUTURE, NUM_STEPS, TIME_STEP, Agents, LaneGraph, Scene

SECONDS = np.arange(NUM_STEPS) * TIME_STEP


def _scene() -> Scene:
    """Three agents at constant velocity, each exercising one rule of the baseline."""
    agents = Agents.empty(3)
    agents.ids = ["recorded", "no-velocity", "gone"]
    starts = np.array([[10.0, 20.0], [-5.0, 3.0], [0.0, -40.0]])
    velocities = np.array([[3.0, -1.0], [1.0, 2.0], [-2.0, 0.5]])
    for i in range(3):
        agents.position[i] = starts[i] + velocities[i] * SECONDS[:, None]
        agents.velocity[i] = velocities[i]
        agents.heading[i] = np.arctan2(velocities[i, 1], velocities[i, 0])
    agents.valid[0] = True
    agents.valid[1, 30:] = True
    agents.velocity[1] = 0.0  # a source without velocities: the finite difference applies
    agents.valid[2, :46] = True  # last seen 4 steps before "now"
    return Scene("cv", "sumo", "testville", agents, LaneGraph.empty(), focal_index=0)


def _truth(scene: Scene) -> np.ndarray:
    velocities = np.array([[3.0, -1.0], [1.0, 2.0], [-2.0, 0.5]])
    starts = np.array([[10.0, 20.0], [-5.0, 3.0], [0.0, -40.0]])
    t = SECONDS[CURRENT_STEP + 1 :]
    return starts[:, None] + velocities[:, None] * t[None, :, None]


def test_exact_on_constant_velocity() -> None:
    scene = _scene()
    predictor: Predictor = ConstantVelocityPredictor()
    assert predictor.name == "constant-velocity"
    [prediction] = predictor.predict([scene], [np.arange(3)])
    assert prediction.agent_indices.tolist() == [0, 1, 2]
    assert prediction.trajectories.shape == (3, 1, NUM_FUTURE, 2)
    assert prediction.trajectories.dtype == np.float32
    assert prediction.probabilities.tolist() == [[1.0], [1.0], [1.0]]
    np.testing.assert_allclose(prediction.trajectories[:, 0], _truth(scene), atol=1e-4)


@pytest.mark.parametrize("k", [2, 5, 50])
def test_exact_after_observe(k: int) -> None:
    scene = observe(_scene(), k)
    [prediction] = ConstantVelocityPredictor().predict([scene], [np.arange(2)])
    np.testing.assert_allclose(prediction.trajectories[:, 0], _truth(scene)[:2], atol=1e-4)


def test_only_visible_steps_are_read() -> None:
    clean = _scene()
    dirty = _scene()
    rng = np.random.default_rng(0)
    # garbage wherever a step is not visible after observe(·, 2): the prediction must not move
    hidden = np.ones(NUM_STEPS, bool)
    hidden[CURRENT_STEP - 1 : CURRENT_STEP + 1] = False
    hidden[CURRENT_STEP + 1 :] = False
    for i in range(2):
        dirty.agents.position[i, hidden] = rng.normal(size=(hidden.sum(), 2)) * 100
        dirty.agents.velocity[i, hidden] = rng.normal(size=(hidden.sum(), 2)) * 10
    predictor = ConstantVelocityPredictor()
    for k in (1, 2):
        a = predictor.predict([observe(clean, k)], [np.arange(2)])[0].trajectories
        b = predictor.predict([observe(dirty, k)], [np.arange(2)])[0].trajectories
        np.testing.assert_array_equal(a, b)
    # invalid slots holding stale values (mask only, not zeroed) are ignored as well
    masked = _scene()
    masked.agents.valid[1, : CURRENT_STEP - 1] = False
    masked.agents.position[1, : CURRENT_STEP - 1] = 1e6
    [prediction] = predictor.predict([masked], [np.array([1])])
    np.testing.assert_allclose(prediction.trajectories[0, 0], _truth(masked)[1], atol=1e-4)


def test_single_step_without_velocity_stands_still() -> None:
    scene = observe(_scene(), 1)
    [prediction] = ConstantVelocityPredictor().predict([scene], [np.array([1])])
    now = scene.agents.position[1, CURRENT_STEP]
    np.testing.assert_allclose(prediction.trajectories[0, 0], np.tile(now, (NUM_FUTURE, 1)))


def test_agent_without_history_is_an_error() -> None:
    scene = _scene()
    scene.agents.valid[2, : CURRENT_STEP + 1] = False
    with pytest.raises(ValueError, match="gone"):
        ConstantVelocityPredictor().predict([scene], [np.array([2])])
