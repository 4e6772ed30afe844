"""Recorded scenes (``model.scene.Scene``, from the Argoverse 2 and CommonRoad loaders) as
what a client sends: the SDK's lanes and the agents seen in a range of steps.

Time: step ``s`` of a scene is ``t = s * TIME_STEP`` seconds.
"""

from __future__ import annotations

from pathlib import Path

from clients.sdk.types import Agent, Lane, Point
from model.scene import TIME_STEP, LaneGraph, LaneType, ObjectType, Scene


def load_scene(path: str | Path) -> Scene:
    """An Argoverse 2 scenario (its folder or its parquet file) or a CommonRoad XML file."""
    path = Path(path)
    if path.suffix == ".xml":
        from model.data.commonroad import load_commonroad

        return load_commonroad(path)
    from model.data.av2 import load_av2_scenario

    return load_av2_scenario(path)


def step_time(step: int) -> float:
    return round(step * TIME_STEP, 6)


def scene_lanes(lanes: LaneGraph) -> list[Lane]:
    out = []
    for i, lane_id in enumerate(lanes.ids):
        left, right = lanes.left_boundary(i), lanes.right_boundary(i)
        out.append(
            Lane(
                id=str(lane_id),
                centerline=lanes.centerline(i),
                left_boundary=left if len(left) else None,
                right_boundary=right if len(right) else None,
                type=LaneType(int(lanes.lane_type[i])).name.lower(),
                is_intersection=bool(lanes.is_intersection[i]),
                successors=tuple(str(lanes.ids[j]) for j in lanes.successors_of(i)),
                predecessors=tuple(str(lanes.ids[j]) for j in lanes.predecessors_of(i)),
            )
        )
    return out


def scene_agents(scene: Scene, steps: range, predict: set[str] | None = None) -> list[Agent]:
    """The agents seen during ``steps`` with their points there; ``predict``: the ids to
    predict (default every agent seen at the last step of ``steps``)."""
    a = scene.agents
    last = steps[-1]
    agents = []
    for i, agent_id in enumerate(a.ids):
        seen = [s for s in steps if a.valid[i, s]]
        if not seen:
            continue
        history = tuple(
            Point(
                t=step_time(s),
                x=float(a.position[i, s, 0]),
                y=float(a.position[i, s, 1]),
                heading=float(a.heading[i, s]),
                vx=float(a.velocity[i, s, 0]),
                vy=float(a.velocity[i, s, 1]),
            )
            for s in seen
        )
        wanted = bool(a.valid[i, last]) if predict is None else str(agent_id) in predict
        agents.append(
            Agent(
                id=str(agent_id),
                type=ObjectType(int(a.object_type[i])).name.lower(),
                history=history,
                predict=wanted,
            )
        )
    return agents
