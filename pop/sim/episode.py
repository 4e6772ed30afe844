"""One closed-loop episode: SUMO steps at 0.1 s; each step the ego senses the road users
(vehicles, cyclists, walkers) within 50 m that are in its line of sight, through a tracker
(:mod:`pop.sim.sensing`), the predictor forecasts them with the ego as a context agent,
the planner picks the ego's speed, and the metrics log what happened: collisions, near misses
and how long the sensor had seen the other road user of each."""

from __future__ import annotations

import math
import time
import zlib
from collections import deque
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from types import ModuleType

import numpy as np

from pop.data.paths import default_data_dir
from pop.data.scene import TIME_STEP
from pop.data.sumo.networks import Buildings, network_buildings
from pop.data.sumo.vtypes import MAX_SPEED
from pop.sim.families import family
from pop.sim.geometry import BodyTracker, Polyline, boxes_overlap, front_to_centre
from pop.sim.lanes import network_lanes
from pop.sim.metrics import (
    NEAR_MISS_M,
    NEAR_MISS_MIN_SPEED,
    Collision,
    CollisionCounter,
    authors_jerk,
    classify_collision,
    mean_abs_jerk,
    reaction_samples,
)
from pop.sim.planner import (
    DEFAULT_PLANNER,
    EgoState,
    Leader,
    Obstacle,
    PlannerConfig,
    RoutePath,
    plan_speed,
)
from pop.sim.protocol import (
    ConstantVelocityPredictor,
    FramePredictor,
    PredictedMode,
    SeenAgent,
    select_top_k,
)
from pop.sim.scenario import (
    EGO_ID,
    EGO_LENGTH,
    EGO_WIDTH,
    EgoRoute,
    Scenario,
    ScenarioError,
    insert_ego,
    prepare_files,
    start_sumo,
)
from pop.sim.sensing import NEAR_APPEARANCE_M, Body, Tracker, sensed
from pop.sim.staging import StagedBody, Staging, plan_staging

# Vehicles are tracked a little further out, so that the front-bumper path behind each
# centre is known by the time it comes into sensor range.
TRACK_RADIUS_M = 70.0
# The ego's path ahead covers the fastest rollout (29 m/s for 6 s) plus a margin.
PATH_AHEAD_M = MAX_SPEED * 6.0 + 20.0
APPEARANCE_SCORE_STEPS = 10  # the first second after an agent appears is scored online
# SUMO's speed modes: everything (the lead-in: SUMO drives the ego), and everything but the
# right of way at junctions (a driver who does not yield)
SPEED_MODE_SUMO = 31
SPEED_MODE_IGNORES_PRIORITY = 23
LANE_CHANGE_RAMP_M = 15.0  # a lane change the route needs is drawn as a ramp this long

# SUMO vehicle classes as the service's agent types (ObjectType names); cars, vans and
# trucks are "vehicle".
VCLASS_TYPES = {
    "bus": "bus", "coach": "bus",
    "motorcycle": "motorcyclist", "moped": "motorcyclist",
    "bicycle": "cyclist", "pedestrian": "pedestrian",
}  # fmt: skip


@dataclass
class EpisodeResult:
    scenario: dict
    model: str
    top_k: int
    route: dict
    steps: int
    arrived: bool
    dist_m: float
    jerk: float
    rc: float
    ct: int
    rct: int
    stopped_collisions: int
    collisions: list[dict]
    near_misses: list[dict]  # gaps under 0.5 m to a road user the ego did not collide with
    planner_failure_rate: float
    mean_predict_ms: float  # per frame sent to the predictor
    mean_agents: float  # road users sensed per frame
    missing_predictions: int  # agent-frames the predictor returned nothing for (cv used)
    mean_speed: float
    jerk_authors: float
    rc_authors: float  # mean a^2 * dt over the RC samples, the authors' formula
    rc_samples: int
    setup_s: float
    loop_s: float
    wall_s: float
    steps_per_s: float
    # agents first seen after the first step, and those of them first seen within 30 m (from
    # behind an occluder, not at the range's edge)
    appearances: int = 0
    near_appearances: int = 0
    # per appeared agent the model predicted, the mean error (m) of its most likely mode over
    # the first second after it appeared
    appearance_ade_1s: list[float] = field(default_factory=list)
    # issue 30: the sensed lead-in before the scored part (steps; SUMO drove), the vehicles
    # near the ego that ignored right of way, and the staged appearance (pop.sim.staging)
    lead_in_steps: int = 0
    ignoring_priority: int = 0
    staging: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def sensed_type(vehicle_class: str) -> str:
    return VCLASS_TYPES.get(vehicle_class, "vehicle")


def run_episode(
    scenario: Scenario,
    predictor: FramePredictor,
    top_k: int,
    data_dir: Path | None = None,
    planner: PlannerConfig = DEFAULT_PLANNER,
    trace: bool = False,
    occlusion: bool = True,
) -> EpisodeResult:
    """Run ``scenario`` with ``predictor`` for the neighbours, planning against their top-K
    modes. The predictor is opened and closed here; SUMO is started and closed here.
    ``data_dir`` caches networks and demand (default ``$POP_DATA_DIR`` or ``./data``);
    ``trace`` keeps a per-step log (time, ego speed, command, fallback, conflict, agents)
    in ``extra["trace"]``; ``occlusion`` False senses by range alone (the loop before
    issue 17), and True also lets the street's buildings hide what is behind them."""
    started = time.perf_counter()
    data_dir = data_dir or default_data_dir()
    net, types, routes = prepare_files(scenario, data_dir)
    buildings = (
        network_buildings(scenario.network, net, data_dir / "networks") if occlusion else None
    )
    sumo = start_sumo(scenario, net, types, routes)
    try:
        route = insert_ego(sumo, scenario)
        lanes = network_lanes(net.resolve())
        predictor.open(scenario.id, lanes)
        try:
            loop = _Loop(sumo, scenario, route, predictor, top_k, planner, trace, occlusion,
                         buildings)  # fmt: skip
            setup_s = time.perf_counter() - started
            loop.run()
        finally:
            predictor.close()
    finally:
        sumo.close()
    wall_s = time.perf_counter() - started
    return loop.result(predictor.name, setup_s, wall_s)


class _Loop:
    def __init__(
        self,
        sumo: ModuleType,
        scenario: Scenario,
        route: EgoRoute,
        predictor: FramePredictor,
        top_k: int,
        planner: PlannerConfig,
        trace: bool,
        occlusion: bool = True,
        buildings: Buildings | None = None,
    ) -> None:
        self.sumo, self.scenario, self.route = sumo, scenario, route
        self.occlusion, self.buildings = occlusion, buildings
        self.tracker = Tracker(np.random.default_rng([scenario.seed, scenario.index, 2]))
        # per road user: length, width and the service's type name
        self.sizes: dict[str, tuple[float, float, str]] = {}
        self.first_seen_m: dict[str, float] = {}  # per agent, its distance when first seen
        self.first_seen_step: dict[str, int] = {}
        self.appearances = 0
        self.near_appearances = 0
        self.new_this_step: list[str] = []
        # agents that appeared: the step, the first second of the mode predicted then, and
        # the errors so far; then each one's mean error (the first second after appearing)
        self.appeared: dict[str, tuple[int, np.ndarray, list[float]]] = {}
        self.appearance_errors: list[float] = []
        self.trace: list[dict] | None = [] if trace else None
        self.predictor, self.top_k, self.planner = predictor, top_k, planner
        self.geometry = RouteGeometry(sumo, route.edges)
        self.bodies = BodyTracker()
        self.fallback = ConstantVelocityPredictor()
        self.ego_fronts: deque[tuple[float, float]] = deque()
        self.collisions = CollisionCounter()
        self.near_misses = CollisionCounter()
        self.speeds: list[float] = []
        self.rc_accels: list[np.ndarray] = []
        self.predict_s: list[float] = []
        self.agent_counts: list[int] = []
        self.failures = 0
        self.missing = 0
        self.steps = 0
        self.arrived = False
        self.loop_s = 0.0
        spec = family(scenario.family)
        self.lead_in = scenario.lead_in_steps
        # per vehicle near the ego, whether it ignores right of way (decided once, seeded)
        self.ignore_share = spec.ignore_priority_share
        self.priority_decided: set[str] = set()
        self.ignoring_priority: set[str] = set()
        self.stage_name = spec.stage
        self.staging: Staging | None = None
        self.staged: list[StagedBody] = []

        tc = sumo.constants
        # the lead-in: SUMO drives the ego (the same lead-in for every model); the planner
        # takes over when the scored part begins
        sumo.vehicle.setSpeedMode(EGO_ID, SPEED_MODE_SUMO)
        sumo.vehicle.setLaneChangeMode(EGO_ID, 513)  # strategic changes only
        sumo.vehicle.subscribeContext(
            EGO_ID, tc.CMD_GET_VEHICLE_VARIABLE, TRACK_RADIUS_M,
            [tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED, tc.VAR_ACCELERATION,
             tc.VAR_LENGTH, tc.VAR_WIDTH, tc.VAR_VEHICLECLASS],
        )  # fmt: skip
        # walkers too: their entries land in the same results (without a vehicle class)
        sumo.vehicle.subscribeContext(
            EGO_ID, tc.CMD_GET_PERSON_VARIABLE, TRACK_RADIUS_M,
            [tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED],
        )  # fmt: skip
        self.tc = tc
        self.odometer_start = sumo.vehicle.getDistance(EGO_ID)
        self.odometer = self.odometer_start

    def run(self) -> None:
        """The lead-in (``lead_in`` steps: sensed, streamed, SUMO driving, nothing scored),
        then the scored part (``scenario.steps``, the planner driving)."""
        sumo = self.sumo
        t0 = time.perf_counter()
        for step in range(self.lead_in + self.scenario.steps):
            scoring = step >= self.lead_in
            if step == self.lead_in:
                self._begin_scoring(step)
            self._step(step, scoring)
            self.steps += scoring
            sumo.simulationStep()
            if EGO_ID not in sumo.vehicle.getIDList():
                self.arrived = True  # it left the network at the end of its route
                break
            if scoring:
                self.speeds.append(sumo.vehicle.getSpeed(EGO_ID))
                self.odometer = sumo.vehicle.getDistance(EGO_ID)
                self._collisions(step)
        self.loop_s = time.perf_counter() - t0

    def _begin_scoring(self, step: int) -> None:
        """The planner takes the ego over; the odometer and the speeds start; a staged
        family's appearance is placed on the road ahead (from the ego's state now, the
        lead-in's end, which is the same for every model)."""
        sumo = self.sumo
        # see simulators.md: keep accel/decel limits and red-light braking; bit 8 (SUMO's
        # right of way at junctions) only when the planner asks for it
        sumo.vehicle.setSpeedMode(EGO_ID, 30 if self.planner.right_of_way else 22)
        self.odometer_start = self.odometer = sumo.vehicle.getDistance(EGO_ID)
        self.speeds = [sumo.vehicle.getSpeed(EGO_ID)]
        if self.stage_name is None:
            return
        path = self._path_ahead(sumo.vehicle.getAngle(EGO_ID))
        right = sumo.lane.getWidth(sumo.vehicle.getLaneID(EGO_ID)) / 2  # its lane's right edge
        rng = np.random.default_rng([self.scenario.seed, self.scenario.index, 4])
        self.staging = plan_staging(self.stage_name, path.front, right, rng)
        if self.staging is None:
            raise ScenarioError(
                f"scenario {self.scenario.id}: the road turns before the staged "
                f"{self.stage_name}'s point (the same for every model)"
            )
        self.sizes.update(self.staging.sizes())

    def _path_ahead(self, angle_deg: float) -> RoutePath:
        """The ego's front path now: the part it drove, then its route's lanes ahead."""
        vehicle = self.sumo.vehicle
        return self.geometry.path(
            list(self.ego_fronts), angle_deg, vehicle.getLaneID(EGO_ID),
            vehicle.getLanePosition(EGO_ID), vehicle.getRouteIndex(EGO_ID),
        )  # fmt: skip

    def _ignore_priority(self, context: dict) -> None:
        """Decide once per vehicle near the ego whether it ignores right of way: a seeded
        share of them (the same vehicles for every model), by SUMO's speed mode."""
        if self.ignore_share <= 0.0:
            return
        for vid, var in context.items():
            if vid == EGO_ID or vid in self.priority_decided or self.tc.VAR_VEHICLECLASS not in var:
                continue
            self.priority_decided.add(vid)
            if ignores_priority(self.scenario, vid, self.ignore_share):
                self.sumo.vehicle.setSpeedMode(vid, SPEED_MODE_IGNORES_PRIORITY)
                self.ignoring_priority.add(vid)

    def _step(self, step: int, scoring: bool = True) -> None:
        sumo, tc = self.sumo, self.tc
        context = sumo.vehicle.getContextSubscriptionResults(EGO_ID)
        now = sumo.simulation.getTime()
        self._ignore_priority(context)
        poses: dict[str, tuple[float, float, float]] = {}
        for vid, var in context.items():
            x, y = var[tc.VAR_POSITION]
            length = self._size(vid, var)[0]
            poses[vid] = self.bodies.update(vid, step, x, y, var[tc.VAR_ANGLE], length)
        self.bodies.forget_except(set(context))
        ex, ey, eh = poses[EGO_ID]
        ego_xy = np.array([ex, ey])
        if self.staging is not None:
            self.staging.trigger(step, self.odometer - self.odometer_start,
                                 context[EGO_ID][tc.VAR_SPEED])  # fmt: skip
            self.staged = self.staging.bodies(step)
            for body in self.staged:
                poses[body.id] = (body.x, body.y, body.heading)
        present = [*context, *(b.id for b in self.staged)]  # SUMO's road users, then staged
        if scoring:
            self._near_misses(step, poses, context)

        self.new_this_step = []
        bodies = [Body(vid, *poses[vid], *self.sizes[vid][:2]) for vid in present]
        visible = sensed((ex, ey), bodies, self.occlusion, buildings=self.buildings)
        self.tracker.forget_except(visible)
        seen: list[SeenAgent] = []
        for vid in present:
            if vid == EGO_ID or vid not in visible:
                continue
            kind = self.sizes[vid][2]
            x, y, h, vx, vy = self.tracker.report(vid, kind, step, *poses[vid])
            seen.append(SeenAgent(vid, kind, x, y, h, vx, vy))
            if vid not in self.first_seen_m:
                self.first_seen_step[vid] = step
                self.first_seen_m[vid] = distance = math.hypot(x - ex, y - ey)
                # seen before the scored part (the lead-in included) is no appearance
                if step > self.lead_in:
                    self.appearances += 1
                    self.near_appearances += distance < NEAR_APPEARANCE_M
                    self.new_this_step.append(vid)
        if scoring:
            self.agent_counts.append(len(seen))

        predictions: dict[str, list[PredictedMode]] = {}
        if seen:  # a frame without vehicles in range is not sent
            # the ego goes with every frame as context: the models see the car the others
            # react to, and never predict it
            v = context[EGO_ID][tc.VAR_SPEED]
            ego = SeenAgent(EGO_ID, "vehicle", ex, ey, eh, v * math.cos(eh), v * math.sin(eh),
                            predict=False)  # fmt: skip
            clock = time.perf_counter()
            predictions = self.predictor.predict(now, [ego, *seen])
            self.predict_s.append(time.perf_counter() - clock)
        self._score_appearances(step, poses, predictions)

        ego_var = context[EGO_ID]
        self._remember_front(ego_var[tc.VAR_POSITION])
        if not scoring:  # the lead-in: SUMO drives, nothing is scored
            return
        obstacles = []
        for agent in seen:
            modes = predictions.get(agent.id)
            if not modes:
                self.missing += 1
                modes = self.fallback.predict(now, [agent])[agent.id]
            kept = select_top_k(modes, self.top_k)
            length, width, _ = self.sizes[agent.id]
            obstacles.append(Obstacle(agent.id, agent.x, agent.y, agent.heading, length, width,
                                      np.stack([m.trajectory for m in kept])))  # fmt: skip

        path = self._path_ahead(ego_var[tc.VAR_ANGLE])
        speed = ego_var[tc.VAR_SPEED]
        plan = plan_speed(
            EgoState(speed, EGO_LENGTH, EGO_WIDTH), path, obstacles,
            stop_at=self._red_light(speed), leader=self._leader(), config=self.planner,
        )  # fmt: skip
        self.failures += plan.failed
        sumo.vehicle.setSpeed(EGO_ID, plan.speed)
        if self.trace is not None:
            self.trace.append({
                "t": round(now, 1), "x": round(ex, 3), "y": round(ey, 3),
                "speed": round(speed, 3), "command": round(plan.speed, 3),
                "failed": plan.failed, "conflict": plan.conflict, "agents": len(seen),
                "lane": sumo.vehicle.getLaneID(EGO_ID),
            })  # fmt: skip

        # vehicles only: the reaction cost is braking imposed on traffic
        others = [v for v in context if v != EGO_ID and tc.VAR_ACCELERATION in context[v]]
        if others:
            self.rc_accels.append(reaction_samples(
                ego_xy, eh,
                np.array([poses[v][:2] for v in others]),
                np.array([poses[v][2] for v in others]),
                np.array([context[v][tc.VAR_ACCELERATION] for v in others]),
            ))  # fmt: skip

    def _size(self, vid: str, var: dict) -> tuple[float, float, str]:
        """Length, width and type name of a road user, read once: a vehicle's come with its
        subscription, a walker's from its person type."""
        if vid not in self.sizes:
            tc = self.tc
            if tc.VAR_VEHICLECLASS in var:
                self.sizes[vid] = (var[tc.VAR_LENGTH], var[tc.VAR_WIDTH],
                                   sensed_type(var[tc.VAR_VEHICLECLASS]))  # fmt: skip
            else:
                person = self.sumo.person
                self.sizes[vid] = (person.getLength(vid), person.getWidth(vid), "pedestrian")
        return self.sizes[vid]

    def _near_misses(
        self, step: int, poses: dict[str, tuple[float, float, float]], context: dict
    ) -> None:
        """Road users (seen or not) whose box comes within ``NEAR_MISS_M`` of the moving
        ego's without touching it, not from behind; collisions are dropped from them at the
        end."""
        tc = self.tc
        speed = context[EGO_ID][tc.VAR_SPEED]
        others = [v for v in context if v != EGO_ID] + [b.id for b in self.staged]
        if speed < NEAR_MISS_MIN_SPEED or not others:
            return
        staged_speed = {b.id: b.speed for b in self.staged}
        ex, ey, eh = poses[EGO_ID]
        centre = np.array([poses[v][:2] for v in others])
        heading = np.array([poses[v][2] for v in others])
        half_l = np.array([self.sizes[v][0] / 2 for v in others])
        half_w = np.array([self.sizes[v][1] / 2 for v in others])
        args = (centre, heading, half_l, half_w)
        near = boxes_overlap(np.array([ex, ey]), eh, EGO_LENGTH / 2 + NEAR_MISS_M,
                             EGO_WIDTH / 2 + NEAR_MISS_M, *args)  # fmt: skip
        touching = boxes_overlap(np.array([ex, ey]), eh, EGO_LENGTH / 2, EGO_WIDTH / 2, *args)
        for k in np.flatnonzero(near & ~touching):
            vid = others[k]
            kind = classify_collision((ex, ey), eh, speed, centre[k], heading[k])
            if kind != "front_side":
                continue
            other_speed = staged_speed[vid] if vid in staged_speed else context[vid][tc.VAR_SPEED]
            event = Collision(step, self.sumo.simulation.getTime(), vid, "near_miss", "gap",
                              speed, other_speed, self.sizes[vid][2])  # fmt: skip
            self.near_misses.report(self._seen(event))

    def _seen(self, event: Collision) -> Collision:
        """``event`` with how long the sensor had seen its other road user."""
        first = self.first_seen_step.get(event.other)
        if first is None:
            return event
        return replace(event, seen_for_s=round((event.step - first) * TIME_STEP, 1),
                       appeared=first > self.lead_in)  # fmt: skip

    def _score_appearances(
        self,
        step: int,
        poses: dict[str, tuple[float, float, float]],
        predictions: dict[str, list[PredictedMode]],
    ) -> None:
        """The online error of the most likely mode predicted when an agent appeared, over
        its first second: the mean distance to where the agent really was (SUMO's truth,
        hidden or not) on each of the next ten steps it stays tracked."""
        for vid, (since, trajectory, errors) in list(self.appeared.items()):
            if vid in poses:  # trajectory[j] is the prediction for j + 1 steps after since
                errors.append(math.dist(poses[vid][:2], trajectory[step - since - 1]))
            if step - since >= APPEARANCE_SCORE_STEPS or vid not in poses:
                if errors:
                    self.appearance_errors.append(float(np.mean(errors)))
                del self.appeared[vid]
        for vid in self.new_this_step:
            modes = predictions.get(vid)
            if modes:  # the model's own answer, not the fallback
                self.appeared[vid] = (step, modes[0].trajectory[:APPEARANCE_SCORE_STEPS], [])

    def _remember_front(self, front: tuple[float, float]) -> None:
        if not self.ego_fronts or math.dist(self.ego_fronts[-1], front) > 1e-6:
            self.ego_fronts.append(front)
        # keep about a car length of driven path: the centre lies half a length back
        while len(self.ego_fronts) > 2:
            pts = np.asarray(self.ego_fronts)
            if np.linalg.norm(np.diff(pts[1:], axis=0), axis=1).sum() < EGO_LENGTH + 2.0:
                break
            self.ego_fronts.popleft()

    def _red_light(self, speed: float) -> float | None:
        """The arc of the stop line to stop at: the next red light, or a yellow one that the
        ego can still stop for."""
        for _tls, _link, dist, state in self.sumo.vehicle.getNextTLS(EGO_ID):
            if dist > PATH_AHEAD_M:
                break
            stop = max(dist - 1.0, 0.0)
            if state in "rRu":
                return stop
            if state in "yY":
                if speed**2 / (2 * self.planner.max_deceleration) < stop:
                    return stop
                return None  # too late to stop: drive through, as a driver would
        return None

    def _leader(self) -> Leader | None:
        found = self.sumo.vehicle.getLeader(EGO_ID, PATH_AHEAD_M)
        if not found or not found[0]:
            return None
        return Leader(float(found[1]), self.sumo.vehicle.getSpeed(found[0]))

    def _collisions(self, step: int) -> None:
        for event in ego_collisions(self.sumo, step) + self._staged_collisions(step):
            self.collisions.report(self._seen(event))

    def _staged_collisions(self, step: int) -> list[Collision]:
        """Collisions with the staged road users (SUMO does not know them): the ego's box
        after this step against theirs."""
        if self.staging is None:
            return []
        sumo = self.sumo
        ex, ey, eh = _centre_of(sumo.vehicle, EGO_ID)
        speed = sumo.vehicle.getSpeed(EGO_ID)
        events = []
        for body in self.staging.bodies(step + 1):
            touching = boxes_overlap(
                np.array([ex, ey]), eh, EGO_LENGTH / 2, EGO_WIDTH / 2,
                np.array([[body.x, body.y]]), np.array([body.heading]),
                np.array([body.length / 2]), np.array([body.width / 2]),
            )  # fmt: skip
            if touching[0]:
                kind = classify_collision((ex, ey), eh, speed, (body.x, body.y), body.heading)
                events.append(Collision(step, sumo.simulation.getTime(), body.id, kind, "staged",
                                        speed, body.speed, body.kind))  # fmt: skip
        return events

    def result(self, model: str, setup_s: float, wall_s: float) -> EpisodeResult:
        rc = np.concatenate(self.rc_accels) if self.rc_accels else np.zeros(0)
        collided = {c.other for c in self.collisions.events}  # their near misses drop
        steps = max(self.steps, 1)
        return EpisodeResult(
            scenario=self.scenario.to_dict(),
            model=model,
            top_k=self.top_k,
            route={
                "edges": len(self.route.edges),
                "length_m": round(self.route.length_m, 2),
                "junctions": list(self.route.junctions),
                "start_time_s": self.route.start_time_s,
                "neighbours_at_start": self.route.neighbours_at_start,
            },
            steps=self.steps,
            arrived=self.arrived,
            dist_m=float(self.odometer - self.odometer_start),
            jerk=mean_abs_jerk(self.speeds),
            rc=float(np.abs(rc).mean()) if len(rc) else 0.0,
            ct=self.collisions.count("front_side"),
            rct=self.collisions.count("rear"),
            stopped_collisions=self.collisions.count("stopped"),
            collisions=[asdict(e) for e in self.collisions.events],
            near_misses=[asdict(e) for e in self.near_misses.events if e.other not in collided],
            planner_failure_rate=self.failures / steps,
            mean_predict_ms=1000.0 * float(np.mean(self.predict_s)) if self.predict_s else 0.0,
            mean_agents=float(np.mean(self.agent_counts)) if self.agent_counts else 0.0,
            missing_predictions=self.missing,
            mean_speed=float(np.mean(self.speeds)),
            jerk_authors=authors_jerk(self.speeds),
            rc_authors=float((rc**2 * TIME_STEP).mean()) if len(rc) else 0.0,
            rc_samples=len(rc),
            setup_s=setup_s,
            loop_s=self.loop_s,
            wall_s=wall_s,
            steps_per_s=self.steps / self.loop_s if self.loop_s > 0 else 0.0,
            appearances=self.appearances,
            near_appearances=self.near_appearances,
            appearance_ade_1s=[round(e, 3) for e in self.appearance_errors],
            lead_in_steps=self.lead_in,
            ignoring_priority=len(self.ignoring_priority),
            staging=self._staging_record(),
            extra={"trace": self.trace} if self.trace is not None else {},
        )

    def _staging_record(self) -> dict:
        """What was staged and when its crosser was first seen (relative to its start)."""
        st = self.staging
        if st is None:
            return {}
        first = self.first_seen_step.get(st.crosser_id)
        started = st.started_step
        seen_after = None if first is None or started is None else (first - started) * TIME_STEP
        return {
            "stage": st.stage_name, "crosser": st.crosser_id,
            "conflict_arc_m": round(st.conflict_arc, 2), "speed": round(st.speed, 2),
            "lead_s": round(st.lead_s, 2),
            "seen_before_path_s": round(st.seen_before_path_s(), 2),
            "start_to_path_s": round(st.start_to_path_s(), 2),
            "started_step": started,
            "first_seen_after_start_s": None if seen_after is None else round(seen_after, 1),
        }  # fmt: skip


def ignores_priority(scenario: Scenario, vehicle: str, share: float) -> bool:
    """Whether ``vehicle`` of ``scenario`` is one of the ``share`` of drivers who ignore right
    of way: a hash of the scenario's seed, index and the vehicle's id, so the same vehicles for
    every model and every run."""
    key = f"{scenario.seed}/{scenario.index}/{vehicle}".encode()
    return zlib.crc32(key) / 2**32 < share


def ego_collisions(sumo: ModuleType, step: int) -> list[Collision]:
    """The collisions SUMO reported in the last step that involve the ego (with a vehicle,
    a cyclist or a walker), classified."""
    events = []
    for c in sumo.simulation.getCollisions():
        if EGO_ID not in (c.collider, c.victim):
            continue
        other = c.victim if c.collider == EGO_ID else c.collider
        if other in sumo.vehicle.getIDList():
            domain, other_type = sumo.vehicle, sensed_type(sumo.vehicle.getVehicleClass(other))
        elif other in sumo.person.getIDList():
            domain, other_type = sumo.person, "pedestrian"
        else:
            continue
        ego, them = _centre_of(sumo.vehicle, EGO_ID), _centre_of(domain, other)
        ego_speed = sumo.vehicle.getSpeed(EGO_ID)
        kind = classify_collision(ego[:2], ego[2], ego_speed, them[:2], them[2])
        events.append(Collision(step, sumo.simulation.getTime(), other, kind, c.type, ego_speed,
                                domain.getSpeed(other), other_type))  # fmt: skip
    return events


def _centre_of(domain: ModuleType, vid: str) -> tuple[float, float, float]:
    """A vehicle's or a walker's centre and heading (``domain``: ``sumo.vehicle`` or
    ``sumo.person``)."""
    x, y = domain.getPosition(vid)
    return front_to_centre(x, y, domain.getAngle(vid), domain.getLength(vid))


class RouteGeometry:
    """The ego's front-bumper path along its route, through the junctions' internal lanes,
    from SUMO's lane shapes and links (cached per lane)."""

    def __init__(self, sumo: ModuleType, edges: tuple[str, ...]) -> None:
        self.sumo = sumo
        self.edges = edges
        self._lanes: dict[str, tuple[Polyline, float, float, str]] = {}
        self._links: dict[str, list[tuple[str, str]]] = {}

    def lane(self, lane_id: str) -> tuple[Polyline, float, float, str]:
        """Shape, SUMO length, speed limit and edge of a lane."""
        if lane_id not in self._lanes:
            s = self.sumo.lane
            shape = Polyline.from_points(np.asarray(s.getShape(lane_id)))
            self._lanes[lane_id] = (shape, s.getLength(lane_id), s.getMaxSpeed(lane_id),
                                    s.getEdgeID(lane_id))  # fmt: skip
        return self._lanes[lane_id]

    def links(self, lane_id: str) -> list[tuple[str, str]]:
        """(target lane, internal via lane or "") of each link leaving a lane."""
        if lane_id not in self._links:
            self._links[lane_id] = [(ln[0], ln[4]) for ln in self.sumo.lane.getLinks(lane_id)]
        return self._links[lane_id]

    def pieces(
        self, lane_id: str, lane_pos: float, route_index: int, distance: float
    ) -> list[tuple[str, float, bool]]:
        """(lane, start position on it, reached by a lane change) along the route ahead."""
        pieces = [(lane_id, lane_pos, False)]
        covered = self.lane(lane_id)[1] - lane_pos
        index = route_index  # the route edge being driven (or last left, inside a junction)
        current = lane_id
        nxt: str | None
        while covered < distance and len(pieces) < 64:
            if current.startswith(":"):
                links = self.links(current)
                if not links:
                    break
                target, via = links[0]
                nxt = via or target
                changed = False
            else:
                if index + 1 >= len(self.edges):
                    break  # the route ends on this edge
                goal = self.edges[index + 1]
                nxt, changed = self._towards(current, goal)
                if nxt is None:
                    break
                if changed:  # continue on the sibling lane from where we are on this one
                    pieces[-1] = (nxt, pieces[-1][1], True)
                    current = nxt
                    continue
            if not nxt.startswith(":"):
                index += 1
            pieces.append((nxt, 0.0, changed))
            covered += self.lane(nxt)[1]
            current = nxt
        return pieces

    def _towards(self, lane_id: str, goal_edge: str) -> tuple[str | None, bool]:
        """The next lane from ``lane_id`` towards ``goal_edge``; if this lane does not lead
        there, the nearest sibling lane that does (SUMO will change lanes)."""
        for target, via in self.links(lane_id):
            if self.lane(target)[3] == goal_edge:
                return via or target, False
        edge = self.lane(lane_id)[3]
        own = int(lane_id.rsplit("_", 1)[1])
        siblings = sorted(range(self.sumo.edge.getLaneNumber(edge)), key=lambda k: abs(k - own))
        for k in siblings:
            sibling = f"{edge}_{k}"
            if sibling != lane_id and any(self.lane(t)[3] == goal_edge for t, _ in
                                          self.links(sibling)):  # fmt: skip
                return sibling, True
        return None, False

    def path(
        self,
        fronts: list[tuple[float, float]],
        angle_deg: float,
        lane_id: str,
        lane_pos: float,
        route_index: int,
    ) -> RoutePath:
        """The front's path: the driven part (``fronts``, ending at the front now), then the
        lanes ahead; arc 0 at the front now. Speed limits piece by piece."""
        history = np.asarray(fronts, np.float64)
        if len(history) < 2:  # just inserted: the driven path is straight behind
            yaw = math.radians(90.0 - angle_deg)
            back = history[-1] - (EGO_LENGTH + 2.0) * np.array([math.cos(yaw), math.sin(yaw)])
            history = np.stack([back, history[-1]])
        points = [*history]
        starts, limits = [0.0], []
        arc = 0.0
        last = history[-1]
        for k, (lane, pos, changed) in enumerate(self.pieces(lane_id, lane_pos, route_index,
                                                             PATH_AHEAD_M)):  # fmt: skip
            shape, length, limit, _ = self.lane(lane)
            start = pos / length * shape.end if length > 0 else 0.0
            if changed:
                start += LANE_CHANGE_RAMP_M
            # The front may sit off the centreline (mid lane change): the path joins the lane
            # a little ahead rather than stepping sideways, which would add arc length.
            inner = shape.points[shape.arc > start + (2.0 if k == 0 else 0.0)]
            if k > 0:
                starts.append(arc)
            limits.append(min(limit, MAX_SPEED))
            for p in inner:
                if np.linalg.norm(p - last) > 1e-6:
                    arc += float(np.linalg.norm(p - last))
                    points.append(p)
                    last = p
        front = Polyline.from_points(np.asarray(points), origin_index=len(history) - 1)
        return RoutePath(front, np.asarray(starts), np.asarray(limits))
