"""A SUMO network's drivable lanes in the service's public map format."""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

import numpy as np

from model.data.sumo.networks import load_lane_graph
from model.scene import LaneGraph, LaneType

# The public contract's limits (service/schemas.py ``Lane``, service settings).
MAX_LANE_ID_CHARS = 64
MAX_POLYLINE_POINTS = 2000


def public_lane_id(sumo_id: str) -> str:
    """SUMO ids of joined OSM junctions run to hundreds of characters
    (``:cluster_1704693650_...``); longer ones become a prefix plus a hash, which keeps
    them unique and stable across runs."""
    if len(sumo_id) <= MAX_LANE_ID_CHARS:
        return sumo_id
    digest = hashlib.sha1(sumo_id.encode()).hexdigest()[:16]
    return f"{sumo_id[: MAX_LANE_ID_CHARS - 17]}~{digest}"


def lanes_to_public(graph: LaneGraph) -> list[dict]:
    """Every lane of ``graph`` as ``{"id", "centerline", "left_boundary", "right_boundary",
    "type", "is_intersection", "successors", "predecessors"}``."""
    ids = [public_lane_id(i) for i in graph.ids]
    lanes: list[dict] = []
    for i, lane_id in enumerate(ids):
        lane: dict = {"id": lane_id, "centerline": _points(graph.centerline(i))}
        for key, line in (
            ("left_boundary", graph.left_boundary(i)),
            ("right_boundary", graph.right_boundary(i)),
        ):
            if len(line):
                lane[key] = _points(line)
        lane["type"] = LaneType(int(graph.lane_type[i])).name.lower()
        lane["is_intersection"] = bool(graph.is_intersection[i])
        lane["successors"] = [ids[j] for j in graph.successors_of(i)]
        lane["predecessors"] = [ids[j] for j in graph.predecessors_of(i)]
        lanes.append(lane)
    return lanes


def _points(line: np.ndarray) -> list[list[float]]:
    # SUMO lanes have a few dozen points; thinning only guards the contract's limit
    step = max(1, -(-(len(line) - 1) // (MAX_POLYLINE_POINTS - 1)))
    kept = list(line[::step])
    if (len(line) - 1) % step:
        kept.append(line[-1])
    return [[round(float(x), 3), round(float(y), 3)] for x, y in kept]


@functools.lru_cache(maxsize=4)
def network_lanes(net_file: Path) -> list[dict]:
    """The public lanes of a network file, built once per process: every episode on that
    network gets the same list object, so a predictor can register the map once."""
    return lanes_to_public(load_lane_graph(net_file))
