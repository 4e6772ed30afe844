"""Non-learned baselines that implement the :class:`~pop.model.prediction.Predictor` protocol.

Public API
----------
``ConstantVelocityPredictor()``
    ``.name == "constant-velocity"``;
    ``.predict(scenes: list[Scene], agents: list[np.ndarray]) -> list[Prediction]``.
    One mode (K=1, probability 1) per agent, world frame.

Rule: each agent moves on from its last visible history step ``s`` (the latest valid
step at or before ``scene.current_step``; after ``observe`` that is the current step) at
a constant velocity ``v``: future slot ``j`` is at ``position[s] + v * (j - s) * dt``, so
an agent last seen before "now" is carried across the gap. ``v`` is the velocity
recorded at ``s``; only if that is exactly zero and step ``s - 1`` is visible is ``v``
the finite difference ``(position[s] - position[s-1]) / dt``. Exactly zero is what a
source without velocities stores, and for a genuinely stopped agent the difference is
near zero as well, so the fallback costs nothing there. Only visible steps are read:
hidden steps cannot influence the prediction.
"""

from __future__ import annotations

import numpy as np

from pop.model.prediction import Prediction
from pop.model.scene import NUM_FUTURE, TIME_STEP, Scene


class ConstantVelocityPredictor:
    name = "constant-velocity"

    def predict(self, scenes: list[Scene], agents: list[np.ndarray]) -> list[Prediction]:
        if len(scenes) != len(agents):
            raise ValueError(f"{len(scenes)} scenes but {len(agents)} agent lists")
        return [_predict_scene(scene, rows) for scene, rows in zip(scenes, agents, strict=True)]


def _predict_scene(scene: Scene, rows: np.ndarray) -> Prediction:
    rows = np.asarray(rows, np.int64).reshape(-1)
    now = scene.current_step
    history = scene.agents.valid[rows, : now + 1]
    seen = history.any(axis=1)
    if not seen.all():
        missing = [scene.agents.ids[r] for r in rows[~seen]]
        raise ValueError(f"scene {scene.scene_id}: agents {missing} have no visible history")
    index = np.arange(len(rows))
    last = now - np.argmax(history[:, ::-1], axis=1)
    position = scene.agents.position[rows, last].astype(np.float64)
    velocity = scene.agents.velocity[rows, last].astype(np.float64)
    prev = np.maximum(last - 1, 0)
    prev_visible = (last >= 1) & history[index, prev]
    difference = (position - scene.agents.position[rows, prev]) / TIME_STEP
    use_difference = (np.linalg.norm(velocity, axis=-1) == 0.0) & prev_visible
    velocity = np.where(use_difference[:, None], difference, velocity)

    future_slots = now + 1 + np.arange(NUM_FUTURE)
    elapsed = (future_slots[None, :] - last[:, None]) * TIME_STEP  # (N, T)
    trajectories = position[:, None, :] + velocity[:, None, :] * elapsed[..., None]
    return Prediction(
        agent_indices=rows,
        trajectories=trajectories[:, None].astype(np.float32),
        probabilities=np.ones((len(rows), 1), np.float32),
    )
