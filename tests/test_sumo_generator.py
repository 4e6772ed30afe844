"""A one-minute SUMO run on the real Berlin streets yields windows that make physical sense."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from model.data.sumo.networks import load_lane_graph, network_file
from model.data.sumo.simulate import SimulationRun, Tracks, _taint_collisions, simulate
from model.data.sumo.windows import Window, WindowConfig, cut_windows
from model.scene import (
    CURRENT_STEP,
    NUM_STEPS,
    LaneGraph,
    TrackCategory,
    point_segment_distance,
)

RUN = SimulationRun("berlin", density=60.0, seed=11, duration_s=60.0)
CONFIG = WindowConfig(warmup_s=20.0, stride_frames=10, max_windows=60)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Tracks, LaneGraph, list[Window]]:
    root = tmp_path_factory.mktemp("sumo")
    tracks = simulate(RUN, root / "work", root / "networks")
    lanes = load_lane_graph(network_file(RUN.network, root / "networks"))
    windows = cut_windows(tracks, lanes, RUN.name, "berlin", CONFIG, np.random.default_rng(0))
    return tracks, lanes, windows


def _samples(windows: list[Window]):
    """Every agent's consecutive valid step pairs, pooled over all windows."""
    for w in windows:
        a = w.scene.agents
        both = a.valid[:, 1:] & a.valid[:, :-1]
        yield a, both


def test_run_yields_windows_around_a_present_moving_focal(run) -> None:
    _, _, windows = run
    assert len(windows) == CONFIG.max_windows  # a busy minute has more candidates than that
    for w in windows:
        s = w.scene
        assert s.source == "sumo" and s.focal_index == 0
        assert s.agents.category[0] == TrackCategory.FOCAL
        assert s.agents.valid[0].all(), "the focal is present for all 110 steps"
        path = np.linalg.norm(np.diff(s.agents.position[0], axis=0), axis=1).sum()
        assert path >= CONFIG.min_focal_path_m
        assert s.agents.valid.shape == (len(s.agents), NUM_STEPS)
        assert len(s.lanes) > 0


def test_other_vehicles_keep_exactly_their_existing_steps(run) -> None:
    tracks, _, windows = run
    index = {v: i for i, v in enumerate(tracks.vehicle_ids)}
    partial = 0
    for w in windows:
        first = int(w.scene.scene_id.rsplit("_f", 1)[1])
        for row, vid in enumerate(w.scene.agents.ids):
            existed = tracks.valid[index[vid], first : first + NUM_STEPS]
            np.testing.assert_array_equal(w.scene.agents.valid[row], existed)
            partial += not existed.all()
    assert partial > 0, "a busy minute has vehicles that appear or leave inside a window"


def test_vehicle_centres_lie_on_drivable_lanes(run) -> None:
    _, lanes, windows = run
    starts, ends, lane_of_segment = lanes.segment_arrays()
    half_width = np.array(
        [np.linalg.norm(lanes.left_boundary(i)[0] - lanes.right_boundary(i)[0]) / 2
         for i in range(len(lanes))]
    )  # fmt: skip
    on_lane = []
    for a, _ in _samples(windows):
        for p in a.position[a.valid][::3]:
            d = point_segment_distance(p, starts, ends)
            nearest = int(np.argmin(d))
            on_lane.append(d[nearest] < half_width[lane_of_segment[nearest]])
    assert len(on_lane) > 1000
    assert np.mean(on_lane) >= 0.99


def test_heading_follows_the_direction_of_motion(run) -> None:
    _, _, windows = run
    errors = []
    for a, both in _samples(windows):
        step = np.diff(a.position, axis=1)
        speed = np.linalg.norm(step, axis=-1) / 0.1
        moving = both & (speed > 2.0)
        direction = np.arctan2(step[..., 1], step[..., 0])
        diff = np.abs(np.angle(np.exp(1j * (direction - a.heading[:, 1:]))))
        errors.append(diff[moving])
    errors = np.degrees(np.concatenate(errors))
    assert len(errors) > 1000
    assert np.median(errors) < 1.0
    # long vehicles in tight junction turns point off their centre's path by design
    assert np.percentile(errors, 95) < 10.0


def test_speed_agrees_with_finite_differences(run) -> None:
    _, _, windows = run
    errors = []
    for a, both in _samples(windows):
        fd = np.linalg.norm(np.diff(a.position, axis=1), axis=-1) / 0.1
        # SUMO moves a car by its new speed in each step (Euler), so compare with step t+1
        reported = np.linalg.norm(a.velocity[:, 1:], axis=-1)
        errors.append(np.abs(fd - reported)[both])
    errors = np.concatenate(errors)
    assert np.median(errors) < 0.1
    # junction lanes whose SUMO length differs from their drawn shape skew a few steps
    assert np.percentile(errors, 95) < 0.5


def test_no_jumps(run) -> None:
    _, _, windows = run
    for a, both in _samples(windows):
        step = np.linalg.norm(np.diff(a.position, axis=1), axis=-1)
        assert (step[both] <= 3.0).all()


def test_collided_and_teleported_vehicles_are_dropped(run) -> None:
    tracks, _, windows = run
    index = {v: i for i, v in enumerate(tracks.vehicle_ids)}
    for w in windows:
        first = int(w.scene.scene_id.rsplit("_f", 1)[1])
        for vid in w.scene.agents.ids:
            v = index[vid]
            span = slice(first, first + NUM_STEPS)
            assert not (tracks.tainted[v, span] & tracks.valid[v, span]).any()


def test_a_collision_taints_both_vehicles_for_five_seconds(run, tmp_path: Path) -> None:
    tracks, _, _ = run
    collider, victim = tracks.vehicle_ids[3], tracks.vehicle_ids[5]
    report = tmp_path / "collisions.xml"
    report.write_text(
        "<collisions>\n"
        f'  <collision time="35.00" type="collision" lane="x_0" pos="3.1" collider="{collider}" '
        f'victim="{victim}" colliderType="car0" victimType="car0" colliderSpeed="5.2" '
        'victimSpeed="0.0"/>\n</collisions>\n'
    )
    tainted = np.zeros_like(tracks.valid)
    assert _taint_collisions(report, {v: i for i, v in enumerate(tracks.vehicle_ids)}, tainted) == 1
    for v in (3, 5):
        assert tainted[v, 349:400].all() and not tainted[v, :349].any()
        assert not tainted[v, 400:].any()
    assert tainted.sum() == 2 * 51


def test_categories_follow_presence(run) -> None:
    _, _, windows = run
    for w in windows:
        a = w.scene.agents
        for row in range(1, len(a)):
            now = a.valid[row, CURRENT_STEP]
            full_future = a.valid[row, CURRENT_STEP:].all()
            expected = (
                TrackCategory.SCORED if full_future
                else TrackCategory.UNSCORED if now else TrackCategory.FRAGMENT
            )  # fmt: skip
            assert a.category[row] == expected


def test_runs_are_deterministic(tmp_path: Path) -> None:
    small = SimulationRun("ingolstadt", density=300.0, seed=4, duration_s=30.0)
    a = simulate(small, tmp_path / "a", tmp_path / "networks")
    b = simulate(small, tmp_path / "b", tmp_path / "networks")
    assert a.vehicle_ids == b.vehicle_ids and len(a.vehicle_ids) > 0
    np.testing.assert_array_equal(a.position, b.position)
    np.testing.assert_array_equal(a.valid, b.valid)
