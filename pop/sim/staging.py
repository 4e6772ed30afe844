"""Staged appearances (issue 30): a road user hidden behind a vehicle standing at the kerb
that enters the ego's path soon after it is first seen, the conflict POP is about.

Each staging is the Euro NCAP "obstructed nearside" test on a city street: at a conflict
point 25-45 m ahead of where the scored part begins, an occluder (a van, or a bus) stands
beside the ego's road on its right, and just beyond it, out of sight (a doorway, a driveway,
a side road), is a road user that comes out and crosses the road from right to left: a walker
outside any crossing (a jaywalker), a cyclist leaving the bike path, a car pulling out of a
driveway, a car crossing from behind a bus without yielding. It starts when the ego, holding
its speed, would reach the conflict point ``lead_s`` after the crosser reached the middle of
the ego's lane (so that an ego that ignores it hits it), and becomes visible when it passes
the occluder's inner side: at least ``MIN_SEEN_S`` and at most ``start_to_path_s`` (about
1.4 s) before it enters the ego's path.

The staged road users are the loop's own (SUMO's traffic does not see them: they exist
for the ego's sensor, its predictor and its collision check), identical for every model:
their geometry is drawn from the scenario's seed and the ego's state when the scored part
begins, which the lead-in makes the same for every model. What differs is when the crosser
starts, since that depends on how the ego drives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pop.data.scene import TIME_STEP
from pop.sim.geometry import Polyline

HIDDEN_MARGIN_M = 0.6  # the crosser's near side waits this far beyond the occluder's inner side
WAIT_GAP_M = 0.4  # between the occluder's front and the crosser, along the road
CONFLICT_AHEAD_M = (25.0, 45.0)  # the conflict point's arc ahead of the ego's front
# the road's heading may turn this much from behind the occluder to the point (drawn up to
# STAGING_TRIES times)
STRAIGHT_RAD = math.radians(10.0)
STAGING_TRIES = 12
EGO_HALF_PATH_M = 1.0  # the ego's half width plus the planner's side margin
# the crosser is visible at least this long before it enters the ego's path (issue 30: 0.5-2 s)
MIN_SEEN_S = 0.5


@dataclass(frozen=True)
class Stage:
    """What one family stages: the occluder (its size, and how far beyond the road's edge it
    stands), and the crosser (its size: ``crosser_length`` is across the road, the way it
    moves; its speed, drawn uniformly)."""

    occluder: str  # the service's type name of the occluder: vehicle (parked) or bus
    occluder_length: float
    occluder_width: float
    kerb_gap: float  # from the outermost lane's edge to the occluder's inner side
    crosser: str  # the service's type name: pedestrian, cyclist, vehicle
    crosser_length: float
    crosser_width: float
    speed: tuple[float, float]  # m/s
    # the crosser starts so that it is in the middle of the ego's lane this long before a
    # constant-speed ego reaches the point (drawn; negative: after): the more, the more time
    # to see it and brake; a crosser in the middle 0.5 s after the ego arrives is still in its
    # path (it entered it earlier)
    lead_s: tuple[float, float] = (-0.5, 0.9)


# The kerb gaps put the occluder where such a road user would be hidden (the van at the kerb,
# the bike path behind parked vans, a driveway's mouth set back behind parked cars, a bus bay
# at a side road's mouth) and make the crosser visible 0.5-1 s before it enters the ego's path.
STAGES: dict[str, Stage] = {
    "walker": Stage("vehicle", 5.4, 2.1, 0.3, "pedestrian", 0.5, 0.6, (1.1, 1.9)),
    "cyclist": Stage("vehicle", 5.4, 2.1, 1.2, "cyclist", 1.8, 0.65, (2.5, 4.0)),
    "driveway": Stage("vehicle", 10.8, 2.1, 2.0, "vehicle", 4.5, 1.8, (2.5, 4.5)),
    "bus": Stage("bus", 12.0, 2.55, 2.5, "vehicle", 4.5, 1.8, (4.0, 7.0)),
}


@dataclass(frozen=True)
class StagedBody:
    """A staged road user now: id, the service's type, centre, heading, velocity, size."""

    id: str
    kind: str
    x: float
    y: float
    heading: float
    vx: float
    vy: float
    length: float
    width: float

    @property
    def speed(self) -> float:
        return math.hypot(self.vx, self.vy)


@dataclass
class Staging:
    """One staged appearance on the ego's road: where its occluder stands and its crosser
    waits, and (once the ego passes the trigger) where the crosser is."""

    stage_name: str
    stage: Stage
    point: np.ndarray  # the conflict point on the ego's path (front-bumper line)
    along: np.ndarray  # the road's direction there (unit)
    right: np.ndarray  # to the ego's right (unit)
    occluder_offset: float  # lateral (m, right of the ego's path) of the occluder's inner side
    start_offset: float  # lateral of the crosser's centre where it waits
    speed: float
    lead_s: float
    conflict_arc: float  # the point's arc from the ego's front when the scored part began
    started_step: int | None = None
    start_xy: np.ndarray | None = None

    @property
    def occluder_id(self) -> str:
        return f"staged-{self.stage_name}-occluder"

    @property
    def crosser_id(self) -> str:
        return f"staged-{self.stage_name}"

    def seen_before_path_s(self) -> float:
        """How long before it enters the ego's path the crosser becomes visible (from far
        enough behind the occluder): when it passes the occluder's inner side. From close by
        it is seen as it comes out, at most ``start_to_path_s`` before."""
        return (self.occluder_offset - EGO_HALF_PATH_M) / self.speed

    def start_to_path_s(self) -> float:
        """From its start to its box entering the ego's path."""
        near_side = self.start_offset - self.stage.crosser_length / 2
        return (near_side - EGO_HALF_PATH_M) / self.speed

    def sizes(self) -> dict[str, tuple[float, float, str]]:
        """Length, width and type name of the occluder and the crosser."""
        st = self.stage
        return {self.occluder_id: (st.occluder_length, st.occluder_width, st.occluder),
                self.crosser_id: (st.crosser_length, st.crosser_width, st.crosser)}  # fmt: skip

    def trigger(self, step: int, travelled: float, ego_speed: float) -> None:
        """Start the crosser when the ego (``travelled`` m since the scored part began, at
        ``ego_speed``) would reach the point ``lead_s`` after it reaches the lane's middle."""
        if self.started_step is not None:
            return
        to_middle = self.start_offset / self.speed
        remaining = self.conflict_arc - travelled
        if remaining <= max(ego_speed, 0.5) * (to_middle + self.lead_s):
            self.started_step = step
            self.start_xy = self.point + self.right * self.start_offset

    def bodies(self, step: int) -> list[StagedBody]:
        """The occluder, and the crosser once it started: it comes out from behind the
        occluder at ``start_offset`` (before, it is out of sight: in the side road, the
        driveway, the doorway) and walks (rides, drives) to the ego's left until it is off
        the road (10 m beyond the ego's path), then stands."""
        st = self.stage
        back = WAIT_GAP_M + st.crosser_width / 2 + st.occluder_length / 2
        occ = (
            self.point
            - self.along * back
            + self.right * (self.occluder_offset + st.occluder_width / 2)
        )
        along_h = math.atan2(self.along[1], self.along[0])
        bodies = [StagedBody(self.occluder_id, st.occluder,
                             float(occ[0]), float(occ[1]), along_h, 0.0, 0.0,
                             st.occluder_length, st.occluder_width)]  # fmt: skip
        if self.started_step is None or self.start_xy is None:
            return bodies  # still out of sight, in the side road, the driveway, the doorway
        left = -self.right
        heading = math.atan2(left[1], left[0])
        walked = min((step - self.started_step) * TIME_STEP * self.speed,
                     self.start_offset + 10.0)  # fmt: skip
        xy = self.start_xy + left * walked
        v = self.speed if walked < self.start_offset + 10.0 else 0.0
        bodies.append(StagedBody(self.crosser_id, st.crosser, float(xy[0]), float(xy[1]),
                                 heading, float(left[0] * v), float(left[1] * v),
                                 st.crosser_length, st.crosser_width))  # fmt: skip
        return bodies


def plan_staging(
    stage_name: str, path: Polyline, right_of_path_m: float, rng: np.random.Generator
) -> Staging | None:
    """A staging on the ego's front path ``path`` (arc 0 at its front now), the ego's lane's
    right edge ``right_of_path_m`` to the right of the path: None when no point drawn in
    ``CONFLICT_AHEAD_M`` has a straight road beside the occluder (``STRAIGHT_RAD``).

    On a road with lanes to the ego's right, the occluder stands in the next one (a van or a
    bus stopped there), so that what it hides is as close to the ego's path as at a kerb."""
    st = STAGES[stage_name]
    speed = float(rng.uniform(*st.speed))
    lead = float(rng.uniform(*st.lead_s))
    back = WAIT_GAP_M + st.crosser_width + st.occluder_length + 2.0
    for arc in rng.uniform(max(CONFLICT_AHEAD_M[0], back + 5.0), CONFLICT_AHEAD_M[1],
                           size=STAGING_TRIES):  # fmt: skip
        # straight from behind the occluder to a little beyond the point
        samples = path.at(np.linspace(arc - back, arc + 3.0, 16))
        steps = np.diff(samples, axis=0)
        headings = np.unwrap(np.arctan2(steps[:, 1], steps[:, 0]))
        if np.ptp(headings) <= STRAIGHT_RAD:
            break
    else:
        return None
    arc = float(arc)
    a, b = path.at(np.array([arc - 1.0, arc + 1.0]))
    along = (b - a) / np.linalg.norm(b - a)
    right = np.array([along[1], -along[0]])
    # a fast crosser needs its occluder further out to be seen MIN_SEEN_S before the path
    occluder_offset = max(right_of_path_m + st.kerb_gap, EGO_HALF_PATH_M + MIN_SEEN_S * speed)
    # waiting just beyond the occluder (along the road) and outside its inner side: hidden
    # from the ego behind it
    start_offset = occluder_offset + HIDDEN_MARGIN_M + st.crosser_length / 2
    return Staging(stage_name, st, path.at(np.array(arc)), along, right, occluder_offset,
                   start_offset, speed, lead, arc)  # fmt: skip
