"""One SUMO run: demand from randomTrips, the simulation in-process through libsumo, and its
floating-car data as dense per-vehicle tracks at 10 Hz (vehicle centres, not bumpers)."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from model.data.sumo.networks import network_file, sumo_binary, sumo_env, sumo_home
from model.data.sumo.vtypes import vtype_additional
from model.scene import TIME_STEP, ObjectType

# A step longer than this at 0.1 s is not driving: a teleport or an insertion artefact.
MAX_STEP_DISTANCE = 3.0


@dataclass(frozen=True)
class SimulationRun:
    """What a run simulates; together with the code it determines the output exactly."""

    network: str  # a name understood by networks.network_file
    density: float  # randomTrips --insertion-density: vehicles per hour per km of lane
    seed: int
    duration_s: float = 660.0
    lane_change_duration_s: float = 3.0

    @property
    def name(self) -> str:
        return f"{self.network}_d{self.density:g}_s{self.seed}"


@dataclass
class Tracks:
    """Dense tracks of a run: V vehicles by F frames (frame f is time f * 0.1 s)."""

    vehicle_ids: list[str]
    object_type: np.ndarray  # (V,) int8
    position: np.ndarray  # (V, F, 2) float32, vehicle centres
    heading: np.ndarray  # (V, F) float32, radians CCW from +x
    speed: np.ndarray  # (V, F) float32
    valid: np.ndarray  # (V, F) bool
    # (V, F) bool: frames a window must not contain for that vehicle (teleports, jumps,
    # collisions and the seconds after one, when "warn" lets cars drive through each other)
    tainted: np.ndarray
    num_collisions: int
    num_teleports: int

    @property
    def num_frames(self) -> int:
        return self.valid.shape[1]


COLLISION_TAINT_FRAMES = 50  # 5 s after a collision


def simulate(run: SimulationRun, work_dir: Path, network_dir: Path) -> Tracks:
    """Run ``run`` in ``work_dir`` (scratch files) and return its tracks."""
    work_dir.mkdir(parents=True, exist_ok=True)
    net = network_file(run.network, network_dir)
    additional, vtypes = vtype_additional(run.seed)
    types_file = work_dir / "types.add.xml"
    types_file.write_text(additional)
    routes = work_dir / "routes.rou.xml"
    _random_trips(net, routes, run, work_dir)
    fcd = work_dir / "fcd.parquet"
    collisions = work_dir / "collisions.xml"
    _run_libsumo(net, types_file, routes, fcd, collisions, run)
    return _read_tracks(fcd, collisions, vtypes, run)


def _random_trips(net: Path, routes: Path, run: SimulationRun, work_dir: Path) -> None:
    # vehicles departing in the last seconds could not fill an 11 s window
    depart_end = 0.9 * run.duration_s
    cmd = [
        sys.executable, str(sumo_home() / "tools" / "randomTrips.py"),
        "-n", str(net), "-o", str(work_dir / "trips.xml"), "-r", str(routes),
        "-b", "0", "-e", f"{depart_end:g}",
        "--insertion-density", f"{run.density:g}",
        "--fringe-factor", "5", "--min-distance", "200",
        "--seed", str(run.seed), "--validate",
        # --vclass only: --vehicle-class would write its own vType and bypass the fleet
        "--vclass", "passenger",
        "--trip-attributes", 'departLane="best" departSpeed="max"',
    ]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, env=sumo_env(), cwd=work_dir)
    if done.returncode != 0:
        raise RuntimeError(f"randomTrips failed for {run.name}: {done.stderr[-2000:]}")


def _run_libsumo(
    net: Path, types_file: Path, routes: Path, fcd: Path, collisions: Path, run: SimulationRun
) -> None:
    # libsumo looks for SUMO_HOME (for its data files) in the process environment
    os.environ.setdefault("SUMO_HOME", str(sumo_home()))
    with _quiet_stdout():
        import libsumo

    args = [
        sumo_binary("sumo"),
        "-n", str(net), "-a", str(types_file), "-r", str(routes),
        "-e", f"{run.duration_s:g}", "--step-length", f"{TIME_STEP:g}",
        "--lanechange.duration", f"{run.lane_change_duration_s:g}",
        "--collision.action", "warn", "--collision.check-junctions",
        "--collision-output", str(collisions),
        # teleports stay on so that gridlock dissolves; their tracks get tainted below
        "--time-to-teleport", "120",
        "--ignore-route-errors",
        "--seed", str(run.seed),
        "--fcd-output", str(fcd),
        "--fcd-output.attributes", "x,y,angle,speed,type",
        "--no-step-log", "--no-warnings", "--duration-log.disable",
    ]  # fmt: skip
    libsumo.start(args)
    try:
        libsumo.simulationStep(run.duration_s)
    finally:
        libsumo.close()


@contextlib.contextmanager
def _quiet_stdout():
    """libsumo warns on import that its bundled arrow differs from pyarrow's; reading and
    writing parquet in the same process works (checked by the generator's tests)."""
    fd = sys.stdout.fileno()
    saved = os.dup(fd)
    try:
        with open(os.devnull, "w") as devnull:
            sys.stdout.flush()
            os.dup2(devnull.fileno(), fd)
            yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, fd)
        os.close(saved)


def _read_tracks(fcd: Path, collisions: Path, vtypes: dict, run: SimulationRun) -> Tracks:
    table = pq.read_table(
        fcd,
        columns=["timestep_time", "vehicle_id", "vehicle_x", "vehicle_y", "vehicle_angle",
                 "vehicle_speed", "vehicle_type"],
    )  # fmt: skip
    frame = np.rint(table["timestep_time"].to_numpy() / TIME_STEP).astype(np.int64)
    ids = pc.dictionary_encode(table["vehicle_id"]).combine_chunks()
    vehicle = ids.indices.to_numpy().astype(np.int64)
    vehicle_ids = [str(v) for v in ids.dictionary.to_pylist()]
    num_v, num_f = len(vehicle_ids), int(round(run.duration_s / TIME_STEP)) + 1
    num_f = max(num_f, int(frame.max()) + 1) if len(frame) else num_f

    type_per_row = table["vehicle_type"].to_numpy(zero_copy_only=False)
    length = np.zeros(num_v, np.float32)
    object_type = np.full(num_v, ObjectType.VEHICLE, np.int8)
    first_row = np.unique(vehicle, return_index=True)[1]
    for v, row in zip(np.unique(vehicle), first_row, strict=True):
        vt = vtypes[str(type_per_row[row])]
        length[v] = vt.length
        object_type[v] = vt.object_type

    # SUMO reports the middle of the front bumper and a navigational angle (0 = north,
    # clockwise). Its angle snaps to the next lane's direction when a car leaves a junction
    # (up to 60 degrees in one step), so a centre computed from it jumps by metres. Instead
    # the body follows the front's path: the centre lies half a length back along it, and
    # the heading is the chord from the centre to the front.
    yaw = np.radians(90.0 - table["vehicle_angle"].to_numpy().astype(np.float64))
    front = np.zeros((num_v, num_f, 2), np.float64)
    sumo_yaw = np.zeros((num_v, num_f), np.float64)
    valid = np.zeros((num_v, num_f), bool)
    speed = np.zeros((num_v, num_f), np.float32)
    front[vehicle, frame, 0] = table["vehicle_x"].to_numpy()
    front[vehicle, frame, 1] = table["vehicle_y"].to_numpy()
    sumo_yaw[vehicle, frame] = yaw
    speed[vehicle, frame] = table["vehicle_speed"].to_numpy()
    valid[vehicle, frame] = True
    position, heading = _body_pose(front, sumo_yaw, valid, length)

    tainted = np.zeros_like(valid)
    num_teleports = _taint_gaps_and_jumps(position, valid, tainted)
    num_collisions = _taint_collisions(collisions, {v: i for i, v in enumerate(vehicle_ids)},
                                       tainted)  # fmt: skip
    return Tracks(vehicle_ids, object_type, position, heading, speed, valid, tainted,
                  num_collisions, num_teleports)  # fmt: skip


def _body_pose(
    front: np.ndarray, sumo_yaw: np.ndarray, valid: np.ndarray, length: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Centres and headings from front-bumper paths, one unbroken segment at a time."""
    position = np.zeros(front.shape, np.float32)
    heading = np.zeros(valid.shape, np.float32)
    for v in range(valid.shape[0]):
        frames = np.flatnonzero(valid[v])
        if len(frames) == 0:
            continue
        breaks = np.flatnonzero(np.diff(frames) != 1) + 1
        for seg in np.split(frames, breaks):
            path = front[v, seg]
            step = np.linalg.norm(np.diff(path, axis=0), axis=1)
            # strictly increasing arc length keeps np.interp well defined while stopped
            arc = np.concatenate([[0.0], np.cumsum(step + 1e-9)])
            target = arc - 0.5 * float(length[v])
            centre = np.stack(
                [np.interp(target, arc, path[:, 0]), np.interp(target, arc, path[:, 1])], axis=1
            )
            # before the path is half a length long (just inserted), extend it backwards
            # along the direction the car was inserted with
            before = target < 0
            if before.any():
                back = np.stack([np.cos(sumo_yaw[v, seg[0]]), np.sin(sumo_yaw[v, seg[0]])])
                centre[before] = path[0] + target[before, None] * back
            chord = path - centre
            position[v, seg] = centre
            heading[v, seg] = np.arctan2(chord[:, 1], chord[:, 0])
    return position, heading


def _taint_gaps_and_jumps(position: np.ndarray, valid: np.ndarray, tainted: np.ndarray) -> int:
    """A teleport shows as a gap in a vehicle's frames (it leaves the network) followed by a
    reappearance elsewhere; taint the frames around it, and any step longer than 3 m."""
    gaps = 0
    both = valid[:, 1:] & valid[:, :-1]
    step = np.linalg.norm(np.diff(position, axis=1), axis=-1)
    jump_v, jump_f = np.nonzero(both & (step > MAX_STEP_DISTANCE))
    tainted[jump_v, jump_f] = True
    tainted[jump_v, jump_f + 1] = True
    # a gap: valid, then invalid, then valid again
    ends = valid[:, :-1] & ~valid[:, 1:]  # last frame before an absence
    for v, f in zip(*np.nonzero(ends), strict=True):
        later = np.flatnonzero(valid[v, f + 1 :])
        if len(later):
            gaps += 1
            tainted[v, f : f + 2 + later[0]] = True
    return gaps


def _taint_collisions(collisions: Path, index: dict[str, int], tainted: np.ndarray) -> int:
    if not collisions.exists() or collisions.stat().st_size == 0:
        return 0
    count = 0
    for event in ET.parse(collisions).getroot().iter("collision"):
        frame = int(round(float(event.get("time", "0")) / TIME_STEP))
        count += 1
        for role in ("collider", "victim"):
            v = index.get(event.get(role, ""))
            if v is not None:
                tainted[v, max(frame - 1, 0) : frame + COLLISION_TAINT_FRAMES] = True
    return count
