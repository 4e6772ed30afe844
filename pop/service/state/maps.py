"""Lane maps: inline in a request, or registered once (``PUT /v1/maps/{map_id}``) and cropped
per request to the lanes near its agents.

The crop goes through :class:`LaneIndex`, a uniform grid over the centreline segments
(long segments are cut into cell-sized pieces so that each piece touches at most four
cells), so a request over a whole city network looks at a few cells, never every lane.
Registered maps live in this process's memory, keyed by (tenant, map id): a tenant never
reads, replaces or deletes another tenant's map of the same id, and each tenant may hold at
most ``max_maps`` of them.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from itertools import chain
from typing import cast

import numpy as np

from pop.model.scene import LaneGraph, LaneType, point_segment_distance
from pop.service.errors import MAX_REPORTED_ERRORS, Conflict, FieldError, NotFound, RequestError
from pop.service.ops.auth import DEFAULT_TENANT
from pop.service.schemas import MapIn, MapInfo

LONG_LANE_M = 2000.0  # longer lanes are clipped to the agents' surroundings (bound_lanes)
MAX_INDEX_PIECES = 1_000_000  # grid pieces of one map's index, beside one per segment


def validate_map(
    map_in: MapIn, prefix: str, max_lanes: int, max_lane_points: int
) -> list[FieldError]:
    """Limit and consistency errors of a map; ``prefix`` is its field path (``map.``)."""
    errors: list[FieldError] = []
    if len(map_in.lanes) > max_lanes:
        return [FieldError(f"{prefix}lanes", f"at most {max_lanes} lanes, got {len(map_in.lanes)}")]
    seen: set[str] = set()
    for k, lane in enumerate(map_in.lanes):
        if lane.id in seen:
            errors.append(FieldError(f"{prefix}lanes[{k}].id", f"duplicate lane id {lane.id!r}"))
        seen.add(lane.id)
        for name in ("centerline", "left_boundary", "right_boundary"):
            line = getattr(lane, name)
            if line is not None and len(line) > max_lane_points:
                errors.append(
                    FieldError(
                        f"{prefix}lanes[{k}].{name}",
                        f"at most {max_lane_points} points, got {len(line)}",
                    )
                )
        if len(errors) >= MAX_REPORTED_ERRORS:
            break
    return errors


def lane_graph(map_in: MapIn) -> LaneGraph:
    """The request's lanes as the model's lane graph; links to unknown lane ids are dropped,
    as the AV2 loader drops links that leave its local map."""
    index = {lane.id: i for i, lane in enumerate(map_in.lanes)}

    def links(ids: list[str]) -> list[int]:
        return [index[i] for i in ids if i in index]

    lanes = map_in.lanes
    return LaneGraph.from_lists(
        ids=[lane.id for lane in lanes],
        # a centerline is required by the schema, so none of these is None
        centerlines=cast(list[np.ndarray], _polylines([lane.centerline for lane in lanes])),
        left_boundaries=_polylines([lane.left_boundary for lane in lanes]),
        right_boundaries=_polylines([lane.right_boundary for lane in lanes]),
        is_intersection=[lane.is_intersection for lane in lanes],
        lane_type=[int(LaneType[lane.type.upper()]) for lane in lanes],
        successors=[links(lane.successors) for lane in lanes],
        predecessors=[links(lane.predecessors) for lane in lanes],
    )


def _polylines(lines: list[list[tuple[float, float]] | None]) -> list[np.ndarray | None]:
    """Per lane an (n, 2) float32 view of one array built in one call: an inline map is
    read on every request, and one conversion per lane was most of its cost."""
    given = [line for line in lines if line is not None]
    if not given:
        return [None] * len(lines)
    flat = np.array(list(chain.from_iterable(given)), np.float32).reshape(-1, 2)
    views = iter(np.split(flat, np.cumsum([len(line) for line in given[:-1]])))
    return [None if line is None else next(views) for line in lines]


def bound_lanes(graph: LaneGraph, positions: np.ndarray, margin_m: float) -> LaneGraph:
    """The lane graph the model gets: lanes longer than ``LONG_LANE_M`` clipped to the box
    around ``positions`` (P, 2) grown by ``margin_m`` (the model looks 60 m around each agent;
    the crop margin is larger), in pieces where a lane leaves and re-enters it.

    The model cuts every lane near an agent into 5 m vectors over its whole length, so one
    lane across the coordinate range would be millions of vectors; clipped, its cost is that
    of the part near the agents. A graph without long lanes is returned as it is (the usual
    case: answers unchanged); with one, clipped lanes lose their boundaries and the graph
    its links, which the model does not read.
    """
    if len(graph) == 0 or len(positions) == 0:
        return graph
    seg = np.linalg.norm(np.diff(graph.points, axis=0), axis=1)
    starts = graph.offsets[:-1]
    ends = graph.offsets[1:]
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    lengths = cum[ends - 1] - cum[starts]  # segments across two lanes are not counted
    long = np.flatnonzero(lengths > LONG_LANE_M)
    if not len(long):
        return graph
    lo = positions.min(axis=0) - margin_m
    hi = positions.max(axis=0) + margin_m
    is_long = np.zeros(len(graph), bool)
    is_long[long] = True
    ids, lines, lefts, rights, inter, types = [], [], [], [], [], []
    for i in range(len(graph)):
        if not is_long[i]:
            pieces = [graph.centerline(i)]
            left: np.ndarray | None = graph.left_boundary(i)
            right: np.ndarray | None = graph.right_boundary(i)
        else:
            pieces = _clip_polyline(graph.centerline(i), lo, hi)
            left = right = None
        for k, piece in enumerate(pieces):
            ids.append(graph.ids[i] if not is_long[i] else f"{graph.ids[i]}#{k}")
            lines.append(piece)
            lefts.append(left if left is not None and len(left) else None)
            rights.append(right if right is not None and len(right) else None)
            inter.append(bool(graph.is_intersection[i]))
            types.append(int(graph.lane_type[i]))
    return LaneGraph.from_lists(
        ids=ids,
        centerlines=lines,
        left_boundaries=lefts,
        right_boundaries=rights,
        is_intersection=inter,
        lane_type=types,
    )


def _clip_polyline(line: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> list[np.ndarray]:
    """The parts of a polyline inside the box [lo, hi] (Liang-Barsky per segment)."""
    a = np.asarray(line[:-1], np.float64)
    d = np.asarray(line[1:], np.float64) - a
    t0 = np.zeros(len(a))
    t1 = np.ones(len(a))
    inside = np.ones(len(a), bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis in (0, 1):
            for p, q in ((-d[:, axis], a[:, axis] - lo[axis]), (d[:, axis], hi[axis] - a[:, axis])):
                r = q / p
                inside &= ~((p == 0) & (q < 0))
                t0 = np.where(p < 0, np.maximum(t0, r), t0)
                t1 = np.where(p > 0, np.minimum(t1, r), t1)
    inside &= t0 <= t1
    pieces: list[np.ndarray] = []
    current: list[np.ndarray] = []
    previous = -2
    for j in np.flatnonzero(inside).tolist():
        p, q = a[j] + t0[j] * d[j], a[j] + t1[j] * d[j]
        # a new piece where the previous segment was outside, or left the box
        if current and (j - 1 != previous or t0[j] > 0 or t1[previous] < 1):
            pieces.append(np.array(current))
            current = []
        if not current:
            current.append(p)
        current.append(q)
        previous = j
    if current:
        pieces.append(np.array(current))
    return pieces


class LaneIndex:
    """A uniform grid over a lane graph's centreline segments."""

    def __init__(self, graph: LaneGraph, cell_m: float) -> None:
        starts, ends, lanes = graph.segment_arrays()
        # single-point lanes have no segment: index them as zero-length ones
        single = np.flatnonzero(np.diff(graph.offsets) == 1)
        lone = graph.points[graph.offsets[single]]
        starts = np.concatenate([starts, lone]).astype(np.float64)
        ends = np.concatenate([ends, lone]).astype(np.float64)
        lanes = np.concatenate([lanes, single])

        # a map of a few very long segments (thousands of km) would be cut into billions of
        # pieces: past MAX_INDEX_PIECES the cells grow instead (a coarser grid, same answers)
        lengths = np.linalg.norm(ends - starts, axis=1)
        cell_m = max(cell_m, float(lengths.sum()) / MAX_INDEX_PIECES)
        self.cell_m = cell_m
        pieces = np.maximum(1, np.ceil(lengths / cell_m)).astype(int)
        seg = np.repeat(np.arange(len(starts)), pieces)
        k = np.arange(len(seg)) - np.repeat(np.cumsum(pieces) - pieces, pieces)
        step = (ends - starts)[seg] / pieces[seg, None]
        self.a = starts[seg] + k[:, None] * step
        self.b = self.a + step
        self.lane = lanes[seg]

        lo = np.floor(np.minimum(self.a, self.b) / cell_m).astype(np.int64)
        hi = np.floor(np.maximum(self.a, self.b) / cell_m).astype(np.int64)
        cell_keys, piece_ids = [], []
        for dx in (0, 1):
            for dy in (0, 1):
                inside = (lo[:, 0] + dx <= hi[:, 0]) & (lo[:, 1] + dy <= hi[:, 1])
                cell_keys.append(_key(lo[inside, 0] + dx, lo[inside, 1] + dy))
                piece_ids.append(np.flatnonzero(inside))
        keys = np.concatenate(cell_keys)
        ids = np.concatenate(piece_ids)
        order = np.argsort(keys, kind="stable")
        keys, self._pieces = keys[order], ids[order]
        unique, first = np.unique(keys, return_index=True)
        last = np.append(first[1:], len(keys))[: len(first)]  # no lanes: no cells
        self._cells = {
            int(key): (int(s), int(e)) for key, s, e in zip(unique, first, last, strict=True)
        }

    def lanes_near(self, points: np.ndarray, radius: float) -> np.ndarray:
        """Sorted indices of lanes whose centreline passes within ``radius`` of any point."""
        found: list[np.ndarray] = []
        reach = int(np.ceil(radius / self.cell_m))
        for p in np.asarray(points, np.float64).reshape(-1, 2):
            cx, cy = (int(c) for c in np.floor(p / self.cell_m))
            spans = [
                self._cells[key]
                for ix in range(cx - reach, cx + reach + 1)
                for iy in range(cy - reach, cy + reach + 1)
                if (key := ix * (1 << 32) + iy) in self._cells
            ]
            if not spans:
                continue
            idx = np.unique(np.concatenate([self._pieces[s:e] for s, e in spans]))
            near = point_segment_distance(p, self.a[idx], self.b[idx]) <= radius
            found.append(self.lane[idx[near]])
        return np.unique(np.concatenate(found)) if found else np.zeros(0, np.int64)


def _key(ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
    # cell coordinates stay far below 2**31 for any |coordinate| <= MAX_COORD_M
    return ix * (1 << 32) + iy


@dataclass
class RegisteredMap:
    graph: LaneGraph
    index: LaneIndex
    info: MapInfo


class MapStore:
    """Registered maps by (tenant, id); thread-safe so a PUT can build its index off the event
    loop. ``max_maps`` is per tenant."""

    def __init__(self, crop_radius_m: float, max_maps: int) -> None:
        self.crop_radius_m = crop_radius_m
        self.max_maps = max_maps
        self._maps: dict[tuple[str, str], RegisteredMap] = {}
        self._lock = threading.Lock()

    def put(
        self,
        map_id: str,
        map_in: MapIn,
        max_lanes: int,
        max_lane_points: int,
        tenant: str = DEFAULT_TENANT,
    ) -> tuple[MapInfo, bool]:
        """Register or replace ``map_id`` of ``tenant``; returns its info and whether it is
        new."""
        errors = validate_map(map_in, "", max_lanes, max_lane_points)
        if errors:
            raise RequestError(errors)
        graph = lane_graph(map_in)
        registered = RegisteredMap(
            graph=graph,
            index=LaneIndex(graph, cell_m=max(self.crop_radius_m / 2, 5.0)),
            info=map_info(map_id, graph),
        )
        key = (tenant, map_id)
        with self._lock:
            created = key not in self._maps
            held = sum(1 for t, _ in self._maps if t == tenant)
            if created and held >= self.max_maps:
                raise Conflict.at(
                    "map_id", f"{self.max_maps} maps are registered already (POP_MAX_MAPS)"
                )
            self._maps[key] = registered
        return registered.info, created

    def get(self, map_id: str, tenant: str = DEFAULT_TENANT) -> RegisteredMap:
        with self._lock:
            registered = self._maps.get((tenant, map_id))
        if registered is None:
            raise NotFound.at("map_id", f"no map registered as {map_id!r}")
        return registered

    def delete(self, map_id: str, tenant: str = DEFAULT_TENANT) -> None:
        with self._lock:
            if self._maps.pop((tenant, map_id), None) is None:
                raise NotFound.at("map_id", f"no map registered as {map_id!r}")

    def crop(self, map_id: str, positions: np.ndarray, tenant: str = DEFAULT_TENANT) -> LaneGraph:
        """The lanes of ``map_id`` within the crop radius of any of ``positions`` (P, 2)."""
        registered = self.get(map_id, tenant)
        lanes = registered.index.lanes_near(positions, self.crop_radius_m)
        return registered.graph.select(lanes)


def map_info(map_id: str, graph: LaneGraph) -> MapInfo:
    points = graph.points
    bounds = None
    if len(points):
        lo, hi = points.min(axis=0), points.max(axis=0)
        bounds = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
    return MapInfo(map_id=map_id, lanes=len(graph), points=len(points), bounds=bounds)
