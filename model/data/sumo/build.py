"""Build the SUMO dataset: a deterministic plan of runs per split, executed in parallel
processes, one shard per run, resumable (finished shards are kept and skipped)."""

from __future__ import annotations

import json
import multiprocessing
import shutil
import time
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from model.data.store import ShardScene, save_lane_graph, write_shard
from model.data.sumo.networks import load_lane_graph, network_file, parse_network_name
from model.data.sumo.simulate import SimulationRun, simulate
from model.data.sumo.windows import WindowConfig, cut_windows

SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class Job:
    split: str
    run: SimulationRun
    max_windows: int

    @property
    def shard_name(self) -> str:
        return f"{self.run.name}.npz"


@dataclass(frozen=True)
class BuildPlan:
    name: str
    jobs: tuple[Job, ...]
    window: WindowConfig = field(default_factory=WindowConfig)


def full_plan() -> BuildPlan:
    """The shipped dataset: train = Berlin + generated networks, val = held-out seeds of
    those, test = Braunschweig and Ingolstadt, cities that training never sees."""
    jobs: list[Job] = []
    # train: real Berlin streets at four demand levels (the highest congests), the A10
    # motorway, and 60 generated networks (grid, spider, random), each with its own demand
    for seed in range(10):
        for density in (20, 35, 50, 70):
            jobs.append(Job("train", SimulationRun("berlin", density, seed), 600))
    for seed in range(5):
        for density in (15, 30):
            jobs.append(Job("train", SimulationRun("berlin-a10", density, seed), 600))
    for kind, densities in GENERATED_DENSITIES.items():
        for seed in range(20):
            density = densities[seed % len(densities)]
            jobs.append(Job("train", SimulationRun(f"{kind}-{seed}", density, seed), 600))
    # val: the same families, seeds (traffic and generated geometry) never used in train
    for seed, density in zip(range(100, 104), (25, 45, 60, 70), strict=True):
        jobs.append(Job("val", SimulationRun("berlin", density, seed), 420))
    for kind, densities in GENERATED_DENSITIES.items():
        for k in range(4):
            seed = 100 + k
            density = densities[k % len(densities)]
            jobs.append(Job("val", SimulationRun(f"{kind}-{seed}", density, seed), 420))
    # test: unseen cities
    for k, density in enumerate((20, 30, 40, 50, 20, 30, 40, 50)):
        jobs.append(Job("test", SimulationRun("braunschweig", density, 200 + k), 420))
    for k, density in enumerate((150, 200, 250, 300, 150, 200, 250, 300)):
        jobs.append(Job("test", SimulationRun("ingolstadt", density, 300 + k), 420))
    return BuildPlan("full", tuple(jobs))


# Generated networks differ in size (random ones are the largest), so demand is per kind.
GENERATED_DENSITIES: dict[str, tuple[float, ...]] = {
    "grid": (30.0, 60.0, 100.0),
    "spider": (60.0, 100.0, 160.0),
    "rand": (20.0, 40.0, 70.0),
}


def tiny_plan(duration_s: float = 80.0) -> BuildPlan:
    """Seconds-long build for tests: one short run per split."""
    window = WindowConfig(warmup_s=30.0, stride_frames=10, max_windows=40)
    return BuildPlan(
        "tiny",
        (
            Job("train", SimulationRun("grid-0", 80.0, 1, duration_s=duration_s), 40),
            Job("val", SimulationRun("grid-100", 80.0, 2, duration_s=duration_s), 40),
            Job("test", SimulationRun("ingolstadt", 300.0, 3, duration_s=duration_s), 40),
        ),
        window,
    )


PLANS = {"full": full_plan, "tiny": tiny_plan}


def build_dataset(
    data_dir: Path, plan: BuildPlan, workers: int = 2, progress: bool = True
) -> dict[str, dict]:
    """Run every job of ``plan`` whose shard is missing, then write each split's manifest."""
    data_dir = Path(data_dir).resolve()  # SUMO tools run with the run's scratch dir as cwd
    data_dir.mkdir(parents=True, exist_ok=True)
    started = time.time()
    todo = [job for job in plan.jobs if not (data_dir / job.split / job.shard_name).exists()]
    done = len(plan.jobs) - len(todo)
    summaries: list[dict] = []
    log = data_dir / "build_log.jsonl"
    bar = tqdm(total=len(plan.jobs), initial=done, unit="run", disable=not progress,
               desc=f"pop data build ({plan.name})")  # fmt: skip
    scenes = 0
    args = [(job, data_dir, plan.window) for job in todo]
    if workers > 1 and len(args) > 1:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(workers, maxtasksperchild=8) as pool:
            for summary in pool.imap_unordered(_run_job, args):
                scenes += summary["scenes"]
                _record(log, summary, bar, scenes)
                summaries.append(summary)
    else:
        for a in args:
            summary = _run_job(a)
            scenes += summary["scenes"]
            _record(log, summary, bar, scenes)
            summaries.append(summary)
    bar.close()
    return _write_manifests(data_dir, plan, time.time() - started)


def _record(log: Path, summary: dict, bar: tqdm, scenes: int) -> None:
    with open(log, "a") as f:
        f.write(json.dumps(summary) + "\n")
    bar.update(1)
    bar.set_postfix(scenes=scenes, last=summary["run"])


def _run_job(args: tuple[Job, Path, WindowConfig]) -> dict:
    job, data_dir, window = args
    t0 = time.time()
    network_dir = data_dir / "networks"
    net_file = network_file(job.run.network, network_dir)
    graph_file = network_dir / f"{job.run.network}.npz"
    lanes = load_lane_graph(net_file)
    if not graph_file.exists():
        save_lane_graph(lanes, graph_file)
    work = data_dir / "tmp" / job.run.name
    tracks = simulate(job.run, work, network_dir)
    t_sim = time.time() - t0
    config = WindowConfig(**{**asdict(window), "max_windows": job.max_windows})
    rng = np.random.default_rng([job.run.seed, _stable_hash(job.run.name)])
    spec = parse_network_name(job.run.network)
    city = spec if isinstance(spec, str) else f"generated-{spec.kind}"
    windows = cut_windows(tracks, lanes, job.run.name, city, config, rng)
    info = {
        "split": job.split,
        "run": asdict(job.run),
        "window": asdict(config),
        "vehicles": len(tracks.vehicle_ids),
        "collisions": tracks.num_collisions,
        "teleports": tracks.num_teleports,
    }
    write_shard(
        data_dir / job.split / job.shard_name,
        job.run.network,
        [ShardScene(w.scene, w.lane_indices) for w in windows],
        info,
    )
    shutil.rmtree(work, ignore_errors=True)
    return {
        "split": job.split,
        "run": job.run.name,
        "scenes": len(windows),
        "vehicles": len(tracks.vehicle_ids),
        "collisions": tracks.num_collisions,
        "teleports": tracks.num_teleports,
        "simulate_s": round(t_sim, 2),
        "total_s": round(time.time() - t0, 2),
    }


def _stable_hash(text: str) -> int:
    # Python's hash() is salted per process; the plan must give the same windows anywhere
    return zlib.crc32(text.encode())


def _write_manifests(data_dir: Path, plan: BuildPlan, elapsed_s: float) -> dict[str, dict]:
    from model.data.store import Shard

    manifests = {}
    for split in SPLITS:
        jobs = [j for j in plan.jobs if j.split == split]
        if not jobs:
            continue
        shards = []
        for job in jobs:
            path = data_dir / split / job.shard_name
            shard = Shard(path, data_dir / "networks")
            shards.append({"file": job.shard_name, "scenes": len(shard),
                           "network": job.run.network, "bytes": path.stat().st_size})  # fmt: skip
        manifest = {
            "split": split,
            "plan": plan.name,
            "scenes": sum(s["scenes"] for s in shards),
            "bytes": sum(s["bytes"] for s in shards),
            "networks": sorted({s["network"] for s in shards}),
            "window": asdict(plan.window),
            "last_build_seconds": round(elapsed_s, 1),
            "shards": shards,
        }
        (data_dir / split / "manifest.json").write_text(json.dumps(manifest, indent=1))
        manifests[split] = manifest
    return manifests
