"""Closed-loop scenarios on real OpenStreetMap cities: dense IDM background traffic, a warm-up,
then an ego route of a few hundred metres through junctions with cross or merging traffic.

A scenario is fully determined by ``(index, seed)``: the network, the demand and the SUMO
seed come from them, and the ego route is chosen by a seeded procedure from the (deterministic)
state after the warm-up. The same seed list therefore gives the same scenarios for every
model, and the rows of the results table are comparable.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from types import ModuleType

import numpy as np

from pop.data.scene import TIME_STEP
from pop.data.sumo.networks import WALKABLE, network_file, sumo_binary, sumo_home
from pop.data.sumo.simulate import (
    SimulationRun,
    add_kerb_stops,
    quiet_stdout,
    random_bicycle_trips,
    random_trips,
    random_walks,
)
from pop.data.sumo.vtypes import MAX_SPEED, vtype_additional
from pop.sim.families import DEFAULT_FAMILY, LinkTable, family

# Braunschweig and Ingolstadt are the test cities the models never saw; Berlin is in training.
NETWORKS: tuple[str, ...] = ("braunschweig", "ingolstadt", "berlin")
# randomTrips --insertion-density (vehicles per hour per km of lane): above the dataset's
# levels, for about six vehicles within 50 m of the ego per frame; denser Berlin slows the
# whole-city simulation (about half the steps/s at 110) more than it adds neighbours
DENSITY: dict[str, float] = {"berlin": 90.0, "braunschweig": 120.0, "ingolstadt": 300.0}
WARMUP_S = 120.0  # the networks fill from empty; by then traffic is in a steady state
EPISODE_S = 20.0  # 200 planner steps
# Before the scored part, SUMO drives the ego this long while it senses and streams (issue 30):
# road users present from the start then arrive at the scored part with the teacher's full
# 5 s history, and only those that appear later are partially observed.
LEAD_IN_S = 5.0

EGO_ID = "ego"
EGO_TYPE = "ego"
EGO_LENGTH = 4.6
EGO_WIDTH = 1.8
# The ego's vType: IDM like the others (SUMO only uses it while the ego is inserted; then
# the planner commands speeds), with decel 4.5 so that the planner's -4 brake is executable.
EGO_VTYPE = (
    f'  <vType id="{EGO_TYPE}" vClass="passenger" carFollowModel="IDM" accel="2.6" decel="4.5" '
    f'emergencyDecel="9" tau="1.0" minGap="2.5" length="{EGO_LENGTH}" width="{EGO_WIDTH}" '
    f'maxSpeed="{MAX_SPEED}" speedFactor="1" lcStrategic="1.0" color="1,0,0"/>\n'
)

# Ego route: long enough that the ego rarely finishes it within an episode (dense traffic
# moves at 5-10 m/s; an ego that arrives ends its episode early), with at least two
# junctions with foe traffic in its first 200 m, where the ego actually drives.
MIN_ROUTE_M = 250.0
MAX_ROUTE_M = 1500.0
MIN_NEIGHBOURS = 3  # vehicles within 50 m when the ego enters: dense traffic
MIN_MEAN_SPEED = 2.0  # m/s, their mean: traffic that flows, not a standing queue
RED_LIGHT_REJECT_M = 80.0  # no start with a red or yellow light this close ahead
SEARCH_ROUNDS = 6
MAX_START_TRIES = 40
INSERT_WAIT_STEPS = 30


class ScenarioError(RuntimeError):
    """The scenario has no acceptable ego route (the same for every model)."""


@dataclass(frozen=True)
class Scenario:
    index: int
    seed: int
    network: str
    density: float
    demand_seed: int
    sumo_seed: int
    warmup_s: float = WARMUP_S
    duration_s: float = EPISODE_S
    family: str = DEFAULT_FAMILY  # pop.sim.families: the demand mix, the route's conflict
    lead_in_s: float = LEAD_IN_S  # sensed but not scored, SUMO driving

    @property
    def id(self) -> str:
        base = f"{self.network}-s{self.seed}-{self.index:03d}"
        return base if self.family == DEFAULT_FAMILY else f"{self.family}-{base}"

    @property
    def steps(self) -> int:
        return round(self.duration_s / TIME_STEP)

    @property
    def lead_in_steps(self) -> int:
        return round(self.lead_in_s / TIME_STEP)

    def to_dict(self) -> dict:
        return {"id": self.id, **asdict(self)}


def make_scenario(
    index: int,
    seed: int,
    networks: tuple[str, ...] | None = None,
    duration_s: float = EPISODE_S,
    family_name: str = DEFAULT_FAMILY,
    lead_in_s: float = LEAD_IN_S,
) -> Scenario:
    """Scenario ``index`` of the list drawn with ``seed`` in a family: the family's networks
    (or ``networks``) in turn, seeds drawn. Families draw from their own streams, so
    scenario ``i`` of one family does not depend on the others."""
    spec = family(family_name)
    pool = networks or spec.networks
    network = pool[index % len(pool)]
    density = DENSITY.get(network.removesuffix(WALKABLE), 60.0)
    if spec.demand_pool is None:  # the loop before issue 17: its own demand per scenario
        rng = np.random.default_rng([seed, index])
        demand_seed, sumo_seed = (int(x) for x in rng.integers(0, 2**31 - 1, size=2))
        return Scenario(index, seed, network, density, demand_seed, sumo_seed,
                        duration_s=duration_s, lead_in_s=lead_in_s)  # fmt: skip
    # A family draws each scenario's SUMO seed (and so its ego start) but its demand from
    # a pool per network: randomTrips takes seconds, and hundreds of scenarios need not as
    # many demand files. Streams of their own per family, so that scenario i of one family
    # does not depend on the others.
    tag = [*family_name.encode()]
    slot = (index // len(pool)) % spec.demand_pool
    demand_seed = int(
        np.random.default_rng([seed, *tag, *network.encode(), slot]).integers(2**31 - 1)
    )
    sumo_seed = int(np.random.default_rng([seed, index, *tag]).integers(2**31 - 1))
    return Scenario(index, seed, network, density, demand_seed, sumo_seed,
                    duration_s=duration_s, family=family_name, lead_in_s=lead_in_s)  # fmt: skip


def simulation_run(scenario: Scenario) -> SimulationRun:
    """The demand of ``scenario``: its cars, and its family's walkers, cyclists and kerbside
    stops."""
    spec = family(scenario.family)
    return SimulationRun(
        scenario.network, scenario.density, scenario.demand_seed,
        duration_s=scenario.warmup_s + scenario.duration_s + 60.0,
        pedestrian_density=spec.pedestrian_density, bicycle_density=spec.bicycle_density,
        stop_share=spec.stop_share,
    )  # fmt: skip


@dataclass(frozen=True)
class EgoRoute:
    edges: tuple[str, ...]
    length_m: float
    junctions: tuple[str, ...]  # the junctions ahead with the family's conflict
    start_time_s: float  # when the ego entered
    neighbours_at_start: int


def libsumo() -> ModuleType:
    # libsumo reads SUMO_HOME (its data files) from the process environment
    os.environ.setdefault("SUMO_HOME", str(sumo_home()))
    with quiet_stdout():
        import libsumo as module
    return module


def prepare_files(scenario: Scenario, data_dir: Path) -> tuple[Path, Path, tuple[Path, ...]]:
    """Network, vehicle types and route files of ``scenario`` (cars; cyclists and walkers
    when its family has them), built once and cached on disk (``data_dir/networks``,
    ``data_dir/sim``): randomTrips is most of the set-up time."""
    net = network_file(scenario.network, data_dir / "networks")
    run = simulation_run(scenario)
    # absolute: randomTrips runs with its scratch folder as working directory
    folder = (data_dir / "sim" / f"{run.name}_{run.duration_s:g}s").resolve()
    types = folder / "types.add.xml"
    done = folder / "done"
    if not done.exists():
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=folder) as tmp:
            scratch = Path(tmp)
            made = [scratch / "routes.rou.xml"]
            random_trips(net.resolve(), made[0], run, scratch)
            if run.stop_share > 0:
                add_kerb_stops(net.resolve(), made[0], run)
            if run.bicycle_density > 0:
                made.append(random_bicycle_trips(net.resolve(), run, scratch))
            if run.pedestrian_density > 0:
                made.append(random_walks(net.resolve(), run, scratch))
            additional, _ = vtype_additional(scenario.demand_seed, varied=run.varied)
            (scratch / "types.add.xml").write_text(
                additional.replace("</additional>", EGO_VTYPE + "</additional>")
            )
            for path in [scratch / "types.add.xml", *made]:
                os.replace(path, folder / path.name)
            # last: a concurrent reader that sees the marker sees every file
            done.write_text("\n".join(p.name for p in made) + "\n")
    routes = tuple(folder / name for name in done.read_text().split())
    return net, types, routes


def start_sumo(scenario: Scenario, net: Path, types: Path, routes: tuple[Path, ...]) -> ModuleType:
    """libsumo started on the scenario (one simulation per process), warmed up."""
    sumo = libsumo()
    sumo.start([
        sumo_binary("sumo"),
        "-n", str(net), "-a", str(types), "-r", ",".join(str(r) for r in routes),
        "--step-length", f"{TIME_STEP:g}",
        "--lanechange.duration", "3",  # no lateral teleports, as in the training data
        # collisions: reported, cars drive on; physical overlap only, junctions included
        "--collision.action", "warn", "--collision.check-junctions",
        "--collision.mingap-factor", "0",
        "--time-to-teleport", "120", "--ignore-route-errors",
        "--seed", str(scenario.sumo_seed),
        "--no-step-log", "--no-warnings", "--duration-log.disable",
    ])  # fmt: skip
    sumo.simulationStep(scenario.warmup_s)
    return sumo


def insert_ego(sumo: ModuleType, scenario: Scenario) -> EgoRoute:
    """Choose the ego's route from the warmed-up traffic and insert the ego.

    Starts are edges where background vehicles are (dense traffic), in a seeded order;
    destinations are edges 150-800 m away; the fastest route between them must be at least
    250 m long and cross at least two junctions with foe traffic in its first 200 m. The
    ego must enter with at least three vehicles within 50 m that are moving (not a standing
    queue) and no red or yellow light within 80 m. Anything else is rejected; when a round
    over the occupied edges finds nothing, traffic runs 10 s more and the search repeats.
    """
    rng = np.random.default_rng([scenario.seed, scenario.index, 1])
    topology = _Topology(sumo)
    attempt = 0
    for _round in range(SEARCH_ROUNDS):
        # the edges vehicles are on now (read once: the insertion attempts below step the sim)
        occupied = [sumo.vehicle.getRoadID(v) for v in sorted(sumo.vehicle.getIDList())]
        tried: set[str] = set()
        for start in rng.permutation(np.array(occupied, dtype=object)):
            if start in tried or start not in topology.drivable:  # internal edges are not
                continue
            tried.add(start)
            if len(tried) > MAX_START_TRIES:
                break
            route = _route_from(sumo, topology, start, rng, scenario.family)
            if route is None:
                continue
            edges, length, junctions = route
            route_id = f"ego_route_{attempt}"
            attempt += 1
            sumo.route.add(route_id, list(edges))
            sumo.vehicle.add(EGO_ID, route_id, typeID=EGO_TYPE, departLane="best",
                             departPos="random_free", departSpeed="max")  # fmt: skip
            for _ in range(INSERT_WAIT_STEPS):
                sumo.simulationStep()
                if EGO_ID in sumo.vehicle.getIDList():
                    break
            if EGO_ID in sumo.vehicle.getIDList():
                neighbours = _moving_neighbours(sumo)
                if neighbours is not None:
                    return EgoRoute(edges, length, junctions, sumo.simulation.getTime(),
                                    neighbours)  # fmt: skip
            sumo.vehicle.remove(EGO_ID)
            sumo.simulationStep()
        sumo.simulationStep(sumo.simulation.getTime() + 10.0)
    raise ScenarioError(f"scenario {scenario.id}: no ego route found in {SEARCH_ROUNDS} rounds")


def _moving_neighbours(sumo: ModuleType) -> int | None:
    """The number of vehicles within 50 m of the just inserted ego, or None when the start is
    degenerate: too few of them, a standing queue, or a red light just ahead (the episode
    would be spent waiting)."""
    ego = np.asarray(sumo.vehicle.getPosition(EGO_ID))
    near = [
        v for v in sumo.vehicle.getIDList()
        if v != EGO_ID and np.linalg.norm(np.asarray(sumo.vehicle.getPosition(v)) - ego) <= 50.0
    ]  # fmt: skip
    if len(near) < MIN_NEIGHBOURS:
        return None
    if np.mean([sumo.vehicle.getSpeed(v) for v in near]) < MIN_MEAN_SPEED:
        return None
    red = any(
        dist < RED_LIGHT_REJECT_M and state in "rRuyY"
        for _tls, _link, dist, state in sumo.vehicle.getNextTLS(EGO_ID)
    )
    return None if red else len(near)


class _Topology:
    """Edges that allow cars, their lengths and midpoints, and the junctions' links."""

    def __init__(self, sumo: ModuleType) -> None:
        self.sumo = sumo
        self.links = LinkTable(sumo)
        self.drivable: dict[str, np.ndarray] = {}  # edge -> midpoint of its first lane
        for edge in sumo.edge.getIDList():
            if edge.startswith(":"):
                continue
            lanes = [f"{edge}_{k}" for k in range(sumo.edge.getLaneNumber(edge))]
            if any("passenger" in sumo.lane.getAllowed(lane) or not sumo.lane.getAllowed(lane)
                   for lane in lanes):  # fmt: skip
                shape = np.asarray(sumo.lane.getShape(lanes[0]))
                self.drivable[edge] = shape[len(shape) // 2]
        self.names = sorted(self.drivable)
        self.midpoints = np.stack([self.drivable[e] for e in self.names])


def _route_from(
    sumo: ModuleType,
    topology: _Topology,
    start: str,
    rng: np.random.Generator,
    family_name: str = DEFAULT_FAMILY,
) -> tuple[tuple[str, ...], float, tuple[str, ...]] | None:
    """A route from ``start`` whose first junctions have the family's conflict, at least
    ``min_conflicts`` of them between ``conflict_from_m`` and ``conflict_window_m`` of the
    start edge's beginning (the old loop: two junctions with foes in 200 m; the families:
    one 30-130 m on, beyond where the 5 s lead-in takes the ego and within what an 8 s scored
    part reaches; the staged families: none needed)."""
    spec = family(family_name)
    dist = np.linalg.norm(topology.midpoints - topology.drivable[start], axis=1)
    candidates = [topology.names[i] for i in np.flatnonzero((dist > 150.0) & (dist < 800.0))]
    if not candidates:
        return None
    for dest in rng.choice(np.array(candidates, dtype=object), size=min(12, len(candidates)),
                           replace=False):  # fmt: skip
        stage = sumo.simulation.findRoute(start, str(dest), vType=EGO_TYPE)
        edges = tuple(stage.edges)
        if len(edges) < 3 or not MIN_ROUTE_M <= stage.length <= MAX_ROUTE_M:
            continue
        # distances measured from the start edge's beginning bound those from the ego
        junctions, arc = [], 0.0
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            arc += sumo.lane.getLength(f"{a}_0")
            if arc > spec.conflict_window_m:
                break
            if arc >= spec.conflict_from_m and spec.conflict in topology.links.conflicts_of(a, b):
                junctions.append(sumo.edge.getToJunction(a))
        if len(junctions) >= spec.min_conflicts:
            return edges, float(stage.length), tuple(junctions)
    return None
