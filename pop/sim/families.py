"""Scenario families: the traffic around the ego and the kind of junction its route must
cross soon after it starts, each a seeded procedure (``scenario.make_scenario``).

A family fixes the demand mix (walkers, cyclists, cars that pull over at the kerb and hide
what is behind them) and a *conflict*: the kind of link the ego's route takes at a junction
within its first ``CONFLICT_WINDOW_M``, read from SUMO's own link table
(``lane.getLinks``: direction, priority, foes). The reported families run on the two test
cities with sidewalks and crossings; ``traffic`` is the loop before issue 17 (cars only, two
junctions with foes in 200 m, the three cities).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from types import ModuleType

# the OpenStreetMap test cities (never seen in training) with sidewalks and crossings guessed
TEST_NETWORKS: tuple[str, ...] = ("braunschweig-walk", "ingolstadt-walk")
# the conflict lies this far along the route from the start edge's beginning: beyond where the
# lead-in (SUMO driving, 5 s at 5-14 m/s) takes the ego, within what the 8 s scored part reaches
CONFLICT_FROM_M = 30.0
CONFLICT_WINDOW_M = 130.0
DEMANDS_PER_NETWORK = 10  # a family's demand files per network (see scenario.make_scenario)
DEFAULT_FAMILY = "traffic"

# SUMO link states of a link with priority (major, green major, off-blinking): the rest must
# yield. A traffic light's states change; read at the route's choice, as the light shows.
PRIORITY_STATES = frozenset("MGO")
LEFT_TURNS = frozenset("lL")
STRAIGHT = frozenset("s")

_CROSSING_EDGE = re.compile(r"^:(.+)_c\d+$")  # a pedestrian crossing's internal edge


@dataclass(frozen=True)
class Family:
    name: str
    description: str
    conflict: str  # what the route must cross, see ``conflicts_of``
    networks: tuple[str, ...] = TEST_NETWORKS
    pedestrian_density: float = 0.0  # randomTrips --insertion-density of walkers
    bicycle_density: float = 0.0  # ... of cyclists
    stop_share: float = 0.0  # cars that pull over at the kerb for 10-90 s on their way
    min_conflicts: int = 1  # junctions with the conflict the route must cross...
    conflict_from_m: float = CONFLICT_FROM_M  # ... between these arcs of its start edge
    conflict_window_m: float = CONFLICT_WINDOW_M
    # the share of the drivers (and riders) near the ego who ignore right of way at junctions
    # (SUMO speed mode without its right-of-way bit): foes who do not yield to the ego. Drawn
    # per road user from the scenario's seed, so the same ones for every model.
    ignore_priority_share: float = 0.0
    # a staged appearance (pop.sim.staging.STAGES) placed ahead of the scored part's start
    stage: str | None = None
    # demand files per network the scenarios share (randomTrips takes seconds); None: each
    # scenario draws its own, as the loop before issue 17 did
    demand_pool: int | None = DEMANDS_PER_NETWORK


FAMILIES: dict[str, Family] = {
    f.name: f
    for f in (
        Family(
            DEFAULT_FAMILY,
            "cars only; two junctions with foe traffic in the first 200 m (the loop before "
            "issue 17)",
            "foes",
            networks=("braunschweig", "ingolstadt", "berlin"),
            min_conflicts=2,
            conflict_from_m=0.0,
            conflict_window_m=200.0,
            demand_pool=None,
        ),
        Family(
            "crossing",
            "straight across a junction with crossing traffic, which queues, parked cars "
            "and kerbside stops hide until it is close",
            "crossing",
            pedestrian_density=10.0,
            bicycle_density=5.0,
            stop_share=0.15,
            ignore_priority_share=0.3,
        ),
        Family(
            "merge",
            "into a road from a link that must yield, traffic on it hidden by the corner's queue",
            "merge",
            pedestrian_density=10.0,
            bicycle_density=5.0,
            stop_share=0.15,
            ignore_priority_share=0.3,
        ),
        Family(
            "turn",
            "left across oncoming traffic on a link without priority (an unprotected turn), "
            "oncoming cars hidden behind the queue turning the other way",
            "left_turn",
            pedestrian_density=10.0,
            bicycle_density=5.0,
            stop_share=0.15,
            ignore_priority_share=0.3,
        ),
        Family(
            "pedestrian",
            "through a junction with pedestrian crossings, walkers stepping out from "
            "between parked and queued cars",
            "crosswalk",
            pedestrian_density=120.0,
            bicycle_density=5.0,
            stop_share=0.25,
            ignore_priority_share=0.2,
        ),
        Family(
            "cyclist",
            "on streets shared with many cyclists, overtaking them and crossing their paths "
            "at a junction with foes",
            "cyclist",
            pedestrian_density=10.0,
            bicycle_density=60.0,
            stop_share=0.15,
            ignore_priority_share=0.3,
        ),
        *(
            Family(
                name,
                description,
                "any",
                pedestrian_density=10.0,
                bicycle_density=5.0,
                stop_share=0.15,
                min_conflicts=0,
                ignore_priority_share=0.2,
                stage=stage,
            )
            for name, stage, description in (
                (
                    "jaywalker",
                    "walker",
                    "a walker stepping out from behind a van parked at the kerb, outside any "
                    "crossing (Euro NCAP's obstructed nearside pedestrian)",
                ),
                (
                    "cyclist-out",
                    "cyclist",
                    "a cyclist leaving the bike path behind parked vans, across the ego's road",
                ),
                (
                    "driveway",
                    "driveway",
                    "a car pulling out of a driveway between parked cars, across the ego's road",
                ),
                (
                    "behind-bus",
                    "bus",
                    "a car crossing from a side road behind a bus at its stop, not yielding",
                ),
            )
        ),  # fmt: skip
    )
}
# the families of the reported results (``traffic`` is the old loop, kept for comparison);
# the staged ones make the appearance itself the conflict (issue 30)
JUNCTION_FAMILIES: tuple[str, ...] = ("crossing", "merge", "turn", "pedestrian", "cyclist")
STAGED_FAMILIES: tuple[str, ...] = ("jaywalker", "cyclist-out", "driveway", "behind-bus")
REPORTED_FAMILIES: tuple[str, ...] = (*JUNCTION_FAMILIES, *STAGED_FAMILIES)


def family(name: str) -> Family:
    try:
        return FAMILIES[name]
    except KeyError:
        raise ValueError(f"unknown family {name!r}: use one of {sorted(FAMILIES)}") from None


class LinkTable:
    """SUMO's junction links, read lazily and cached: what the ego's route meets."""

    def __init__(self, sumo: ModuleType) -> None:
        self.sumo = sumo
        self._links: dict[str, list[tuple]] = {}
        self._incoming: dict[str, list[str]] = {}
        self.crosswalk_junctions = {
            m.group(1) for e in sumo.edge.getIDList() if (m := _CROSSING_EDGE.match(e))
        }

    def incoming(self, junction: str) -> list[str]:
        if junction not in self._incoming:
            self._incoming[junction] = [
                e for e in self.sumo.junction.getIncomingEdges(junction) if not e.startswith(":")
            ]
        return self._incoming[junction]

    def links(self, edge: str) -> list[tuple]:
        """Every link leaving ``edge``'s lanes: SUMO's (lane, prio, open, foe, via, state,
        direction, length) tuples."""
        if edge not in self._links:
            lanes = range(self.sumo.edge.getLaneNumber(edge))
            self._links[edge] = [ln for k in lanes for ln in self.sumo.lane.getLinks(f"{edge}_{k}")]
        return self._links[edge]

    def bicycles_on(self, edge: str) -> bool:
        for k in range(self.sumo.edge.getLaneNumber(edge)):
            allowed = self.sumo.lane.getAllowed(f"{edge}_{k}")
            if not allowed or "bicycle" in allowed:
                return True
        return False

    def between(self, edge_in: str, edge_out: str) -> list[tuple]:
        return [ln for ln in self.links(edge_in) if ln[0].rsplit("_", 1)[0] == edge_out]

    def other_entries(self, edge_in: str, edge_out: str) -> list[str]:
        """The other roads entering the junction between ``edge_in`` and ``edge_out``,
        oncoming traffic (the reverse of ``edge_out``) excepted."""
        node = self.sumo.edge.getToJunction(edge_in)
        beyond = self.sumo.edge.getToJunction(edge_out)
        return [
            e for e in self.incoming(node)
            if e != edge_in and self.sumo.edge.getFromJunction(e) != beyond
        ]  # fmt: skip

    def conflicts_of(self, edge_in: str, edge_out: str) -> set[str]:
        """The conflict kinds of the ego's move from ``edge_in`` to ``edge_out``:

        - ``foes``: another road enters the junction (a crossing, a merge, a T);
        - ``crossing``: straight on, with traffic from another road entering that goes
          elsewhere than the ego (across or turning in front of it);
        - ``merge``: a yielding link, into a road that another entry also feeds;
        - ``left_turn``: a left turn on a yielding link (across oncoming traffic);
        - ``crosswalk``: the junction has pedestrian crossings;
        - ``cyclist``: another road enters and the ego's road carries bicycles (a shared
          lane or a bike lane beside the ego's).
        """
        links = self.between(edge_in, edge_out)
        if not links:
            return set()
        kinds: set[str] = set()
        others = self.other_entries(edge_in, edge_out)
        node = self.sumo.edge.getToJunction(edge_in)
        # (SUMO's hasFoe flag is whether a foe approaches now, not the junction's layout)
        yielding = all(ln[5] not in PRIORITY_STATES for ln in links)
        directions = {ln[6] for ln in links}
        if others:
            kinds.add("foes")
            crossed = any(
                ln[0].rsplit("_", 1)[0] != edge_out for o in others for ln in self.links(o)
            )
            if crossed and directions & STRAIGHT:
                kinds.add("crossing")
            if yielding and any(self.between(o, edge_out) for o in others):
                kinds.add("merge")
            if self.bicycles_on(edge_in):
                kinds.add("cyclist")
        if yielding and others and directions & LEFT_TURNS:
            kinds.add("left_turn")
        if node in self.crosswalk_junctions:
            kinds.add("crosswalk")
        return kinds
