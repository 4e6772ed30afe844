"""The SUMO closed-loop client (pop/sim): a real closed loop with the constant-velocity
predictor, the planner on synthetic roads, the SUMO pose conversion, top-K selection,
collision classification, and scenario determinism. Real SUMO throughout, no mocks."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from pop.data.scene import NUM_FUTURE, ObjectType
from pop.data.sumo.networks import load_lane_graph
from pop.sim.cli import main
from pop.sim.episode import EGO_ID, ego_collisions
from pop.sim.geometry import BodyTracker, Polyline, front_to_centre, sumo_yaw
from pop.sim.lanes import MAX_LANE_ID_CHARS, lanes_to_public, public_lane_id
from pop.sim.metrics import (
    Collision,
    CollisionCounter,
    classify_collision,
    mean_abs_jerk,
    reaction_samples,
)
from pop.sim.planner import EgoState, Leader, Obstacle, RoutePath, plan_speed
from pop.sim.protocol import (
    ConstantVelocityPredictor,
    PredictedMode,
    SeenAgent,
    select_top_k,
)
from pop.sim.scenario import insert_ego, make_scenario, prepare_files, start_sumo

SERVICE_TYPES = {t.name.lower() for t in ObjectType}
# scenario 0 is on Braunschweig, 1 on Ingolstadt: the two small cities, quick to set up
QUICK = (0, 1)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("sim-data")


# ---------------------------------------------------------------------------------------
# The closed loop


class RecordingPredictor(ConstantVelocityPredictor):
    """The cv predictor, remembering what the sim handed it."""

    def __init__(self) -> None:
        super().__init__()
        self.opened: list[tuple[str, int]] = []
        self.closed = 0
        self.frames: list[tuple[float, list[SeenAgent]]] = []
        self.answers: list[dict[str, list[PredictedMode]]] = []

    def open(self, scenario_id: str, lanes: list[dict]) -> None:
        self.opened.append((scenario_id, len(lanes)))

    def predict(self, t: float, agents: Sequence[SeenAgent]) -> dict[str, list[PredictedMode]]:
        self.frames.append((t, list(agents)))
        self.answers.append(super().predict(t, agents))
        return self.answers[-1]

    def close(self) -> None:
        self.closed += 1


def test_closed_loop_with_cv_reports_all_metrics(data_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    argv = ["--model", "cv", "--scenarios", "2", "--seed", "0", "--top-k", "1", "--out",
            str(out), "--data-dir", str(data_dir), "--no-progress", "--trace"]  # fmt: skip
    assert main(argv) == 0

    summary = json.loads((out / "cv_k1" / "summary.json").read_text())
    assert summary["episodes"] == 2 and summary["skipped"] == 0
    episodes = [json.loads(line) for line in (out / "cv_k1" / "episodes.jsonl").open()]
    for e in episodes:
        assert e["steps"] == 200 or e["arrived"]  # 20 s at 0.1 s
        assert 0.0 < e["dist_m"] < 20.0 * 30.0
        assert 0.0 <= e["jerk"] < 30.0
        assert 0.0 <= e["rc"] <= 10.0
        assert e["ct"] >= 0 and e["rct"] >= 0
        assert 0.0 <= e["planner_failure_rate"] <= 1.0
        assert e["mean_agents"] > 0 and e["missing_predictions"] == 0
        assert e["route"]["length_m"] >= 250.0 and len(e["route"]["junctions"]) >= 2
        # the ego's odometer agrees with its speeds integrated over the steps
        trace = e["extra"]["trace"]
        integrated = sum(s["speed"] for s in trace) * 0.1
        assert abs(integrated - e["dist_m"]) < 0.1 * e["dist_m"] + 3.0
    table = (out / "table.md").read_text()
    assert "| cv | 1 |" in table and "DIST" in table and "RCT" in table
    # the appearances, summed over the episodes, in the third table
    appeared = sum(e["appearances"] for e in episodes)
    assert summary["appearances"] == appeared
    assert summary["near_appearances"] == sum(e["near_appearances"] for e in episodes)
    assert f"| cv | 1 | {appeared} |" in table


def test_sensor_sees_only_the_vehicles_within_50_m_and_the_ego_is_context(
    data_dir: Path,
) -> None:
    from pop.sim.episode import run_episode
    from pop.sim.scenario import EGO_ID

    predictor = RecordingPredictor()
    scenario = make_scenario(QUICK[1], 0, duration_s=12.0)  # long enough for agents to appear
    result = run_episode(scenario, predictor, 1, data_dir, trace=True)
    assert predictor.opened == [(scenario.id, predictor.opened[0][1])]
    assert predictor.opened[0][1] > 100 and predictor.closed == 1
    # one frame per step (frames without any vehicle in range are not sent), the lead-in's
    # too (sensed and streamed, not scored, not traced)
    ego_at = {round(step["t"], 1): step for step in result.extra["trace"]}
    start = result.extra["trace"][0]["t"]
    scored = [t for t, _ in predictor.frames if t >= start - 1e-6]
    assert len(ego_at) == result.steps >= len(scored) > 0.9 * result.steps
    assert 0.9 * scenario.lead_in_steps < len(predictor.frames) - len(scored)
    assert len(predictor.frames) - len(scored) <= scenario.lead_in_steps
    first_seen: dict[str, int] = {}
    for k, (t, frame) in enumerate(predictor.frames):
        if t < start - 1e-6:
            continue
        step = ego_at[round(t, 1)]
        # the ego goes first in every frame, as context at its own pose, and is never predicted
        ego, agents = frame[0], frame[1:]
        assert ego.id == EGO_ID and not ego.predict and all(a.predict for a in agents)
        assert math.dist((ego.x, ego.y), (step["x"], step["y"])) < 1e-2  # the trace rounds
        assert EGO_ID not in predictor.answers[k]
        assert set(predictor.answers[k]) == {a.id for a in agents}
        assert len(agents) == step["agents"]
        for a in agents:
            assert a.type in SERVICE_TYPES
            assert math.hypot(a.x - step["x"], a.y - step["y"]) <= 50.0 + 1e-6
            assert math.hypot(a.vx, a.vy) < 40.0
            first_seen.setdefault(a.id, k)
        assert len({a.id for a in agents}) == len(agents)
    # traffic flows through the sensor range: some vehicles appear after the first frame,
    # and the episode counts them (those first seen at a later step than the first)
    assert any(k > 0 for k in first_seen.values())
    later = {a.id for t, frame in predictor.frames if t > start + 1e-6 for a in frame[1:]}
    early = {a.id for t, frame in predictor.frames if t <= start + 1e-6 for a in frame[1:]}
    assert result.appearances == len(later - early) > 0
    assert 0 <= result.near_appearances <= result.appearances
    # cv predicted every appeared agent: each that stayed tracked has its first-second error,
    # small for constant velocity over 1 s in city traffic
    assert 0 < len(result.appearance_ade_1s) <= result.appearances
    assert all(0.0 <= e < 10.0 for e in result.appearance_ade_1s)


# ---------------------------------------------------------------------------------------
# Scenarios


def test_same_seed_same_scenario(data_dir: Path) -> None:
    assert make_scenario(4, 7) == make_scenario(4, 7)
    assert make_scenario(4, 7) != make_scenario(4, 8)
    assert make_scenario(0, 0).network != make_scenario(1, 0).network

    def first_frame(index: int, seed: int):
        scenario = make_scenario(index, seed)
        sumo = start_sumo(scenario, *prepare_files(scenario, data_dir))
        try:
            route = insert_ego(sumo, scenario)
            positions = {v: sumo.vehicle.getPosition(v) for v in sumo.vehicle.getIDList()}
            return route, positions
        finally:
            sumo.close()

    route_a, frame_a = first_frame(QUICK[0], 0)
    route_b, frame_b = first_frame(QUICK[0], 0)
    assert route_a == route_b and frame_a == frame_b
    route_c, _ = first_frame(QUICK[0], 1)
    assert route_c != route_a


def test_network_lanes_fit_the_public_map_format(data_dir: Path) -> None:
    net, _, _ = prepare_files(make_scenario(QUICK[1], 0), data_dir)
    lanes = lanes_to_public(load_lane_graph(net))
    ids = [lane["id"] for lane in lanes]
    assert len(ids) == len(set(ids)) and all(len(i) <= MAX_LANE_ID_CHARS for i in ids)
    known = set(ids)
    for lane in lanes:
        assert 1 <= len(lane["centerline"]) <= 2000
        assert lane["type"] in ("vehicle", "bus") and isinstance(lane["is_intersection"], bool)
        assert set(lane["successors"]) <= known and set(lane["predecessors"]) <= known
    assert any(lane["is_intersection"] for lane in lanes)
    long_id = ":cluster_" + "_".join(str(n) for n in range(40))
    short = public_lane_id(long_id)
    assert len(short) == MAX_LANE_ID_CHARS and short == public_lane_id(long_id)
    assert short != public_lane_id(long_id + "0")


# ---------------------------------------------------------------------------------------
# SUMO pose to centre and heading


def test_front_bumper_pose_to_centre_and_math_heading() -> None:
    # SUMO: 0 deg = north, clockwise; the position is the middle of the front bumper
    x, y, h = front_to_centre(10.0, 20.0, 0.0, 4.0)
    assert (x, y, h) == pytest.approx((10.0, 18.0, math.pi / 2))
    x, y, h = front_to_centre(10.0, 20.0, 90.0, 4.0)
    assert (x, y, h) == pytest.approx((8.0, 20.0, 0.0), abs=1e-12)
    assert sumo_yaw(180.0) == pytest.approx(-math.pi / 2)
    assert sumo_yaw(270.0) == pytest.approx(math.pi)


def test_body_tracker_puts_the_centre_on_the_driven_path() -> None:
    tracker = BodyTracker()
    # the front drives a quarter circle of radius 20 m, starting eastwards
    radius, length = 20.0, 5.0
    for step, phi in enumerate(np.linspace(-math.pi / 2, 0.0, 60)):
        fx, fy = radius * math.cos(phi), radius * math.sin(phi) + radius
        angle = 90.0 - math.degrees(phi + math.pi / 2)  # SUMO angle of the tangent
        cx, cy, h = tracker.update("a", step, fx, fy, angle, length)
        if step == 0:  # first sight: straight back along SUMO's angle
            assert (cx, cy) == pytest.approx((fx - length / 2, fy))
    # on the circle, half a length back along the arc; heading is the chord to the front
    assert math.hypot(cx, cy - radius) == pytest.approx(radius, abs=0.05)
    assert math.hypot(fx - cx, fy - cy) == pytest.approx(length / 2, abs=0.05)
    assert h == pytest.approx(math.atan2(fy - cy, fx - cx))


def test_centres_match_sumo_lanes(data_dir: Path) -> None:
    """Moving vehicles well inside a lane: the centre is half a length back along the lane.
    (A car seen only standing has no driven path; its centre is straight back along its
    SUMO angle, as in the training data.)"""
    scenario = make_scenario(QUICK[0], 0)
    sumo = start_sumo(scenario, *prepare_files(scenario, data_dir))
    try:
        tracker = BodyTracker()
        first: dict[str, tuple[float, float]] = {}
        for step in range(30):
            sumo.simulationStep()
            for v in sumo.vehicle.getIDList():
                x, y = sumo.vehicle.getPosition(v)
                first.setdefault(v, (x, y))
                tracker.update(v, step, x, y, sumo.vehicle.getAngle(v), sumo.vehicle.getLength(v))
        checked = 0
        for v in sumo.vehicle.getIDList():
            lane, pos, length = (sumo.vehicle.getLaneID(v), sumo.vehicle.getLanePosition(v),
                                 sumo.vehicle.getLength(v))  # fmt: skip
            if lane.startswith(":") or pos < length + 5.0:
                continue
            if math.dist(first[v], sumo.vehicle.getPosition(v)) < length:  # seen standing
                continue
            if abs(sumo.vehicle.getLateralLanePosition(v)) > 0.01:  # changing lanes
                continue
            shape = Polyline.from_points(np.asarray(sumo.lane.getShape(lane)))
            scale = shape.end / sumo.lane.getLength(lane)
            expected = shape.at(np.array((pos - length / 2) * scale))
            x, y = sumo.vehicle.getPosition(v)
            centre = tracker.update(v, 30, x, y, sumo.vehicle.getAngle(v), length)
            assert np.linalg.norm(np.array(centre[:2]) - expected) < 0.3
            checked += 1
        assert checked >= 5
    finally:
        sumo.close()


# ---------------------------------------------------------------------------------------
# The planner, on a straight road along +x with a 13.9 m/s limit


def straight_road(limit: float = 13.9) -> RoutePath:
    front = Polyline.from_points(np.array([[-20.0, 0.0], [0.0, 0.0], [300.0, 0.0]]), 1)
    return RoutePath(front, np.array([0.0]), np.array([limit]))


EGO = EgoState(speed=8.0, length=4.6, width=1.8)
T = 0.1 * np.arange(1, NUM_FUTURE + 1)


def car(vid: str, x0: float, y0: float, vx: float, vy: float) -> Obstacle:
    traj = np.stack([x0 + vx * T, y0 + vy * T], axis=1)[None]
    return Obstacle(vid, x0, y0, math.atan2(vy, vx) if vx or vy else 0.0, 4.5, 1.8, traj)


def test_planner_accelerates_on_an_empty_road() -> None:
    plan = plan_speed(EGO, straight_road(), [])
    assert not plan.failed and plan.acceleration == pytest.approx(2.0)
    at_limit = plan_speed(EgoState(13.9, 4.6, 1.8), straight_road(), [])
    assert at_limit.speed == pytest.approx(13.9)


def test_planner_brakes_for_a_predicted_crossing() -> None:
    # a slow car crossing the road 28 m ahead, on the ego's lane from 1.4 s to 4.6 s: at
    # 8 m/s or faster the ego would reach it then; braking at 1 m/s^2 lets it pass first
    crossing = car("x", 28.0, -6.0, 0.0, 2.0)
    plan = plan_speed(EGO, straight_road(), [crossing])
    assert plan.conflict == "x"
    assert plan.acceleration < 0.0
    # the same car in the adjacent lane, driving along: no conflict
    alongside = car("y", 10.0, 3.5, 8.0, 0.0)
    assert plan_speed(EGO, straight_road(), [alongside]).acceleration == pytest.approx(2.0)


def test_planner_falls_back_to_minus_4_when_nothing_is_clear() -> None:
    # a car predicted head-on in the ego's lane: even standing still the ego is hit
    through = car("z", 40.0, 0.0, -10.0, 0.0)
    plan = plan_speed(EGO, straight_road(), [through])
    assert plan.failed and plan.acceleration == pytest.approx(-4.0)


def test_planner_ignores_a_follower_and_respects_leader_and_red_light() -> None:
    follower = car("f", -12.0, 0.0, 12.0, 0.0)  # faster, behind in the same lane
    assert plan_speed(EGO, straight_road(), [follower]).acceleration == pytest.approx(2.0)
    stopped_leader = Leader(gap=6.0, speed=0.0)
    assert plan_speed(EGO, straight_road(), [], leader=stopped_leader).acceleration < -1.0
    red = plan_speed(EGO, straight_road(), [], stop_at=10.0)
    assert red.acceleration < -1.0 and not red.failed
    assert plan_speed(EGO, straight_road(limit=5.0), []).speed < EGO.speed  # over the limit


# ---------------------------------------------------------------------------------------
# Top-K selection


def modes(*probabilities: float) -> list[PredictedMode]:
    return [PredictedMode(p, np.full((NUM_FUTURE, 2), float(i))) for i, p in
            enumerate(probabilities)]  # fmt: skip


def test_top_k_selection_as_the_authors() -> None:
    kept = select_top_k(modes(0.15, 0.5, 0.05, 0.3), 3)  # unsorted in, by probability out
    assert [m.trajectory[0, 0] for m in kept] == [1.0, 3.0, 0.0]  # 0.5+0.3+0.15 = 0.95
    assert sum(m.probability for m in kept) == pytest.approx(1.0)
    assert len(select_top_k(modes(0.96, 0.02, 0.02), 3)) == 1  # the mass is reached
    assert len(select_top_k(modes(0.6, 0.38, 0.02), 3)) == 2  # 0.02 < 0.025 is skipped
    assert len(select_top_k(modes(0.4, 0.3, 0.2, 0.1), 1)) == 1
    assert select_top_k(modes(0.4, 0.3, 0.2, 0.1), 1)[0].probability == pytest.approx(1.0)
    with pytest.raises(ValueError):
        select_top_k(modes(1.0), 0)


# ---------------------------------------------------------------------------------------
# Metrics and collisions


def test_jerk_and_reaction_cost_formulas() -> None:
    assert mean_abs_jerk([5.0] * 10) == 0.0
    # speed rises by 0.1 m/s per step, then stays: a = 1 m/s^2 drops to 0, one |j| = 10
    assert mean_abs_jerk([0.0, 0.1, 0.2, 0.2]) == pytest.approx((0.0 + 10.0) / 2)
    ego = np.array([0.0, 0.0])
    others = np.array([[-10.0, 0.0], [-10.0, 0.0], [-50.0, 0.0], [10.0, 0.0], [-10.0, 0.0]])
    heading = np.array([0.0, 0.0, 0.0, 0.0, math.pi / 2])
    accel = np.array([-2.0, 1.0, -2.0, -2.0, -2.0])
    # braking behind the ego: counted; accelerating, too far, 10 m behind the ego (the ego
    # is at x=-10 in its frame), crossing: not counted
    assert reaction_samples(ego, 0.0, others, heading, accel).tolist() == [-2.0]


def test_collision_classification_and_repeats() -> None:
    ego = np.array([0.0, 0.0])
    assert classify_collision(ego, 0.0, 5.0, np.array([-4.0, 0.2]), 0.05) == "rear"
    assert classify_collision(ego, 0.0, 0.0, np.array([-4.0, 0.2]), 0.05) == "rear"
    assert classify_collision(ego, 0.0, 5.0, np.array([4.0, 0.0]), 0.0) == "front_side"
    assert classify_collision(ego, 0.0, 5.0, np.array([0.5, 3.0]), -math.pi / 2) == "front_side"
    assert classify_collision(ego, 0.0, 0.0, np.array([0.5, 3.0]), -math.pi / 2) == "stopped"
    counter = CollisionCounter()

    def event(step: int, other: str = "a") -> Collision:
        return Collision(step, step / 10, other, "rear", "collision", 1.0, 2.0)

    assert [counter.report(event(s)) for s in (5, 6, 14, 24)] == [True, False, False, True]
    assert counter.report(event(25, "b")) and counter.count("rear") == 3


def test_sumo_collisions_are_detected_and_classified(data_dir: Path) -> None:
    """An ego forced (no SUMO safety) into the traffic ahead: a front collision, counted once
    while the cars drive through each other."""
    scenario = make_scenario(QUICK[1], 0)
    sumo = start_sumo(scenario, *prepare_files(scenario, data_dir))
    try:
        insert_ego(sumo, scenario)
        sumo.vehicle.setSpeedMode(EGO_ID, 0)
        counter = CollisionCounter()
        reported = 0
        for step in range(150):
            sumo.vehicle.setSpeed(EGO_ID, 15.0)
            sumo.simulationStep()
            for e in ego_collisions(sumo, step):
                reported += 1
                counter.report(e)
        assert reported > len(counter.events) >= 1
        assert counter.events[0].kind == "front_side" and counter.events[0].ego_speed > 10.0
    finally:
        sumo.close()
