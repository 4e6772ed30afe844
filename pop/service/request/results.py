"""What the core answers, as arrays, and its one JSON rendering.

The public schema of an answer is :class:`pop.service.schemas.PredictResponse` (and
``CompareResponse``): it documents the contract in OpenAPI, and tests validate every
rendered answer against it. The core does not build it: a standard answer holds 192 modes
of 60 points, and building (then serialising) that many pydantic objects cost more than the
network's forward pass (docs/performance.md). The core keeps the model's arrays
(:class:`AgentModes`); HTTP renders them with orjson (:meth:`PredictResult.json`: each
trajectory as [x, y] pairs, or as x and y columns for a request with
``packed_trajectories``) and gRPC packs them straight into its repeated fields
(``pop/service/rpc/convert.py``). A request's ``point_outputs`` add each mode's headings and
covariances (absent otherwise, so that the default answer stays as it was), and its
``answer_shape: "autoware"`` answers ``objects`` instead of ``predictions``
(:mod:`pop.service.request.planner` makes their arrays).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import orjson

from pop.service.request.planner import (
    CLASSIFICATION_PROBABILITY,
    TIME_STEP_NS,
    AgentsNow,
    autoware_paths,
    label_of,
    object_uuid,
)
from pop.service.schemas import (
    DEFAULT_ANSWER_SHAPE,
    AgentDistance,
    AnswerShape,
    CacheStatus,
    Skipped,
)

TRAJECTORY_DECIMALS = 4  # 0.1 mm: far below any model's error, a third of the JSON size
COVARIANCE_DECIMALS = 2 * TRAJECTORY_DECIMALS  # m², so (0.1 mm)²
JSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY
COVARIANCE_COLUMNS = ("xx", "xy", "yy")


@dataclass
class AgentModes:
    """One model's served modes for the predicted agents of a scene."""

    agent_ids: list[str]
    history_steps: list[int]  # valid 10 Hz steps of the 5 s window, per agent
    assumed_types: list[str | None]  # the type predicted as, where not the one sent
    trajectories: np.ndarray  # (N, K, 60, 2) float64, world frame, rounded
    probabilities: np.ndarray  # (N, K), summing to 1 per agent
    # asked for (point_outputs), else None: (N, K, 60) radians, world frame (also what
    # orients the autoware shape's poses); (N, K, 60, 3) xx, xy, yy m², world frame
    headings: np.ndarray | None = None
    covariances: np.ndarray | None = None
    now: AgentsNow | None = None  # the agents now: the autoware shape's start, else None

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
        if self.headings is not None or self.covariances is not None:
            return self._json_with_point_outputs(probabilities, trajectories, packed)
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

    def _json_with_point_outputs(
        self, probabilities: list[list[float]], trajectories: Any, packed: bool
    ) -> list[dict[str, Any]]:
        """:meth:`json_value` with each mode's ``heading`` and ``covariance`` where asked."""
        n, k = self.probabilities.shape
        extras: list[list[dict[str, Any]]] = [[{} for _ in range(k)] for _ in range(n)]
        if self.headings is not None:
            for i in range(n):
                for m in range(k):
                    extras[i][m]["heading"] = self.headings[i, m]
        if self.covariances is not None:
            if packed:  # columns, each C-contiguous, as the trajectories' are
                columns = [np.ascontiguousarray(self.covariances[..., c]) for c in range(3)]
                for i in range(n):
                    for m in range(k):
                        extras[i][m]["covariance"] = dict(
                            zip(COVARIANCE_COLUMNS, (c[i, m] for c in columns), strict=True)
                        )
            else:
                for i in range(n):
                    for m in range(k):
                        extras[i][m]["covariance"] = self.covariances[i, m]
        return [
            {
                "agent_id": agent_id,
                "history_steps": steps,
                "assumed_type": assumed,
                "modes": [
                    {"probability": p, "trajectory": trajectories[i][m], **extras[i][m]}
                    for m, p in enumerate(probabilities[i])
                ],
            }
            for i, (agent_id, steps, assumed) in enumerate(
                zip(self.agent_ids, self.history_steps, self.assumed_types, strict=True)
            )
        ]

    def objects_json(self) -> list[dict[str, Any]]:
        """The ``objects`` list of the autoware shape (docs/answers.md)."""
        if not self.agent_ids:
            return []
        assert self.headings is not None and self.now is not None  # the core made them
        paths = autoware_paths(self.trajectories, self.headings, self.now, self.covariances)
        probabilities = self.probabilities.tolist()
        poses = _pose_lists(paths.poses)
        time_step = {"sec": 0, "nanosec": TIME_STEP_NS}
        out = []
        for i, agent_id in enumerate(self.agent_ids):
            path_list: list[dict[str, Any]] = []
            for m, confidence in enumerate(probabilities[i]):
                path: dict[str, Any] = {
                    "path": poses[i][m],
                    "time_step": time_step,
                    "confidence": confidence,
                }
                if paths.covariances is not None:
                    path["covariance"] = paths.covariances[i, m]
                path_list.append(path)
            out.append(
                {
                    "agent_id": agent_id,
                    "object_id": {"uuid": list(object_uuid(agent_id))},
                    "classification": [
                        {
                            "label": label_of(self.now.object_types[i]),
                            "probability": CLASSIFICATION_PROBABILITY,
                        }
                    ],
                    "kinematics": {
                        "initial_pose_with_covariance": {"pose": _pose(*paths.initial[i].tolist())},
                        "predicted_paths": path_list,
                    },
                }
            )
        return out


def _pose(x: float, y: float, qz: float, qw: float) -> dict[str, Any]:
    """A geometry_msgs/Pose of the plane: z = 0, a yaw quaternion."""
    return {
        "position": {"x": x, "y": y, "z": 0.0},
        "orientation": {"x": 0.0, "y": 0.0, "z": qz, "w": qw},
    }


def _pose_template() -> bytes:
    """:func:`_pose` as JSON with its four numbers left to fill (bytes' ``%s``)."""
    marks = (1111.5, 2222.5, 3333.5, 4444.5)  # distinct, and found nowhere else in it
    template = orjson.dumps(_pose(*marks))
    for mark in marks:
        template = template.replace(orjson.dumps(mark), b"%s")
    assert template.count(b"%s") == len(marks)
    return template


_POSE_JSON = _pose_template()


def _pose_lists(poses: np.ndarray) -> list[list[orjson.Fragment]]:
    """Each path's poses (N, K, P, 4: x, y, quaternion z, w) as its JSON list of
    :func:`_pose` objects, serialised already: orjson writes every number at once and a
    template lays each pose's four into its fields. Three dicts a pose, 61 poses a path,
    made the autoware answer's rendering the request's slowest step by far."""
    n, k, p, _ = poses.shape
    numbers = orjson.dumps(np.ascontiguousarray(poses).reshape(-1), option=JSON_OPTIONS)
    values = numbers[1:-1].split(b",")
    template = b"[" + b",".join([_POSE_JSON] * p) + b"]"
    size = 4 * p
    return [
        [
            orjson.Fragment(template % tuple(values[(i * k + m) * size : (i * k + m + 1) * size]))
            for m in range(k)
        ]
        for i in range(n)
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
    answer_shape: AnswerShape = DEFAULT_ANSWER_SHAPE
    ab_fallback_from: str | None = None  # model "ab": the policy's arm, not ready

    def json(self, packed: bool = False) -> bytes:
        """The JSON answer; ``packed``: trajectories as x and y columns."""
        answer: dict[str, Any] = {
            "model": self.model,
            "model_version": self.model_version,
            "session_id": self.session_id,
            "timestamp": self.timestamp,
            "time_step": self.time_step,
        }
        if self.answer_shape == "autoware":
            answer["objects"] = self.predictions.objects_json()
        else:
            answer["predictions"] = self.predictions.json_value(packed)
        answer["skipped"] = [s.model_dump() for s in self.skipped]
        answer["cache"] = self.cache
        if self.ab_fallback_from is not None:  # absent otherwise: the usual answer as it was
            answer["ab_fallback_from"] = self.ab_fallback_from
        return orjson.dumps(answer, option=JSON_OPTIONS)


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
