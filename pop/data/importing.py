"""``pop data import``: a public dataset read into the sharded store, streaming and resumable.

An importer knows one format. It lists its source's units (a scenario file, a log, a
recording), each with the split it belongs to, and reads one unit into scenes, each scene
with its own lane graph. The driver packs a split's units, in the order of their keys, into
shards of ``units_per_shard``, so a shard's name and content follow from the source alone:
a rerun skips every shard already written whose recorded units are the same, and an
interrupted import resumes where it stopped. A shard is written whole or not at all (the
store renames a finished file into place); the lanes of a shard's scenes are stored once,
side by side, as the shard's own network. Each split's manifest is rewritten at the end and
keeps the shards of every other source in the split.

Memory is bounded by one shard's scenes per worker, whatever the size of the dataset.
A malformed unit stops the import with a :class:`MalformedRecord` naming the file and the
record, and its shard is not written; with ``skip_malformed`` the unit is left out instead
and listed in its shard's info.
"""

from __future__ import annotations

import importlib
import json
import multiprocessing
import time
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from pop.data.scene import LaneGraph, Scene
from pop.data.store import (
    SOURCE_PREFIXES,
    SPLITS,
    ShardScene,
    save_lane_graph,
    shard_entry,
    source_of_shard,
    write_shard,
)


@dataclass(frozen=True)
class SourceUnit:
    """One readable piece of a dataset: what the importer reads in one go."""

    key: str  # unique within the source and stable across runs (a scenario id, a file stem)
    path: Path
    split: str  # one of ``SPLITS``


class MalformedRecord(ValueError):
    """A unit of a dataset that cannot be read: names the file and the record in it."""

    def __init__(self, path: Path | str, record: str, message: str):
        self.path, self.record, self.message = Path(path), record, message
        super().__init__(f"{path}: {record}: {message}")

    def __reduce__(self) -> tuple[type, tuple[Path, str, str]]:
        # raised in a worker process, it must unpickle in the parent with its three parts
        return (MalformedRecord, (self.path, self.record, self.message))


class Importer(Protocol):
    """What ``pop data import`` needs of a format."""

    format: str  # the command's FORMAT argument, e.g. "av2", "eth-ucy"
    source: str  # the store's name for the source: a key of ``SOURCE_PREFIXES``
    units_per_shard: int  # 1 names each shard after its unit

    def units(self, src: Path, split: str | None) -> list[SourceUnit]:
        """Every unit under ``src`` (of ``split`` only, when given); ``FileNotFoundError``
        when ``src`` holds none."""
        ...

    def read(self, unit: SourceUnit) -> list[Scene]:
        """The scenes of one unit; raises :class:`MalformedRecord` on bad input."""
        ...


# FORMAT -> "module:class" of its importer, imported when used (each pulls its own readers)
IMPORTERS = {
    "av2": "pop.data.av2:Av2Importer",
    "commonroad": "pop.data.ngsim:CommonRoadImporter",
    "eth-ucy": "pop.data.ethucy:EthucyImporter",
    "waymo": "pop.data.waymo:WaymoImporter",
    "nuscenes": "pop.data.nuscenes:NuscenesImporter",
    "interaction": "pop.data.interaction:InteractionImporter",
}

VAL_FRACTION = 0.15  # of a source's units, where the source has no split of its own


def hashed_split(key: str, val_fraction: float = VAL_FRACTION) -> str:
    """The split of a unit ``key``: val for about ``val_fraction`` of keys, else train; by
    the crc32 of the key, so the same on every machine and in every process, and stable as
    a dataset grows."""
    return "val" if zlib.crc32(key.encode()) % 10_000 < val_fraction * 10_000 else "train"


def importer_for(format_name: str) -> Importer:
    if format_name not in IMPORTERS:
        raise ValueError(f"unknown format {format_name!r} (known: {', '.join(IMPORTERS)})")
    module, _, name = IMPORTERS[format_name].partition(":")
    importer: Importer = getattr(importlib.import_module(module), name)()
    return importer


@dataclass(frozen=True)
class ShardJob:
    format: str
    split: str
    name: str  # file name of the shard, its network's name without ``.npz``
    units: tuple[SourceUnit, ...]
    skip_malformed: bool


def plan_shards(
    importer: Importer, units: Sequence[SourceUnit], skip_malformed: bool = False
) -> list[ShardJob]:
    """The shards ``units`` go into: per split, in key order, ``units_per_shard`` at a time."""
    prefix = SOURCE_PREFIXES[importer.source]
    jobs = []
    for split in SPLITS:
        mine = sorted((u for u in units if u.split == split), key=lambda u: u.key)
        twins = [a for a, b in zip(mine, mine[1:], strict=False) if a.key == b.key]
        if twins:
            raise ValueError(f"{importer.format}: {twins[0].key!r} twice in split {split}")
        n = max(1, importer.units_per_shard)
        for k in range(0, len(mine), n):
            chunk = tuple(mine[k : k + n])
            name = chunk[0].key if n == 1 else f"{split}_{k // n:05d}"
            jobs.append(ShardJob(importer.format, split, f"{prefix}{name}.npz", chunk,
                                 skip_malformed))  # fmt: skip
    return jobs


def import_dataset(
    format_name: str,
    src: Path,
    data_dir: Path,
    split: str | None = None,
    workers: int = 1,
    progress: bool = True,
    skip_malformed: bool = False,
) -> dict[str, dict]:
    """Import every unit of ``src`` whose shard is missing (or was written from other
    units), then rewrite the manifest of each split it touched; return the manifests."""
    importer = importer_for(format_name)
    if split is not None and split not in SPLITS:
        raise ValueError(f"unknown split {split!r} (known: {', '.join(SPLITS)})")
    src, data_dir = Path(src), Path(data_dir)
    if not src.exists():
        raise FileNotFoundError(f"{src}: no such file or folder")
    units = importer.units(src, split)
    jobs = plan_shards(importer, units, skip_malformed)
    todo = [job for job in jobs if not _written(data_dir, job)]
    started = time.time()
    # here, not at the top: `pop` builds its parser from this registry, and the server's
    # image has no tqdm (the train extra); issue 31, item 1
    from tqdm import tqdm

    bar = tqdm(total=len(units), unit="unit", disable=not progress,
               desc=f"pop data import {format_name}")  # fmt: skip
    bar.update(sum(len(j.units) for j in jobs) - sum(len(j.units) for j in todo))
    scenes = 0
    args = [(job, data_dir) for job in todo]
    if workers > 1 and len(args) > 1:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(min(workers, len(args))) as pool:
            for summary in pool.imap_unordered(_import_shard, args):
                scenes += summary["scenes"]
                bar.update(summary["units"])
                bar.set_postfix(scenes=scenes)
    else:
        for a in args:
            summary = _import_shard(a)
            scenes += summary["scenes"]
            bar.update(summary["units"])
            bar.set_postfix(scenes=scenes)
    bar.close()
    elapsed = time.time() - started
    manifests = {}
    for s in sorted({job.split for job in jobs}):
        mine = [job for job in jobs if job.split == s]
        manifests[s] = update_manifest(data_dir, s, importer.source, [j.name for j in mine],
                                       {"format": format_name, "src": str(src),
                                        "import_seconds": round(elapsed, 1)})  # fmt: skip
    return manifests


def _written(data_dir: Path, job: ShardJob) -> bool:
    path = data_dir / job.split / job.name
    if not path.exists():
        return False
    try:
        with np.load(path, allow_pickle=False) as data:
            info = json.loads(str(data["info"]))
    except (OSError, ValueError, KeyError):
        return False
    return info.get("units") == [u.key for u in job.units]


def _import_shard(args: tuple[ShardJob, Path]) -> dict[str, Any]:
    job, data_dir = args
    importer = importer_for(job.format)
    t0 = time.perf_counter()
    scenes: list[Scene] = []
    skipped: list[dict[str, str]] = []
    for unit in job.units:
        try:
            scenes += importer.read(unit)
        except MalformedRecord as error:
            if not job.skip_malformed:
                raise
            skipped.append({"unit": unit.key, "error": str(error)})
    items, lanes = shard_items(scenes)
    network = job.name.removesuffix(".npz")
    save_lane_graph(lanes, data_dir / "networks" / f"{network}.npz")
    info = {"source": scenes[0].source if scenes else importer.source,
            "format": job.format, "split": job.split, "units": [u.key for u in job.units],
            "files": sorted({str(u.path) for u in job.units}), "skipped": skipped}  # fmt: skip
    write_shard(data_dir / job.split / job.name, network, items, info)
    return {"shard": job.name, "units": len(job.units), "scenes": len(scenes),
            "seconds": round(time.perf_counter() - t0, 3)}  # fmt: skip


def shard_items(scenes: Iterable[Scene]) -> tuple[list[ShardScene], LaneGraph]:
    """Scenes as shard items over one lane graph: each distinct graph (by identity, so the
    windows of one recording share theirs) is stored once."""
    scenes = list(scenes)
    graphs: dict[int, int] = {}
    distinct: list[LaneGraph] = []
    for scene in scenes:
        if id(scene.lanes) not in graphs:
            graphs[id(scene.lanes)] = len(distinct)
            distinct.append(scene.lanes)
    lanes, starts = LaneGraph.concatenate(distinct)
    items = []
    for scene in scenes:
        g = graphs[id(scene.lanes)]
        indices = np.arange(starts[g], starts[g + 1], dtype=np.int64)
        items.append(ShardScene(scene, indices))
    return items, lanes


def update_manifest(
    data_dir: Path, split: str, source: str, shard_names: Sequence[str], info: dict[str, Any]
) -> dict[str, Any]:
    """Rewrite ``split``'s manifest with ``shard_names`` as the shards of ``source`` and every
    other source's entries as they were."""
    path = Path(data_dir) / split / "manifest.json"
    old: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}
    entries = old.get("shards", [])
    mine = [i for i, s in enumerate(entries) if source_of_shard(s["file"]) == source]
    at = mine[0] if mine else len(entries)  # a re-import keeps the source's place
    kept = [s for s in entries if source_of_shard(s["file"]) != source]
    new = [shard_entry(Path(data_dir) / split / name) for name in shard_names]
    shards = kept[:at] + new + kept[at:]
    manifest = {
        **{k: v for k, v in old.items() if k not in ("shards", "scenes", "bytes", "networks")},
        "split": split,
        "scenes": sum(s["scenes"] for s in shards),
        "bytes": sum(s["bytes"] for s in shards),
        "networks": sorted({s["network"] for s in shards}),
        "imports": {**old.get("imports", {}), source: info},
        "shards": shards,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(".manifest.json.tmp")
    tmp.write_text(json.dumps(manifest, indent=1))
    tmp.replace(path)
    return manifest
