"""Request bodies of ``/v1/predict`` (plain dicts) as gRPC messages, for the tests that send
the same request over both transports, and their agents' histories packed as tracks."""

from __future__ import annotations

import re

from pop.v1 import prediction_pb2 as pb

COLUMNS = ("t", "x", "y", "heading", "vx", "vy")
REQUEST_FIELDS = (
    "model", "session_id", "timestamp", "map_id", "num_modes", "packed_trajectories",
    "point_outputs", "answer_shape",
)  # fmt: skip


def flat(points: list) -> list[float]:
    return [float(c) for xy in points for c in xy]


def packed_agent(agent: dict) -> dict:
    """A body's agent with its ``history`` as a ``track`` of the same values: t, x, y, and
    each optional field that its points give (every point, or none of them)."""
    history = agent["history"]
    track = {}
    for name in COLUMNS:
        given = [name in p and p[name] is not None for p in history]
        if name in COLUMNS[:3] or any(given):
            assert all(given), f"{name}: given by some points only, which a track cannot say"
            track[name] = [p[name] for p in history]
    return {**{k: v for k, v in agent.items() if k != "history"}, "track": track}


def packed(body: dict) -> dict:
    """``body`` with every agent's history packed (:func:`packed_agent`)."""
    return {**body, "agents": [packed_agent(a) for a in body["agents"]]}


def track_path(field: str) -> str:
    """A field path of the point form as the packed form words it: ``agents[3].history[7].t``
    → ``agents[3].track.t[7]``, ``agents[3].history`` → ``agents[3].track``."""
    field = re.sub(r"agents\[(\d+)\]\.history\[(\d+)\]\.(\w+)", r"agents[\1].track.\3[\2]", field)
    return re.sub(r"agents\[(\d+)\]\.history\b", r"agents[\1].track", field)


def _agent(a: dict) -> pb.Agent:
    agent = pb.Agent(
        id=a["id"],
        type=a["type"],
        predict=a.get("predict", True),
        history=[pb.Point(**p) for p in a.get("history", [])],
    )
    if "track" in a:
        agent.track.CopyFrom(pb.Track(**a["track"]))
    return agent


def request_message(body: dict) -> pb.PredictRequest:
    agents = [_agent(a) for a in body["agents"]]
    fields = {k: body[k] for k in REQUEST_FIELDS if k in body}
    if "map" in body:
        fields["map"] = pb.Map(
            lanes=[
                pb.Lane(
                    id=lane["id"],
                    centerline=flat(lane["centerline"]),
                    left_boundary=flat(lane.get("left_boundary") or []),
                    right_boundary=flat(lane.get("right_boundary") or []),
                    type=lane.get("type", "vehicle"),
                    is_intersection=lane.get("is_intersection", False),
                    successors=lane.get("successors", []),
                )
                for lane in body["map"]["lanes"]
            ]
        )
    return pb.PredictRequest(agents=agents, **fields)


def burst_body(agents: int = 48, points: int = 50) -> dict:
    """A predict request heavy enough that a few dozen of them keep the server busy for a
    while (the drain tests' and bench/drain_burst.py's burst)."""
    return {
        "agents": [
            {
                "id": f"a{a}",
                "type": "vehicle",
                "history": [
                    {"t": round(0.1 * k, 3), "x": 3.0 * a + k, "y": 4.0 * a, "vx": 10.0, "vy": 0.0}
                    for k in range(points)
                ],
            }
            for a in range(agents)
        ]
    }
