"""Road networks for the SUMO generator: the real OpenStreetMap cities that ship inside the
eclipse-sumo wheel, networks generated with ``netgenerate``, and their export to the
scene's lane graph."""

from __future__ import annotations

import gzip
import os
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from model.data.polyline import offset_polyline
from model.scene import LaneGraph, LaneType

if TYPE_CHECKING:
    import sumolib


def sumo_home() -> Path:
    """The SUMO installation inside the eclipse-sumo wheel (binaries, tools, networks)."""
    import sumo  # the eclipse-sumo package

    return Path(sumo.SUMO_HOME)


def sumo_binary(name: str) -> str:
    path = sumo_home() / "bin" / name
    if not path.exists():
        raise FileNotFoundError(f"SUMO tool {name!r} not found at {path}; install eclipse-sumo")
    return str(path)


def sumo_env() -> dict[str, str]:
    return {**os.environ, "SUMO_HOME": str(sumo_home())}


# Real city networks inside the wheel, relative to SUMO_HOME/tools.
CITY_NETWORKS: dict[str, str] = {
    "berlin": "game/DRT/osm.net.xml",  # Berlin, 2.6 x 3.3 km, 21 traffic lights
    "berlin-a10": "game/A10KW/osm.net.xml",  # the A10 motorway ring near Berlin
    "braunschweig": "game/bs3d/bs.net.xml",
    "ingolstadt": "game/fkk_in/ingolstadt.net.xml.gz",
}


@dataclass(frozen=True)
class GeneratedNetwork:
    """A ``netgenerate`` network: ``kind`` is grid, spider or rand; ``seed`` varies geometry."""

    kind: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.kind}-{self.seed}"

    def netgenerate_args(self) -> list[str]:
        rng = np.random.default_rng(1000 + self.seed)
        lanes = str(int(rng.integers(1, 4)))
        common = [
            "-L", lanes,
            "--default.speed", f"{rng.choice([11.11, 13.89, 16.67]):.2f}",
            "--no-turnarounds", "true",
            "--seed", str(self.seed),
        ]  # fmt: skip
        if self.kind == "grid":
            return [
                "--grid",
                "--grid.number", str(int(rng.integers(3, 6))),
                "--grid.length", f"{rng.uniform(120, 260):.0f}",
                "--grid.attach-length", "150",
                "--turn-lanes", "1", "--turn-lanes.length", "40",
                "--default-junction-type", "traffic_light",
                "--perturb-x", "10", "--perturb-y", "10",
                *common,
            ]  # fmt: skip
        if self.kind == "spider":
            return [
                "--spider",
                "--spider.arm-number", str(int(rng.integers(4, 8))),
                "--spider.circle-number", str(int(rng.integers(2, 5))),
                "--spider.space-radius", f"{rng.uniform(90, 160):.0f}",
                "--spider.attach-length", "100",
                "--tls.guess", "true", "--tls.guess.threshold", "30",
                *common,
            ]  # fmt: skip
        if self.kind == "rand":
            return [
                "--rand",
                "--rand.iterations", str(int(rng.integers(40, 90))),
                "--rand.min-distance", "120", "--rand.max-distance", "250",
                "--rand.min-angle", "60",
                "--tls.guess", "true",
                *common,
            ]  # fmt: skip
        raise ValueError(f"unknown generated network kind {self.kind!r}")


def parse_network_name(name: str) -> str | GeneratedNetwork:
    if name in CITY_NETWORKS:
        return name
    kind, _, seed = name.rpartition("-")
    if kind in ("grid", "spider", "rand") and seed.isdigit():
        return GeneratedNetwork(kind, int(seed))
    raise ValueError(
        f"unknown network {name!r}: use one of {sorted(CITY_NETWORKS)} or grid-N, spider-N, rand-N"
    )


def network_file(name: str, cache_dir: Path) -> Path:
    """The ``.net.xml`` for ``name``, copied from the wheel or generated, cached on disk."""
    cache_dir.mkdir(parents=True, exist_ok=True)
    target = cache_dir / f"{name}.net.xml"
    if target.exists():
        return target
    spec = parse_network_name(name)
    tmp = target.with_suffix(f".tmp{os.getpid()}")
    if isinstance(spec, str):
        source = sumo_home() / "tools" / CITY_NETWORKS[spec]
        if source.suffix == ".gz":
            with gzip.open(source, "rb") as src, open(tmp, "wb") as dst:
                shutil.copyfileobj(src, dst)
        else:
            shutil.copyfile(source, tmp)
    else:
        subprocess.run(
            [sumo_binary("netgenerate"), *spec.netgenerate_args(), "-o", str(tmp)],
            check=True,
            capture_output=True,
            env=sumo_env(),
        )
    tmp.replace(target)
    return target


def load_lane_graph(net_file: Path) -> LaneGraph:
    """All drivable lanes of a SUMO network (junction connectors flagged as intersections).

    Boundaries are the centreline offset by half the lane width on each side; successors
    follow the connections (through the junction's internal lane when there is one);
    neighbours are the adjacent lanes of the same edge (SUMO numbers lanes from the right).
    """
    import sumolib

    net = sumolib.net.readNet(str(net_file), withInternal=True)
    lanes = [
        lane
        for edge in net.getEdges(withInternal=True)
        if edge.getFunction() in ("", "internal")
        for lane in edge.getLanes()
        if lane_type_of(lane) is not None
    ]
    index = {lane.getID(): i for i, lane in enumerate(lanes)}
    successors: list[list[int]] = [[] for _ in lanes]
    for i, lane in enumerate(lanes):
        for conn in lane.getOutgoing():
            via = conn.getViaLaneID()
            target = via if via else conn.getToLane().getID()
            j = index.get(target)
            if j is not None and j not in successors[i]:
                successors[i].append(j)
    predecessors: list[list[int]] = [[] for _ in lanes]
    for i, succ in enumerate(successors):
        for j in succ:
            predecessors[j].append(i)

    centerlines, lefts, rights, types, left_nb, right_nb = [], [], [], [], [], []
    for lane in lanes:
        shape = np.asarray(lane.getShape(), np.float64)
        half = lane.getWidth() / 2.0
        centerlines.append(shape)
        lefts.append(offset_polyline(shape, half))
        rights.append(offset_polyline(shape, -half))
        types.append(lane_type_of(lane))
        siblings = lane.getEdge().getLanes()
        k = lane.getIndex()
        left_nb.append(index.get(siblings[k + 1].getID(), -1) if k + 1 < len(siblings) else -1)
        right_nb.append(index.get(siblings[k - 1].getID(), -1) if k > 0 else -1)
    return LaneGraph.from_lists(
        ids=[lane.getID() for lane in lanes],
        centerlines=centerlines,
        left_boundaries=lefts,
        right_boundaries=rights,
        is_intersection=[lane.getEdge().getFunction() == "internal" for lane in lanes],
        lane_type=types,
        successors=successors,
        predecessors=predecessors,
        left_neighbor=left_nb,
        right_neighbor=right_nb,
    )


def lane_type_of(lane: sumolib.net.lane.Lane) -> LaneType | None:
    """Drivable lanes only: car lanes, and bus lanes that are not shared foot/bike paths.
    OSM networks also hold sidewalks, bike paths and tram tracks, which scenes leave out."""
    if lane.allows("passenger"):
        return LaneType.VEHICLE
    if lane.allows("bus") and not lane.allows("pedestrian") and not lane.allows("bicycle"):
        return LaneType.BUS
    return None
