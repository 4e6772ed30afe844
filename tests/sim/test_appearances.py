"""Issue 30's closed loop: the sensed lead-in, drivers who do not yield, and the staged
appearances (pop/sim/staging.py). Real SUMO and the real sensor, short episodes."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

from pop.sim.episode import SPEED_MODE_IGNORES_PRIORITY, ignores_priority, run_episode
from pop.sim.families import FAMILIES, STAGED_FAMILIES
from pop.sim.geometry import Polyline
from pop.sim.planner import PREDICTIONS_ONLY
from pop.sim.scenario import ScenarioError, libsumo, make_scenario
from pop.sim.sensing import Body, sensed
from pop.sim.staging import EGO_HALF_PATH_M, MIN_SEEN_S, STAGES, plan_staging
from tests.sim.test_closed_loop import RecordingPredictor
from tests.sim.test_families import BlindPredictor

STEP_S = 0.1


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("appearance-data")


def test_the_lead_in_is_sensed_and_streamed_the_same_for_every_model_and_never_scored(
    data_dir: Path,
) -> None:
    # a blind ego collides in this merge scenario (tests/sim/test_families.py); the lead-in
    # before it is SUMO's driving, whatever the predictor says
    scenario = make_scenario(2, 0, duration_s=8.0, family_name="merge")
    lead = scenario.lead_in_steps
    assert lead == 50  # 5 s: the teacher's full history

    class BlindRecorder(BlindPredictor, RecordingPredictor):
        pass

    seeing, blind = RecordingPredictor(), BlindRecorder()
    results = [run_episode(scenario, p, 1, data_dir, planner=PREDICTIONS_ONLY)
               for p in (seeing, blind)]  # fmt: skip
    # the lead-in's frames are the same whatever the model answered: SUMO drove
    for (t_a, a), (t_b, b) in zip(seeing.frames[:lead], blind.frames[:lead], strict=True):
        assert t_a == t_b and [(x.id, x.x, x.y) for x in a] == [(x.id, x.x, x.y) for x in b]
    blind_result = results[1]
    assert blind_result.ct > 0 and blind_result.lead_in_steps == lead
    assert blind_result.steps <= scenario.steps  # only the scored part counts as steps
    for event in blind_result.collisions + blind_result.near_misses:
        assert event["step"] >= lead  # nothing in the lead-in is scored
    # a road user present from the start has been streamed in every frame of the lead-in:
    # its full 5 s history when the scored part begins
    ids = [{a.id for a in frame} for _, frame in seeing.frames]
    stayed = set.intersection(*ids[: lead + 1]) - {"ego"}
    assert stayed
    for event in results[0].collisions + results[0].near_misses:
        if event["other"] in stayed:
            assert event["seen_for_s"] >= 5.0 and not event["appeared"]


def test_a_foe_that_ignores_priority_enters_a_junction_the_ego_holds(tmp_path: Path) -> None:
    """A plain crossroads: the ego on the major road, a foe on the minor one timed to meet
    it. SUMO's foe waits for the ego; one in the speed mode the episode gives the drivers who
    do not yield drives onto the junction while the ego is on it."""
    sumo = libsumo()
    from pop.data.sumo.networks import sumo_binary

    net = tmp_path / "cross.net.xml"
    made = os.system(f"{sumo_binary('netgenerate')} --grid --grid.number 3 --grid.length 100 "
                     f"--default-junction-type priority -o {net} > /dev/null 2>&1")  # fmt: skip
    assert made == 0

    def together(ignoring: bool) -> int:
        sumo.start([sumo_binary("sumo"), "-n", str(net), "--step-length", "0.1",
                    "--no-step-log", "--no-warnings"])  # fmt: skip
        try:
            # B0B1 has priority at B1 over A1B1 (SUMO's link states M and m)
            assert sumo.lane.getLinks("B0B1_0")[1][5] == "M"
            assert sumo.lane.getLinks("A1B1_0")[1][5] == "m"
            sumo.route.add("major", ["B0B1", "B1B2"])
            sumo.route.add("minor", ["A1B1", "B1C1"])
            sumo.vehicle.add("ego", "major", departSpeed="10", departPos="40")
            sumo.vehicle.add("foe", "minor", departSpeed="10", departPos="40")
            if ignoring:
                sumo.vehicle.setSpeedMode("foe", SPEED_MODE_IGNORES_PRIORITY)
            steps = 0
            for _ in range(80):
                sumo.simulationStep()
                roads = [sumo.vehicle.getRoadID(v) for v in ("ego", "foe")]
                steps += all(r.startswith(":B1") for r in roads)  # both on the junction
            return steps
        finally:
            sumo.close()

    # SUMO's foe enters only as the ego leaves (at most a step on it together); the one that
    # does not yield drives onto it while the ego is crossing (half a second or more)
    assert together(ignoring=False) <= 1
    assert together(ignoring=True) >= 5


def test_the_drivers_who_ignore_priority_are_a_seeded_share() -> None:
    scenario = make_scenario(0, 0, family_name="crossing")
    share = FAMILIES["crossing"].ignore_priority_share
    drawn = [ignores_priority(scenario, str(v), share) for v in range(4000)]
    assert drawn == [ignores_priority(scenario, str(v), share) for v in range(4000)]
    assert abs(np.mean(drawn) - share) < 0.03
    other = make_scenario(1, 0, family_name="crossing")
    assert drawn != [ignores_priority(other, str(v), share) for v in range(4000)]


def _straight_path() -> Polyline:
    return Polyline.from_points(np.array([[-10.0, 0.0], [200.0, 0.0]]), origin_index=0)


@pytest.mark.parametrize("stage", sorted(STAGES))
def test_a_staged_crosser_is_hidden_until_just_before_it_enters_the_path(stage: str) -> None:
    """An ego driving at a constant speed along a straight road: the crosser stays hidden
    behind its occluder (out of sight until it starts) and is first seen 0.5-2 s before its
    box enters the ego's path; it crosses the road where there is no crossing, right to
    left."""
    for draw in range(5):
        staging = plan_staging(stage, _straight_path(), 1.6, np.random.default_rng([draw]))
        assert staging is not None
        assert staging.seen_before_path_s() >= MIN_SEEN_S
        speed, first_seen, entered, lateral = 9.0, None, None, []
        for step in range(120):
            x = speed * step * STEP_S  # the ego's front; the sensor at its centre
            staging.trigger(step, x, speed)
            staged = staging.bodies(step)
            if len(staged) == 1:  # the crosser is out of sight until it starts
                assert staging.started_step is None
                continue
            occluder, crosser = staged
            lateral.append(-crosser.y)  # to the ego's right
            bodies = [Body("ego", x - 2.3, 0.0, 0.0, 4.6, 1.8),
                      *(Body(b.id, b.x, b.y, b.heading, b.length, b.width)
                        for b in (occluder, crosser))]  # fmt: skip
            if first_seen is None and crosser.id in sensed((x - 2.3, 0.0), bodies):
                first_seen = step
            # its box (its length lies across the road) reaches the ego's path
            if entered is None and lateral[-1] - crosser.length / 2 < EGO_HALF_PATH_M:
                entered = step
        assert staging.started_step is not None and first_seen is not None and entered is not None
        # seen 0.5-2 s before it enters the path, then (up to the sensor's sampling)
        window = (entered - first_seen) * STEP_S
        assert MIN_SEEN_S - 0.15 <= window <= staging.start_to_path_s() + STEP_S <= 2.0
        assert lateral[0] > 0 > lateral[-1]  # across the ego's path, right to left


def test_a_staged_family_scores_its_appearance(data_dir: Path) -> None:
    """A jaywalker scenario run with constant velocity: the walker is staged ahead, starts,
    is first seen after it started, and every event with it says it appeared."""
    for index in range(4):
        try:
            scenario = make_scenario(index, 0, duration_s=8.0, family_name="jaywalker")
            result = run_episode(scenario, RecordingPredictor(), 1, data_dir,
                                 planner=PREDICTIONS_ONLY)  # fmt: skip
        except ScenarioError:
            continue
        record = result.staging
        assert record["stage"] == "walker" and record["seen_before_path_s"] >= MIN_SEEN_S
        if record["started_step"] is None:
            continue  # the ego never got near
        for event in result.collisions + result.near_misses:
            if event["other"] == record["crosser"]:
                assert event["other_type"] == "pedestrian" and event["appeared"]
                assert event["seen_for_s"] is None or event["seen_for_s"] < 3.0
        return
    pytest.fail("no jaywalker scenario of the first four got the ego to its walker")


def test_the_staged_families_are_reported_and_stage_what_they_say() -> None:
    for name in STAGED_FAMILIES:
        assert FAMILIES[name].stage in STAGES and FAMILIES[name].min_conflicts == 0
    assert math.isclose(STAGES["walker"].crosser_length, 0.5)
