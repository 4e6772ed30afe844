"""``pop-client bag IN OUT``: predict the tracked objects of a ROS 2 bag and write Autoware's
``PredictedObjects`` into a new bag, without a ROS install (``rosbags`` reads and writes MCAP
and SQLite3 storage in pure Python).

    pop-client bag IN OUT [--url URL | --grpc HOST:PORT] [--model pop|hivt|ab]
                          [--map LANES.json | --map-id ID] [--topic T] [--out-topic T]

IN is a rosbag2 folder (or its one ``.mcap``/``.db3`` file) with a topic of
``autoware_perception_msgs/msg/TrackedObjects``; every message of it becomes one predict call
and one ``autoware_perception_msgs/msg/PredictedObjects`` in OUT (a new rosbag2 folder, in the
input's storage unless ``--storage``), with the input's header (stamp, frame_id) and bag
timestamp. Each object's last :data:`HISTORY_S` seconds are carried here and sent with every
call (no ``session_id``): the answers do not depend on the service's track cache, its TTL or
its Redis, and a bag can be replayed at any speed, any number of times.

Mapping. A ``TrackedObject`` is an agent: id = its UUID as hex; type = its most probable
classification (:data:`LABEL_TYPES`); position = ``kinematics.pose_with_covariance.pose``
(x, y); heading = the orientation's yaw; velocity = the twist, which Autoware gives in the
object's frame, rotated by the yaw into the bag's frame (heading and velocity are left for the
service to derive from the motion when ``orientation_availability`` says the yaw is unknown,
the heading alone when only its sign is); time = the header stamp, in seconds after the
first message's. The calls ask for the service's ``autoware`` answer shape, whose objects are
``PredictedObject``s already (docs/answers.md): every mode a ``PredictedPath`` as Autoware's
are, the object's pose now, then the 60 predicted poses 0.1 s apart, each oriented along the
path, ``time_step`` 0.1 s, ``confidence`` = the mode's probability. Those paths are copied
as they come, but for z: the service is planar (z = 0), and each pose gets the object's z.
What the service is not sent is copied from the input: id, existence probability,
classification and shape, and the initial pose, twist and acceleration with their
covariances (the service's classification, from the agent type sent, would lose e.g. truck).

The message definitions (:data:`AUTOWARE_MSGS`) follow ``autoware_perception_msgs`` of
autowarefoundation/autoware_msgs; a bag that embeds its own definitions (MCAP always, SQLite3
from Iron on) is read with those.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import uuid
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import Connection, ConnectionExtRosbag2, Nodetype
from rosbags.rosbag2 import ReaderError, StoragePlugin, Writer, WriterError
from rosbags.typesys import Stores, TypesysError, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from pop.client.cli import UsageError, add_connection_arguments
from pop.client.grpc import GrpcPredictionClient
from pop.client.http import PredictionClient, RetryPolicy
from pop.client.types import Agent, Lane, Point, PredictedObject, PredictResult

PKG = "autoware_perception_msgs/msg"
TRACKED_OBJECTS = f"{PKG}/TrackedObjects"
PREDICTED_OBJECTS = f"{PKG}/PredictedObjects"

# Autoware's topics: the tracker's output, and the predictor's, where planning listens
AUTOWARE_TRACKED_TOPIC = "/perception/object_recognition/tracking/objects"
AUTOWARE_PREDICTED_TOPIC = "/perception/object_recognition/objects"

HISTORY_S = 5.5  # the service's 5 s window plus one gap, so its first step can interpolate
TIME_STEP_S = 0.1  # the service's trajectories: one point per 0.1 s after "now"
ANSWER_SHAPE = "autoware"  # the service's answers as PredictedObject (docs/answers.md)

# autoware_perception_msgs (autowarefoundation/autoware_msgs): the tracker's output, the
# predictor's, and what they hold; geometry_msgs, std_msgs, builtin_interfaces and
# unique_identifier_msgs come with rosbags' ROS 2 Humble store. Comments left out.
AUTOWARE_MSGS: dict[str, str] = {
    f"{PKG}/ObjectClassification": """\
uint8 UNKNOWN = 0
uint8 CAR = 1
uint8 TRUCK = 2
uint8 BUS = 3
uint8 TRAILER = 4
uint8 MOTORCYCLE = 5
uint8 BICYCLE = 6
uint8 PEDESTRIAN = 7
uint8 ANIMAL = 8
uint8 HAZARD = 9
uint8 OVER_DRIVABLE = 10
uint8 UNDER_DRIVABLE = 11

uint8 label
float32 probability
""",
    f"{PKG}/Shape": """\
uint8 BOUNDING_BOX = 0
uint8 CYLINDER = 1
uint8 POLYGON = 2

uint8 type
geometry_msgs/Polygon footprint
geometry_msgs/Vector3 dimensions
""",
    f"{PKG}/TrackedObjectKinematics": """\
uint8 UNAVAILABLE = 0
uint8 SIGN_UNKNOWN = 1
uint8 AVAILABLE = 2

geometry_msgs/PoseWithCovariance pose_with_covariance
uint8 orientation_availability
geometry_msgs/TwistWithCovariance twist_with_covariance
geometry_msgs/AccelWithCovariance acceleration_with_covariance
bool is_stationary
""",
    f"{PKG}/TrackedObject": """\
unique_identifier_msgs/UUID object_id
float32 existence_probability
ObjectClassification[] classification
TrackedObjectKinematics kinematics
Shape shape
""",
    f"{PKG}/TrackedObjects": """\
std_msgs/Header header
TrackedObject[] objects
""",
    f"{PKG}/PredictedPath": """\
geometry_msgs/Pose[<=100] path
builtin_interfaces/Duration time_step
float32 confidence
""",
    f"{PKG}/PredictedObjectKinematics": """\
geometry_msgs/PoseWithCovariance initial_pose_with_covariance
geometry_msgs/TwistWithCovariance initial_twist_with_covariance
geometry_msgs/AccelWithCovariance initial_acceleration_with_covariance
PredictedPath[<=10] predicted_paths
""",
    f"{PKG}/PredictedObject": """\
unique_identifier_msgs/UUID object_id
float32 existence_probability
ObjectClassification[] classification
PredictedObjectKinematics kinematics
Shape shape
""",
    f"{PKG}/PredictedObjects": """\
std_msgs/Header header
PredictedObject[] objects
""",
}

# ObjectClassification.label → the service's agent type (pop/service/schemas.py AGENT_TYPES):
# trucks and trailers move as vehicles; animals and unknown objects go as unknown, which the
# service predicts as the trained type that moves most alike and says so (assumed_type)
LABEL_TYPES: dict[int, str] = {
    0: "unknown",  # UNKNOWN
    1: "vehicle",  # CAR
    2: "vehicle",  # TRUCK
    3: "bus",  # BUS
    4: "vehicle",  # TRAILER
    5: "motorcyclist",  # MOTORCYCLE
    6: "cyclist",  # BICYCLE
    7: "pedestrian",  # PEDESTRIAN
    8: "unknown",  # ANIMAL
    9: "static",  # HAZARD
    10: "static",  # OVER_DRIVABLE
    11: "static",  # UNDER_DRIVABLE
}
ORIENTATION_UNAVAILABLE, ORIENTATION_SIGN_UNKNOWN = 0, 1


def typestore() -> Typestore:
    """ROS 2 Humble's types plus :data:`AUTOWARE_MSGS`."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    for name, text in AUTOWARE_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


# -- geometry --------------------------------------------------------------------------------


def yaw_of(q: Any) -> float:
    """The yaw (rad CCW from +x) of a geometry_msgs/Quaternion."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def uuid_hex(object_id: Any) -> str:
    return bytes(bytearray(int(b) for b in object_id.uuid)).hex()


def stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def agent_type(classification: Sequence[Any]) -> str:
    if not classification:
        return "unknown"
    best = max(classification, key=lambda c: float(c.probability))
    return LABEL_TYPES.get(int(best.label), "unknown")


def observation(obj: Any, t: float) -> Point:
    """A ``TrackedObject`` at time ``t`` as one point of its agent's history."""
    k = obj.kinematics
    pose = k.pose_with_covariance.pose
    x, y = float(pose.position.x), float(pose.position.y)
    availability = int(k.orientation_availability)
    if availability == ORIENTATION_UNAVAILABLE:
        return Point(t, x, y)
    yaw = yaw_of(pose.orientation)
    linear = k.twist_with_covariance.twist.linear
    c, s = math.cos(yaw), math.sin(yaw)
    vx = c * float(linear.x) - s * float(linear.y)
    vy = s * float(linear.x) + c * float(linear.y)
    heading = None if availability == ORIENTATION_SIGN_UNKNOWN else yaw
    return Point(t, x, y, heading=heading, vx=vx, vy=vy)


@dataclass
class Histories:
    """Each object's points of the last :data:`HISTORY_S` seconds (bag time), carried from
    message to message by this client."""

    window_s: float = HISTORY_S
    tracks: dict[str, deque[Point]] = field(default_factory=dict)

    def observe(self, agent_id: str, point: Point) -> tuple[Point, ...]:
        track = self.tracks.setdefault(agent_id, deque())
        while track and track[-1].t >= point.t - 1e-3:  # a replayed or reordered stamp
            track.pop()
        track.append(point)
        return tuple(track)

    def forget_before(self, now: float) -> None:
        """Drop the points, and the objects, older than the window before ``now``."""
        horizon = now - self.window_s - 1e-6
        for agent_id in list(self.tracks):
            track = self.tracks[agent_id]
            while track and track[0].t < horizon:
                track.popleft()
            if not track:
                del self.tracks[agent_id]


def agents_of(message: Any, t: float, histories: Histories) -> list[Agent]:
    """The objects of one ``TrackedObjects`` message as agents with their carried histories
    (message order; an id seen twice in one message is sent once, its first object)."""
    histories.forget_before(t)
    agents: dict[str, Agent] = {}
    for obj in message.objects:
        agent_id = uuid_hex(obj.object_id)
        if agent_id in agents:
            continue
        history = histories.observe(agent_id, observation(obj, t))
        agents[agent_id] = Agent(agent_id, agent_type(obj.classification), history)
    return list(agents.values())


# -- the answer as PredictedObjects ----------------------------------------------------------


class Rebuild:
    """Messages of the output's typestore, values copied from the input's (which may be
    another store: the bag's own definitions)."""

    def __init__(self, store: Typestore) -> None:
        self.store = store
        self.types = store.types

    def copy(self, value: Any, typename: str) -> Any:
        """A standard message (geometry_msgs, std_msgs, …) rebuilt field by field."""
        cls = self.types[typename]
        _, fields = self.store.fielddefs[typename]
        kwargs = {}
        for name, (kind, detail) in fields:
            v = getattr(value, name)
            detail = cast(Any, detail)  # its shape follows kind
            if kind == Nodetype.NAME:  # a message
                kwargs[name] = self.copy(v, detail)
            elif kind in (Nodetype.ARRAY, Nodetype.SEQUENCE) and detail[0][0] == Nodetype.NAME:
                kwargs[name] = [self.copy(x, detail[0][1]) for x in v]
            else:  # a value, or an array of values (numpy)
                kwargs[name] = v
        return cls(**kwargs)

    def pose(self, position: Sequence[float], orientation: Sequence[float]) -> Any:
        t = self.types
        x, y, z = (float(v) for v in position)
        qx, qy, qz, qw = (float(v) for v in orientation)
        return t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=x, y=y, z=z),
            orientation=t["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
        )

    def predicted_object(self, obj: Any, predicted: PredictedObject | None) -> Any:
        t = self.types
        k = obj.kinematics
        z = float(k.pose_with_covariance.pose.position.z)
        paths = []
        for path in predicted.predicted_paths if predicted is not None else ():
            seconds = math.floor(path.time_step)
            paths.append(
                t[f"{PKG}/PredictedPath"](
                    path=[
                        self.pose((x, y, z), orientation)  # the service is planar: z = 0
                        for (x, y, _), orientation in zip(
                            path.positions.tolist(), path.orientations.tolist(), strict=True
                        )
                    ],
                    time_step=t["builtin_interfaces/msg/Duration"](
                        sec=seconds, nanosec=round((path.time_step - seconds) * 1e9)
                    ),
                    confidence=float(path.confidence),
                )
            )
        shape = obj.shape
        return t[f"{PKG}/PredictedObject"](
            object_id=self.copy(obj.object_id, "unique_identifier_msgs/msg/UUID"),
            existence_probability=float(obj.existence_probability),
            classification=[
                t[f"{PKG}/ObjectClassification"](
                    label=int(c.label), probability=float(c.probability)
                )
                for c in obj.classification
            ],
            kinematics=t[f"{PKG}/PredictedObjectKinematics"](
                initial_pose_with_covariance=self.copy(
                    k.pose_with_covariance, "geometry_msgs/msg/PoseWithCovariance"
                ),
                initial_twist_with_covariance=self.copy(
                    k.twist_with_covariance, "geometry_msgs/msg/TwistWithCovariance"
                ),
                initial_acceleration_with_covariance=self.copy(
                    k.acceleration_with_covariance, "geometry_msgs/msg/AccelWithCovariance"
                ),
                predicted_paths=paths,
            ),
            shape=t[f"{PKG}/Shape"](
                type=int(shape.type),
                footprint=self.copy(shape.footprint, "geometry_msgs/msg/Polygon"),
                dimensions=self.copy(shape.dimensions, "geometry_msgs/msg/Vector3"),
            ),
        )

    def predicted_objects(self, message: Any, result: PredictResult) -> Any:
        by_agent = result.objects_by_agent()
        return self.types[PREDICTED_OBJECTS](
            header=self.copy(message.header, "std_msgs/msg/Header"),
            objects=[
                self.predicted_object(obj, by_agent.get(uuid_hex(obj.object_id)))
                for obj in message.objects
            ],
        )


# -- streaming a bag -------------------------------------------------------------------------


@dataclass(frozen=True)
class BagSummary:
    messages: int
    objects: int
    predicted: int
    topic: str
    out_topic: str


def default_out_topic(topic: str) -> str:
    """Autoware's tracker topic → its predictor's; ``…/objects`` → ``…/predicted_objects``."""
    if topic == AUTOWARE_TRACKED_TOPIC:
        return AUTOWARE_PREDICTED_TOPIC
    base = topic[: -len("/objects")] if topic.endswith("/objects") else topic.rstrip("/")
    return f"{base}/predicted_objects"


def storage_of(path: Path) -> StoragePlugin:
    """The storage of a rosbag2 folder or file: MCAP when it holds ``.mcap`` files."""
    mcap = path.suffix == ".mcap" if path.is_file() else any(path.glob("*.mcap"))
    return StoragePlugin.MCAP if mcap else StoragePlugin.SQLITE3


def pick_topic(connections: Sequence[Connection], topic: str | None) -> list[Connection]:
    tracked = [c for c in connections if c.msgtype == TRACKED_OBJECTS]
    topics = sorted({c.topic for c in tracked})
    if topic is None:
        if AUTOWARE_TRACKED_TOPIC in topics:
            topic = AUTOWARE_TRACKED_TOPIC
        elif len(topics) == 1:
            topic = topics[0]
        elif not topics:
            raise UsageError(f"no topic of {TRACKED_OBJECTS} in the bag")
        else:
            raise UsageError(f"several topics of {TRACKED_OBJECTS}: {topics}; pick one (--topic)")
    chosen = [c for c in tracked if c.topic == topic]
    if not chosen:
        raise UsageError(f"no {TRACKED_OBJECTS} on {topic} (the bag's: {topics or 'none'})")
    return chosen


def read_tracked(
    reader: AnyReader, connections: Sequence[Connection], fallback: Typestore
) -> Iterator[tuple[Connection, int, Any]]:
    """The chosen topic's messages, deserialized with the bag's own definitions where it
    has them (those of the ROS version that recorded it), else with :func:`typestore`'s."""
    store = reader.typestore if TRACKED_OBJECTS in reader.typestore.types else fallback
    for connection, timestamp, raw in reader.messages(connections=connections):
        yield connection, timestamp, store.deserialize_cdr(raw, TRACKED_OBJECTS)


def stream_bag(
    client: PredictionClient | GrpcPredictionClient,
    source: Path,
    target: Path,
    *,
    topic: str | None = None,
    out_topic: str | None = None,
    storage: StoragePlugin | None = None,
    model: str | None = None,
    num_modes: int | None = None,
    map_id: str | None = None,
    on_message=None,
) -> BagSummary:
    """Predict every message of ``source``'s tracked objects into a new bag ``target``."""
    store = typestore()
    rebuild = Rebuild(store)
    histories = Histories()
    messages = objects = predicted = 0
    t0: int | None = None
    try:
        with AnyReader([source], default_typestore=store) as reader:
            chosen = pick_topic(reader.connections, topic)
            out_topic = out_topic or default_out_topic(chosen[0].topic)
            if out_topic == chosen[0].topic:
                raise UsageError(f"--out-topic {out_topic} is the input topic")
            ext = chosen[0].ext
            qos = ext.offered_qos_profiles if isinstance(ext, ConnectionExtRosbag2) else []
            with Writer(target, version=9, storage_plugin=storage or storage_of(source)) as out:
                connection = out.add_connection(
                    out_topic, PREDICTED_OBJECTS, typestore=store, offered_qos_profiles=qos
                )
                for _, timestamp, message in read_tracked(reader, chosen, store):
                    stamp = stamp_ns(message.header.stamp)
                    t0 = stamp if t0 is None else t0
                    t = (stamp - t0) / 1e9  # seconds after the first message: exact in float
                    agents = agents_of(message, t, histories)
                    if agents:
                        result = client.predict(
                            agents,
                            model=model,
                            timestamp=t,
                            map_id=map_id,
                            num_modes=num_modes,
                            answer_shape=ANSWER_SHAPE,
                        )
                    else:  # an empty message: an empty answer, no call
                        result = PredictResult("", "", None, t, TIME_STEP_S, (), (), "off")
                    answer = rebuild.predicted_objects(message, result)
                    out.write(connection, timestamp, store.serialize_cdr(answer, PREDICTED_OBJECTS))
                    messages += 1
                    objects += len(message.objects)
                    predicted += len(result.objects)
                    if on_message is not None:
                        on_message(messages, t, len(message.objects), len(result.objects))
    except (AnyReaderError, ReaderError, WriterError, TypesysError, FileNotFoundError) as e:
        raise UsageError(f"{type(e).__name__}: {e}") from e
    return BagSummary(messages, objects, predicted, chosen[0].topic, out_topic)


# -- the command -----------------------------------------------------------------------------


def add_bag_command(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bag",
        help="predict a ROS 2 bag's Autoware TrackedObjects into a bag of PredictedObjects",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("bag_in", type=Path, metavar="IN", help="rosbag2 folder, .mcap or .db3")
    parser.add_argument("bag_out", type=Path, metavar="OUT", help="the new rosbag2 folder")
    add_connection_arguments(parser)
    parser.add_argument(
        "--grpc", default=None, metavar="HOST:PORT", help="call the service over gRPC instead"
    )
    parser.add_argument("--model", choices=["pop", "hivt", "ab"], default=None)
    parser.add_argument("--num-modes", type=int, default=None, metavar="K")
    where = parser.add_mutually_exclusive_group()
    where.add_argument(
        "--map", type=Path, default=None, metavar="LANES.json",
        help='lanes in the bag\'s frame, {"lanes": [...]} as PUT /v1/maps takes them; '
        "registered for the run and deleted after",
    )  # fmt: skip
    where.add_argument("--map-id", default=None, metavar="ID", help="a map registered already")
    parser.add_argument(
        "--topic", default=None, help="input topic (default: the bag's TrackedObjects topic)"
    )
    parser.add_argument(
        "--out-topic", default=None, help="output topic (default: from the input's, see above)"
    )
    parser.add_argument(
        "--storage", choices=["mcap", "sqlite3"], default=None, help="(default: the input's)"
    )
    parser.add_argument("--quiet", action="store_true", help="no line per message")
    parser.set_defaults(handler=bag_main)


def read_lanes(path: Path) -> list[Lane]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise UsageError(f"{path}: {e.strerror or e}") from e
    except json.JSONDecodeError as e:
        raise UsageError(f"{path}: not JSON: {e}") from e
    lanes = data.get("lanes") if isinstance(data, dict) else None
    if not isinstance(lanes, list):
        raise UsageError(f'{path}: expected {{"lanes": [...]}}')
    try:
        return [Lane(**lane) for lane in lanes]
    except (TypeError, ValueError) as e:
        raise UsageError(f"{path}: a lane is not one: {e}") from e


def bag_main(args: argparse.Namespace) -> int:
    if not args.bag_in.exists():
        raise UsageError(f"{args.bag_in}: no such bag")
    if args.bag_out.exists():
        raise UsageError(f"{args.bag_out}: exists already (a bag is written new)")
    lanes = read_lanes(args.map) if args.map is not None else None
    storage = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}.get(args.storage)
    client: PredictionClient | GrpcPredictionClient = (
        GrpcPredictionClient(
            args.grpc,
            timeout=args.timeout,
            retry=RetryPolicy(retries=args.retries),
            api_key=args.api_key,
        )
        if args.grpc
        else PredictionClient(
            args.url, timeout=args.timeout, retries=args.retries, api_key=args.api_key
        )
    )

    def show(n: int, t: float, objects: int, predicted: int) -> None:
        if not args.quiet:
            print(f"message {n:5d}  t={t:7.2f}s  objects {objects:3d}  predicted {predicted:3d}")

    with client:
        map_id = args.map_id
        if lanes is not None:
            map_id = f"bag-{uuid.uuid4().hex[:12]}"
            client.put_map(map_id, lanes)
        try:
            summary = stream_bag(
                client,
                args.bag_in,
                args.bag_out,
                topic=args.topic,
                out_topic=args.out_topic,
                storage=storage,
                model=args.model,
                num_modes=args.num_modes,
                map_id=map_id,
                on_message=show,
            )
        except BaseException:
            if args.bag_out.exists():  # no half-written bag: a rerun writes it anew
                shutil.rmtree(args.bag_out)
            raise
        finally:
            if lanes is not None and map_id is not None:
                client.delete_map(map_id)
    print(
        f"{summary.messages} messages of {summary.topic}: {summary.objects} objects, "
        f"{summary.predicted} predicted → {args.bag_out} ({summary.out_topic})"
    )
    return 0
