"""CommonRoad scenario XML adapter (formats 2018b and 2020a) → :class:`Scene`.

A small ``xml.etree`` reader instead of commonroad-io: we need only the obstacles'
positions, orientations, speeds and time steps and the lanelets' bounds and links, and
commonroad-io drags in scipy and shapely.

Placement on the grid: CommonRoad clips are short (3-10 s), so clip frame
``current_frame`` is put on ``CURRENT_STEP`` and frame ``f`` on slot
``CURRENT_STEP - current_frame + f``; frames outside the grid are dropped. By default
``current_frame = min(CURRENT_STEP, (num_frames - 1) // 2)``: the middle of a short clip,
so it has both history and future, and AV2's 5 s / 6 s split once the clip is long
enough (99 frames or more).

Categories, which CommonRoad does not have, follow AV2's meaning:
- FOCAL: among the obstacles valid now, the one with the most valid future steps; ties
  go to the longest future path, then to the first in agent order;
- SCORED: every other obstacle valid now that has a future;
- UNSCORED: valid now, no future;
- FRAGMENT: not valid now.

Agents are dynamic obstacles ordered by obstacle id (numerically); obstacles with no
state on the grid are dropped, static obstacles are ignored, and there is no ego
(the planning problem's vehicle is not a recorded agent). Lanelets are ordered by id.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from model.data.polyline import midpoint_centerline
from model.scene import (
    CURRENT_STEP,
    NUM_STEPS,
    TIME_STEP,
    Agents,
    LaneGraph,
    LaneType,
    ObjectType,
    Scene,
    TrackCategory,
    wrap_angle,
)

_OBJECT_TYPES = {
    "car": ObjectType.VEHICLE,
    "truck": ObjectType.VEHICLE,
    "taxi": ObjectType.VEHICLE,
    "priorityVehicle": ObjectType.VEHICLE,
    "bus": ObjectType.BUS,
    "bicycle": ObjectType.CYCLIST,
    "pedestrian": ObjectType.PEDESTRIAN,
    "motorcycle": ObjectType.MOTORCYCLIST,
}

# 2020a <laneletType> values that are not ordinary driving lanes
_LANE_TYPES = {
    "bicycleLane": LaneType.BIKE,
    "busLane": LaneType.BUS,
    "crosswalk": LaneType.UNKNOWN,
    "sidewalk": LaneType.UNKNOWN,
}


def default_current_frame(num_frames: int) -> int:
    """The clip frame placed on ``CURRENT_STEP`` when the caller names none."""
    return max(0, min(CURRENT_STEP, (num_frames - 1) // 2))


def load_commonroad(path: str | Path, current_frame: int | None = None) -> Scene:
    """Load a CommonRoad scenario XML; ``current_frame`` is the clip frame that is "now"."""
    path = Path(path)
    root = ET.parse(path).getroot()
    if root.tag != "commonRoad":
        raise ValueError(f"{path}: root element is <{root.tag}>, not <commonRoad>")
    step = float(root.get("timeStepSize", "nan"))
    if not math.isclose(step, TIME_STEP, rel_tol=1e-6):
        raise ValueError(f"{path}: timeStepSize {step} s, only {TIME_STEP} s is supported")

    tracks = sorted(_read_obstacles(root, path), key=lambda t: _id_key(t[0]))
    num_frames = 1 + max((int(t[1].max()) for t in tracks), default=-1)
    if current_frame is None:
        current_frame = default_current_frame(num_frames)
    # a map-only scenario (no dynamic obstacle) has no frames to check against
    if num_frames and not 0 <= current_frame < num_frames:
        raise ValueError(f"{path}: current_frame {current_frame} outside 0..{num_frames - 1}")
    shift = CURRENT_STEP - current_frame

    rows = []
    for obstacle_id, frames, obs_type, states in tracks:
        slots = frames + shift
        inside = (slots >= 0) & (slots < NUM_STEPS)
        if inside.any():
            rows.append((obstacle_id, slots[inside], obs_type, states[inside]))

    agents = Agents.empty(len(rows))
    for i, (obstacle_id, slots, obs_type, states) in enumerate(rows):
        x, y, orientation, speed = states.T
        agents.ids[i] = obstacle_id
        agents.valid[i, slots] = True
        agents.position[i, slots] = np.stack([x, y], -1)
        agents.heading[i, slots] = wrap_angle(orientation)
        agents.velocity[i, slots] = np.stack(
            [speed * np.cos(orientation), speed * np.sin(orientation)], -1
        )
        agents.object_type[i] = obs_type
    focal = _assign_categories(agents)

    benchmark_id = root.get("benchmarkID") or path.stem
    return Scene(
        scene_id=benchmark_id,
        source="commonroad",
        city=_location(benchmark_id),
        agents=agents,
        lanes=_read_lanelets(root),
        focal_index=focal,
        ego_index=-1,
        metadata={
            "commonroad_version": root.get("commonRoadVersion", ""),
            "num_frames": str(num_frames),
            "current_frame": str(current_frame),
        },
    )


def _read_obstacles(
    root: ET.Element, path: Path
) -> list[tuple[str, np.ndarray, ObjectType, np.ndarray]]:
    """Per dynamic obstacle: (id, frames (N,), type, states (N, 4) of x, y, orientation, speed)."""
    tracks = []
    for element in root:
        if element.tag == "obstacle":  # 2018b
            if (element.findtext("role") or "").strip() != "dynamic":
                continue
        elif element.tag != "dynamicObstacle":  # 2020a
            continue
        obstacle_id = element.get("id", "")
        states = [element.find("initialState"), *element.findall("trajectory/state")]
        where = f"{path}: obstacle {obstacle_id}"
        frames, values = [], []
        for state in states:
            if state is None:
                continue
            frames.append(int(_exact(state, "time", where)))
            values.append(
                (
                    _number(state, "position/point/x", where),
                    _number(state, "position/point/y", where),
                    _exact(state, "orientation", where),
                    _exact(state, "velocity", where),
                )
            )
        if not frames:
            continue
        frame_array = np.asarray(frames, np.int64)
        if len(np.unique(frame_array)) != len(frame_array):
            raise ValueError(f"{path}: obstacle {obstacle_id} has two states at one time step")
        obs_type = _OBJECT_TYPES.get((element.findtext("type") or "").strip(), ObjectType.UNKNOWN)
        tracks.append((obstacle_id, frame_array, obs_type, np.asarray(values, np.float64)))
    return tracks


def _assign_categories(agents: Agents) -> int:
    """Set AV2-style categories (see the module docstring); return the focal row or -1."""
    now = agents.valid[:, CURRENT_STEP]
    future = agents.valid[:, CURRENT_STEP + 1 :]
    future_steps = future.sum(axis=1)
    agents.category[:] = TrackCategory.FRAGMENT
    agents.category[now] = TrackCategory.UNSCORED
    agents.category[now & (future_steps > 0)] = TrackCategory.SCORED
    if not now.any():
        return -1
    # path length over steps where both ends are valid, "now" included as the start
    tail = agents.valid[:, CURRENT_STEP:]
    hops = np.linalg.norm(np.diff(agents.position[:, CURRENT_STEP:], axis=1), axis=-1)
    future_path = (hops * (tail[:, 1:] & tail[:, :-1])).sum(axis=1)
    candidates = np.flatnonzero(now)
    # lexsort keys: last is primary; the row index breaks the remaining ties (lowest id)
    order = np.lexsort((candidates, -future_path[candidates], -future_steps[candidates]))
    focal = int(candidates[order[0]])
    agents.category[focal] = TrackCategory.FOCAL
    return focal


def _read_lanelets(root: ET.Element) -> LaneGraph:
    lanelets = sorted(root.findall("lanelet"), key=lambda e: _id_key(e.get("id", "")))
    ids = [e.get("id", "") for e in lanelets]
    index = {lane: i for i, lane in enumerate(ids)}
    in_intersection = {
        ref.get("ref")
        for ref in root.iterfind("intersection/incoming/*")
        if ref.tag in ("successorsRight", "successorsStraight", "successorsLeft")
    }

    def links(element: ET.Element, tag: str) -> list[int]:
        refs = (e.get("ref") for e in element.findall(tag))
        return [index[r] for r in refs if r in index]

    def neighbor(element: ET.Element, tag: str) -> int:
        adjacent = element.find(tag)
        # an opposite-direction lanelet is oncoming traffic, not a lane to change into
        if adjacent is None or adjacent.get("drivingDir") != "same":
            return -1
        return index.get(adjacent.get("ref", ""), -1)

    lefts = [_bound(e, "leftBound") for e in lanelets]
    rights = [_bound(e, "rightBound") for e in lanelets]
    return LaneGraph.from_lists(
        ids=ids,
        centerlines=[midpoint_centerline(lb, rb) for lb, rb in zip(lefts, rights, strict=True)],
        left_boundaries=lefts,
        right_boundaries=rights,
        is_intersection=[lane in in_intersection for lane in ids],
        lane_type=[_lane_type(e) for e in lanelets],
        successors=[links(e, "successor") for e in lanelets],
        predecessors=[links(e, "predecessor") for e in lanelets],
        left_neighbor=[neighbor(e, "adjacentLeft") for e in lanelets],
        right_neighbor=[neighbor(e, "adjacentRight") for e in lanelets],
    )


def _bound(lanelet: ET.Element, tag: str) -> np.ndarray:
    where = f"lanelet {lanelet.get('id')} {tag}"
    points = lanelet.findall(f"{tag}/point")
    if len(points) < 2:
        raise ValueError(f"{where} has {len(points)} points, needs at least 2")
    return np.array([(_number(p, "x", where), _number(p, "y", where)) for p in points])


def _lane_type(lanelet: ET.Element) -> LaneType:
    for element in lanelet.findall("laneletType"):
        special = _LANE_TYPES.get((element.text or "").strip())
        if special is not None:
            return special
    return LaneType.VEHICLE


def _number(element: ET.Element, tag: str, where: str) -> float:
    text = element.findtext(tag)
    if text is None:
        raise ValueError(f"{where}: missing <{tag}>")
    return float(text)


def _exact(state: ET.Element, tag: str, where: str) -> float:
    """An ``<tag><exact>`` value; recorded trajectories carry no intervals."""
    return _number(state, f"{tag}/exact", where)


def _id_key(value: str) -> tuple[int, int | str]:
    """CommonRoad ids are integers; sort them numerically, anything else after, by text."""
    try:
        return (0, int(value))
    except ValueError:
        return (1, value)


def _location(benchmark_id: str) -> str:
    """The map name between country code and map number: USA_US101-3_3_T-1 → US101."""
    parts = benchmark_id.split("_")
    return parts[1].split("-")[0] if len(parts) > 1 else benchmark_id
