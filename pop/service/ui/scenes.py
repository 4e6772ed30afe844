"""Scenes for the viewer, as documents the page can send to ``POST /v1/compare`` unchanged.

A :class:`SceneDocument` is one :class:`pop.data.scene.Scene` turned into the public request
format (every agent seen in the 5 s history with its points at ``t = step * 0.1 s``, "now"
as ``timestamp``, the lanes inline) plus what a request cannot carry: the ground-truth
future of each agent, the AV2-style categories (which agent is focal) and the attribution
of the data. Every source goes through the one loader of its format in ``pop.data`` and
then through :func:`scene_document`, so a shipped scene and an uploaded one are the same
kind of thing.

The shipped scenes live in ``pop/service/ui/scenes/<source>/<name>.json.gz`` (written once by
``python -m pop.service.ui.build_scenes``; each source folder keeps its LICENSE/NOTICE/SOURCE),
so an installed package shows them without the test fixtures or a SUMO dataset beside it.
"""

from __future__ import annotations

import gzip
import json
import tempfile
from functools import cache
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from pop.data.scene import (
    NUM_FUTURE,
    TIME_STEP,
    LaneGraph,
    LaneType,
    ObjectType,
    Scene,
    TrackCategory,
)
from pop.service.errors import MalformedRequest, NotFound, RequestError
from pop.service.schemas import AgentIn, Lane, MapIn, Point, PredictRequest

SCENES_DIR = Path(__file__).parent / "scenes"
SUFFIX = ".json.gz"
# scene arrays are float32 (~0.1 mm at these coordinates): more digits are noise in the JSON
POSITION_DECIMALS = 3
ANGLE_DECIMALS = 4
# what a predicted agent is by default: the agents a benchmark scores
PREDICTED_CATEGORIES = (TrackCategory.FOCAL, TrackCategory.SCORED)

AV2_ATTRIBUTION = "Argoverse 2 © 2022 Argo AI, LLC, CC BY-NC-SA 4.0 (non-commercial)"


class SceneInfo(BaseModel):
    model_config = ConfigDict(allow_inf_nan=False)  # the ground truth too must be valid JSON
    id: str
    title: str
    source: str
    city: str
    agents: int
    lanes: int
    attribution: str


class SceneDocument(SceneInfo):
    timestamp: float = Field(description='"now" (s), the request\'s timestamp')
    focal_id: str | None
    categories: dict[str, str] = Field(description="agent id -> focal/scored/unscored/fragment")
    request: PredictRequest = Field(description="the scene as a POST /v1/compare body")
    future: dict[str, list[tuple[float, float] | None]] = Field(
        description="ground truth: per agent with a future, 60 points after now (null: unseen)"
    )


def scene_document(scene: Scene, scene_id: str, title: str, attribution: str) -> SceneDocument:
    """A loaded scene as the viewer's document (see the module docstring)."""
    a = scene.agents
    now = scene.current_step
    agents: list[AgentIn] = []
    categories: dict[str, str] = {}
    future: dict[str, list[tuple[float, float] | None]] = {}
    for i, agent_id in enumerate(a.ids):
        steps = np.flatnonzero(a.valid[i, : now + 1])
        if len(steps) == 0:
            continue  # appears only in the future: nothing a model could see
        category = TrackCategory(int(a.category[i]))
        history = [
            Point(
                t=_time(int(s)),
                x=_round(a.position[i, s, 0]),
                y=_round(a.position[i, s, 1]),
                heading=_round(a.heading[i, s], ANGLE_DECIMALS),
                vx=_round(a.velocity[i, s, 0]),
                vy=_round(a.velocity[i, s, 1]),
            )
            for s in steps
        ]
        agents.append(
            AgentIn(
                id=agent_id,
                type=ObjectType(int(a.object_type[i])).name.lower(),
                history=history,
                predict=bool(a.valid[i, now]) and category in PREDICTED_CATEGORIES,
            )
        )
        categories[agent_id] = category.name.lower()
        ahead = range(now + 1, min(now + 1 + NUM_FUTURE, scene.num_steps))
        if any(a.valid[i, s] for s in ahead):
            points = [
                (_round(a.position[i, s, 0]), _round(a.position[i, s, 1]))
                if a.valid[i, s]
                else None
                for s in ahead
            ]
            future[agent_id] = points + [None] * (NUM_FUTURE - len(points))
    if not agents:
        raise RequestError.at("scenario", "no agent is observed in the 5 s history")
    focal = a.ids[scene.focal_index] if scene.focal_index >= 0 else None
    return SceneDocument(
        id=scene_id,
        title=title,
        source=scene.source,
        city=scene.city,
        agents=len(agents),
        lanes=len(scene.lanes),
        attribution=attribution,
        timestamp=_time(now),
        focal_id=focal if focal in categories else None,
        categories=categories,
        request=PredictRequest(timestamp=_time(now), agents=agents, map=lane_map(scene.lanes)),
        future=future,
    )


def lane_map(lanes: LaneGraph) -> MapIn:
    """A lane graph in the public map format (links by lane id)."""

    def line(points: np.ndarray) -> list[tuple[float, float]] | None:
        return [(_round(x), _round(y)) for x, y in points] if len(points) else None

    return MapIn(
        lanes=[
            Lane(
                id=lane_id,
                centerline=line(lanes.centerline(i)) or [],
                left_boundary=line(lanes.left_boundary(i)),
                right_boundary=line(lanes.right_boundary(i)),
                type=LaneType(int(lanes.lane_type[i])).name.lower(),
                is_intersection=bool(lanes.is_intersection[i]),
                successors=[lanes.ids[j] for j in lanes.successors_of(i)],
                predecessors=[lanes.ids[j] for j in lanes.predecessors_of(i)],
            )
            for i, lane_id in enumerate(lanes.ids)
        ]
    )


def _time(step: int) -> float:
    return round(float(step) * TIME_STEP, 1)


def _round(value: float | np.floating, decimals: int = POSITION_DECIMALS) -> float:
    return round(float(value), decimals)


# -- the shipped scenes ------------------------------------------------------------------------


def write_document(doc: SceneDocument, folder: Path, name: str) -> Path:
    """Write ``doc`` as ``folder/name.json.gz``; gzip's mtime is fixed so reruns are identical."""
    path = folder / f"{name}{SUFFIX}"
    folder.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as raw, gzip.GzipFile(fileobj=raw, mode="wb", mtime=0) as f:
        f.write(doc.model_dump_json(exclude_none=True).encode())
    return path


@cache
def _shipped() -> dict[str, tuple[SceneInfo, Path]]:
    """Every shipped scene by id, read once (a dozen small files)."""
    out = {}
    for path in sorted(SCENES_DIR.glob(f"*/*{SUFFIX}")):
        doc = json.loads(gzip.decompress(path.read_bytes()))
        info = SceneInfo.model_validate({k: doc[k] for k in SceneInfo.model_fields})
        out[info.id] = (info, path)
    return out


def list_scenes() -> list[SceneInfo]:
    return [info for info, _ in _shipped().values()]


def shipped_document(scene_id: str) -> bytes:
    """The shipped scene's JSON (already a valid document: it was written from one)."""
    found = _shipped().get(scene_id)
    if found is None:
        raise NotFound.at("scene_id", f"no scene {scene_id!r} (GET /ui/api/scenes lists them)")
    return gzip.decompress(found[1].read_bytes())


# -- uploads -----------------------------------------------------------------------------------


def upload_document(
    scenario: bytes, scenario_name: str, map_json: bytes, map_name: str
) -> SceneDocument:
    """An uploaded AV2 scenario (its parquet and its log map JSON) as a document.

    Each broken part is named: 400 when a file cannot be parsed at all, 422 when it parses
    but is not what an AV2 scenario or map holds.
    """
    # imported on the first upload, not with the server: pyarrow (the AV2 reader's) is
    # 45 MiB of a ready server's RSS that only this route uses (issue 31, finding 8)
    import pyarrow as pa
    import pyarrow.parquet as pq

    from pop.data.av2 import load_av2_map, load_av2_scenario

    try:
        pq.read_schema(pa.BufferReader(scenario))
    except (pa.ArrowException, OSError) as e:
        raise MalformedRequest.at(
            "scenario", f"{scenario_name!r} is not a Parquet file: {e}"
        ) from e
    try:
        archive = json.loads(map_json)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise MalformedRequest.at("map", f"{map_name!r} is not JSON: {e}") from e
    if not isinstance(archive, dict) or not isinstance(archive.get("lane_segments"), dict):
        raise RequestError.at(
            "map", f"{map_name!r} has no lane_segments object: not an AV2 log map"
        )
    with tempfile.TemporaryDirectory(prefix="pop-ui-upload-") as tmp:
        # the names av2_scenario_files expects of a scenario folder
        parquet = Path(tmp) / "scenario_upload.parquet"
        parquet.write_bytes(scenario)
        (Path(tmp) / "log_map_archive_upload.json").write_bytes(map_json)
        try:
            load_av2_map(Path(tmp) / "log_map_archive_upload.json")
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise RequestError.at(
                "map", f"{map_name!r} is not an AV2 log map ({type(e).__name__}: {e})"
            ) from e
        try:
            scene = load_av2_scenario(tmp)
        except (ValueError, pa.ArrowException) as e:
            # the loader names its file; the user knows it by the name they uploaded
            message = str(e).replace(str(parquet), repr(scenario_name))
            raise RequestError.at("scenario", f"not an AV2 scenario: {message}") from e
    categories = {int(c) for c in np.unique(scene.agents.category)}
    unknown = sorted(categories - {int(c) for c in TrackCategory})
    if unknown:
        raise RequestError.at(
            "scenario", f"object_category {unknown} outside AV2's track categories 0-3"
        )
    name = scene.scene_id or Path(scenario_name).stem
    try:
        return scene_document(
            scene,
            scene_id=f"upload-{name}",
            title=f"uploaded Argoverse 2 · {scene.city or 'unknown city'} · {name[:8]}",
            attribution="uploaded Argoverse 2 scenario",
        )
    except ValidationError as e:
        # NaN or absurd values: the request format refuses them, so the page could not predict
        where = ".".join(str(part) for part in e.errors()[0]["loc"])
        raise RequestError.at(
            "scenario", f"a value the API cannot carry ({where}: {e.errors()[0]['msg']})"
        ) from e
