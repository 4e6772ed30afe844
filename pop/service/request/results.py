"""What the core answers, as arrays, and its one JSON rendering.

The public schema of an answer is :class:`pop.service.schemas.PredictResponse` (and
``CompareResponse``): it documents the contract in OpenAPI, and tests validate every
rendered answer against it. The core does not build it: a standard answer holds 192 modes
of 60 points, and building (then serialising) that many pydantic objects cost more than the
network's forward pass (docs/performance.md). The core keeps the model's arrays
(:class:`AgentModes`); HTTP renders them with orjson (:meth:`PredictResult.json`: each
trajectory as [x, y] pairs, or as x and y columns for a request with
``packed_trajectories``) and gRPC packs them straight into its repeated fields
(``pop/service/rpc/convert.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import orjson

from pop.service.schemas import AgentDistance, CacheStatus, Skipped

TRAJECTORY_DECIMALS = 4  # 0.1 mm: far below any model's error, a third of the JSON size
JSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY


@dataclass
class AgentModes:
    """One model's served modes for the predicted agents of a scene."""

    agent_ids: list[str]
    history_steps: list[int]  # valid 10 Hz steps of the 5 s window, per agent
    assumed_types: list[str | None]  # the type predicted as, where not the one sent
    trajectories: np.ndarray  # (N, K, 60, 2) float64, world frame, rounded
    probabilities: np.ndarray  # (N, K), summing to 1 per agent

    @classmethod
    def of(
        cls,
        agent_ids: list[str],
        history_steps: list[int],
        assumed_types: list[str | None],
        trajectories: np.ndarray,
        probabilities: np.ndarray,
    ) -> AgentModes:
        traj = np.round(np.ascontiguousarray(trajectories, np.float64), TRAJECTORY_DECIMALS)
        probs = np.asarray(probabilities, np.float64)
        return cls(agent_ids, history_steps, assumed_types, traj, probs)

    @classmethod
    def none(cls) -> AgentModes:
        return cls([], [], [], np.zeros((0, 0, 0, 2)), np.zeros((0, 0)))

    def json_value(self, packed: bool = False) -> list[dict[str, Any]]:
        """The ``predictions`` list of the schema, trajectories left as arrays for orjson:
        (60, 2) pairs, or ``packed``, ``{"x": (60,), "y": (60,)}`` columns."""
        probabilities = self.probabilities.tolist()
        trajectories: Any = self.trajectories  # [k][m]: agent k's mode m
        if packed:  # x and y columns, each C-contiguous (as orjson serialises numpy arrays)
            xs, ys = (np.ascontiguousarray(self.trajectories[..., c]) for c in (0, 1))
            trajectories = [
                [{"x": x, "y": y} for x, y in zip(xk, yk, strict=True)]
                for xk, yk in zip(xs, ys, strict=True)
            ]
        return [
            {
                "agent_id": agent_id,
                "history_steps": steps,
                "assumed_type": assumed,
                "modes": [
                    {"probability": p, "trajectory": trajectories[k][m]}
                    for m, p in enumerate(probabilities[k])
                ],
            }
            for k, (agent_id, steps, assumed) in enumerate(
                zip(self.agent_ids, self.history_steps, self.assumed_types, strict=True)
            )
        ]


@dataclass
class PredictResult:
    """A ``PredictResponse``'s content."""

    model: str
    model_version: str
    session_id: str | None
    timestamp: float | None
    time_step: float
    predictions: AgentModes
    skipped: list[Skipped]
    cache: CacheStatus
    ab_fallback_from: str | None = None  # model "ab": the policy's arm, not ready

    def json(self, packed: bool = False) -> bytes:
        """The JSON answer; ``packed``: trajectories as x and y columns."""
        return orjson.dumps(
            {
                "model": self.model,
                "model_version": self.model_version,
                "session_id": self.session_id,
                "timestamp": self.timestamp,
                "time_step": self.time_step,
                "predictions": self.predictions.json_value(packed),
                "skipped": [s.model_dump() for s in self.skipped],
                "cache": self.cache,
                "ab_fallback_from": self.ab_fallback_from,
            },
            option=JSON_OPTIONS,
        )


@dataclass
class ModelResult:
    model: str
    model_version: str
    predictions: AgentModes


@dataclass
class CompareResult:
    """A ``CompareResponse``'s content."""

    session_id: str | None
    timestamp: float | None
    time_step: float
    results: dict[str, ModelResult]
    distances: list[AgentDistance]
    skipped: list[Skipped]
    cache: CacheStatus

    def json(self, packed: bool = False) -> bytes:
        """The JSON answer; ``packed``: trajectories as x and y columns."""
        return orjson.dumps(
            {
                "session_id": self.session_id,
                "timestamp": self.timestamp,
                "time_step": self.time_step,
                "results": {
                    name: {
                        "model": r.model,
                        "model_version": r.model_version,
                        "predictions": r.predictions.json_value(packed),
                    }
                    for name, r in self.results.items()
                },
                "distances": [d.model_dump() for d in self.distances],
                "skipped": [s.model_dump() for s in self.skipped],
                "cache": self.cache,
            },
            option=JSON_OPTIONS,
        )
