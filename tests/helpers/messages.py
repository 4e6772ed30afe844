"""Request bodies of ``/v1/predict`` (plain dicts) as gRPC messages, for the tests that send
the same request over both transports."""

from __future__ import annotations

from pop.v1 import prediction_pb2 as pb


def flat(points: list) -> list[float]:
    return [float(c) for xy in points for c in xy]


def request_message(body: dict) -> pb.PredictRequest:
    agents = [
        pb.Agent(
            id=a["id"],
            type=a["type"],
            predict=a.get("predict", True),
            history=[pb.Point(**p) for p in a["history"]],
        )
        for a in body["agents"]
    ]
    fields = {
        k: body[k] for k in ("model", "session_id", "timestamp", "map_id", "num_modes") if k in body
    }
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
