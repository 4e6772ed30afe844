"""Scenario families (pop/sim/families.py) and the tracker on the sensor: seeded,
deterministic generators whose routes really cross the family's conflict, walkers in the
loop, and issue 10's tracker noise and velocity online. Real SUMO, no mocks."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from pop.data.perception.noise import DEFAULT_NOISE
from pop.data.sumo.networks import Buildings
from pop.sim.families import (
    DEMANDS_PER_NETWORK,
    FAMILIES,
    REPORTED_FAMILIES,
    TEST_NETWORKS,
    LinkTable,
)
from pop.sim.scenario import (
    insert_ego,
    make_scenario,
    prepare_files,
    start_sumo,
)
from pop.sim.sensing import Body, Tracker, sensed
from tests.sim.test_closed_loop import RecordingPredictor


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("family-data")


def test_a_family_draws_the_same_scenarios_from_the_same_seed_and_its_own_stream() -> None:
    for name in REPORTED_FAMILIES:
        first = [make_scenario(i, 3, family_name=name) for i in range(6)]
        assert first == [make_scenario(i, 3, family_name=name) for i in range(6)]
        assert first != [make_scenario(i, 4, family_name=name) for i in range(6)]
        assert {s.network for s in first} == set(TEST_NETWORKS)  # the test cities in turn
        assert all(s.family == name and s.id.startswith(f"{name}-") for s in first)
    # the families differ from each other (their own streams), and every scenario has its
    # own SUMO seed while the demand comes from a pool per network
    a, b = make_scenario(0, 0, family_name="crossing"), make_scenario(0, 0, family_name="turn")
    assert (a.demand_seed, a.sumo_seed) != (b.demand_seed, b.sumo_seed)
    pool = len(TEST_NETWORKS) * DEMANDS_PER_NETWORK
    same = [make_scenario(i, 0, family_name="merge") for i in (0, pool)]
    assert same[0].demand_seed == same[1].demand_seed
    assert same[0].sumo_seed != same[1].sumo_seed
    with pytest.raises(ValueError, match="unknown family"):
        make_scenario(0, 0, family_name="motorway")


@pytest.mark.parametrize("name", ["turn", "pedestrian"])
def test_the_ego_route_is_deterministic_and_meets_the_family_conflict_early(
    name: str, data_dir: Path
) -> None:
    scenario = make_scenario(0, 0, duration_s=2.0, family_name=name)
    routes = []
    for _ in range(2):
        net, types, files = prepare_files(scenario, data_dir)
        sumo = start_sumo(scenario, net, types, files)
        try:
            route = insert_ego(sumo, scenario)
            links = LinkTable(sumo)
            kinds = [
                links.conflicts_of(a, b)
                for a, b in zip(route.edges[:-1], route.edges[1:], strict=True)
                if sumo.edge.getToJunction(a) in route.junctions
            ]
            if name == "pedestrian":  # its walkers are in the simulation
                assert len(sumo.person.getIDList()) > 0
        finally:
            sumo.close()
        routes.append(route)
        assert route.junctions and all(FAMILIES[name].conflict in k for k in kinds)
    assert routes[0] == routes[1]


def test_walkers_are_sensed_and_sent_as_pedestrians(data_dir: Path) -> None:
    from pop.sim.episode import run_episode

    predictor = RecordingPredictor()
    scenario = make_scenario(1, 0, duration_s=6.0, family_name="pedestrian")
    result = run_episode(scenario, predictor, 1, data_dir)
    sent = {a.type for _, frame in predictor.frames for a in frame[1:]}
    assert "pedestrian" in sent and "vehicle" in sent
    assert result.mean_agents > 0
    for event in result.collisions + result.near_misses:  # each says who and how long seen
        assert event["other_type"] in {"vehicle", "bus", "cyclist", "pedestrian", "motorcyclist"}


def test_a_building_hides_the_car_behind_the_corner() -> None:
    ego = Body("ego", 0.0, 0.0, 0.0, 4.6, 1.8)
    around = Body("around", 22.0, 15.0, -math.pi / 2, 4.5, 1.8)  # coming down the side road
    block = Buildings(np.array([[14.0, 10.0]]), np.array([0.0]), np.array([6.0]),
                      np.array([3.0]))  # fmt: skip
    assert sensed((0.0, 0.0), [ego, around]) == {"around"}
    assert sensed((0.0, 0.0), [ego, around], buildings=block) == set()
    # a building never is a road user, and by range alone nothing is hidden
    assert sensed((0.0, 0.0), [ego, around], occlusion=False, buildings=block) == {"ego", "around"}


def test_the_tracker_reports_no_speed_on_a_first_sight_then_the_slope() -> None:
    tracker = Tracker(np.random.default_rng(0))
    reports = [tracker.report("car", "vehicle", step, 2.0 * 0.1 * step, 5.0, 0.0)
               for step in range(8)]  # fmt: skip
    assert reports[0][3:] == (0.0, 0.0)  # one detection: no velocity yet
    for _, _, _, vx, vy in reports[1:]:  # 2 m/s along x, the noise well under a mm
        assert vx == pytest.approx(2.0, abs=0.05) and vy == pytest.approx(0.0, abs=0.05)
    # a frame unseen ends the track: the next sight starts a new one, with no speed
    assert tracker.report("car", "vehicle", 10, 2.0, 5.0, 0.0)[3:] == (0.0, 0.0)


def test_the_tracker_noise_has_the_measured_deviation_per_type() -> None:
    tracker = Tracker(np.random.default_rng(1))
    for kind, group in (("pedestrian", "pedestrian"), ("bus", "vehicle")):
        xs = np.array([tracker.report(f"{kind}{i}", kind, 0, 1.0, 2.0, 0.3)[:3]
                       for i in range(4000)])  # fmt: skip
        sigma = DEFAULT_NOISE[group]
        assert np.std(xs[:, 0]) == pytest.approx(sigma.position_m, rel=0.1)
        assert np.std(xs[:, 2]) == pytest.approx(sigma.heading_rad, rel=0.1)


class BlindPredictor(RecordingPredictor):
    """Every prediction far away: the ego drives as if the road were empty."""

    def predict(self, t, agents):  # type: ignore[no-untyped-def]
        answer = super().predict(t, agents)
        return {
            aid: [type(m)(m.probability, m.trajectory + 5000.0) for m in modes]
            for aid, modes in answer.items()
        }


def test_a_blind_ego_has_near_misses_and_collisions_that_say_who_and_how_long_seen(
    data_dir: Path,
) -> None:
    from pop.sim.episode import run_episode
    from pop.sim.planner import PREDICTIONS_ONLY

    # an ego that ignores everyone (and has no help from SUMO) runs into traffic in 8 s: with
    # the drivers fitted to NGSIM (gentler braking) it collides before it nearly misses, so
    # a merge scenario gives the collision and a jaywalker one (near its walker) the near miss
    results = [
        run_episode(
            make_scenario(index, 0, duration_s=8.0, family_name=name), BlindPredictor(), 1,
            data_dir, planner=PREDICTIONS_ONLY,
        )
        for name, index in (("merge", 2), ("jaywalker", 2))
    ]  # fmt: skip
    assert results[0].ct > 0 and results[1].near_misses
    for result in results:
        events = result.collisions + result.near_misses
        collided = {c["other"] for c in result.collisions}
        assert not collided & {n["other"] for n in result.near_misses}
        for n in result.near_misses:
            assert n["kind"] == "near_miss" and n["ego_speed"] >= 1.0
        for e in events:  # the sensor saw them, or says it never did
            assert e["seen_for_s"] is None or 0.0 <= e["seen_for_s"] <= 8.0
            assert e["appeared"] in (True, False)
