"""Experiments: one predictor over a list of scenarios at one top-K, and the results table in
the paper's layout (rows pop/model/K; columns DIST, JERK, RC, CT, RCT)."""

from __future__ import annotations

import json
import multiprocessing
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pop.sim.episode import EpisodeResult, run_episode
from pop.sim.families import DEFAULT_FAMILY
from pop.sim.planner import DEFAULT_PLANNER, PlannerConfig
from pop.sim.protocol import FramePredictor, PredictorFactory
from pop.sim.report import MODEL_ORDER
from pop.sim.scenario import EPISODE_S, Scenario, ScenarioError, make_scenario


@dataclass
class ExperimentResult:
    model: str
    top_k: int
    seed: int
    episodes: list[EpisodeResult]
    skipped: list[dict] = field(default_factory=list)  # scenarios without an ego route
    wall_s: float = 0.0

    def summary(self) -> dict:
        return {"model": self.model, "top_k": self.top_k, "seed": self.seed,
                **aggregate(self.episodes), "skipped": len(self.skipped),
                "wall_s": round(self.wall_s, 2)}  # fmt: skip


def aggregate(episodes: Sequence[EpisodeResult]) -> dict:
    """The table's numbers, as the authors aggregate them: DIST, JERK and RC are means over
    episodes, CT and RCT sums over episodes."""
    if not episodes:
        return {"episodes": 0}
    steps = sum(e.steps for e in episodes)
    loop_s = sum(e.loop_s for e in episodes)

    def mean(key: str) -> float:
        return float(np.mean([getattr(e, key) for e in episodes]))

    first_second = [x for e in episodes for x in e.appearance_ade_1s]

    return {
        "episodes": len(episodes),
        "dist_m": mean("dist_m"),
        "jerk": mean("jerk"),
        "rc": mean("rc"),
        "ct": sum(e.ct for e in episodes),
        "rct": sum(e.rct for e in episodes),
        "stopped_collisions": sum(e.stopped_collisions for e in episodes),
        "planner_failure_rate": sum(e.planner_failure_rate * e.steps for e in episodes) / steps,
        "mean_predict_ms": sum(e.mean_predict_ms * e.steps for e in episodes) / steps,
        "mean_agents": sum(e.mean_agents * e.steps for e in episodes) / steps,
        "missing_predictions": sum(e.missing_predictions for e in episodes),
        "appearances": sum(e.appearances for e in episodes),
        "near_appearances": sum(e.near_appearances for e in episodes),
        # the online error in the first second after an agent appeared (issue 17)
        "appearance_ade_1s": float(np.mean(first_second)) if first_second else None,
        "arrived": sum(e.arrived for e in episodes),
        "mean_speed": mean("mean_speed"),
        "jerk_authors": mean("jerk_authors"),
        "rc_authors": mean("rc_authors"),
        "steps": steps,
        "steps_per_s": steps / loop_s if loop_s > 0 else 0.0,
        "episode_wall_s": mean("wall_s"),
    }


def scenario_list(
    scenarios: int | Sequence[int],
    seed: int,
    networks: tuple[str, ...] | None = None,
    duration_s: float = EPISODE_S,
    families: tuple[str, ...] = (DEFAULT_FAMILY,),
) -> list[Scenario]:
    """``scenarios`` is a count (indices 0..N-1) or explicit indices; scenario ``i`` is of
    family ``families[i % len(families)]``, on that family's networks in turn (or
    ``networks``)."""
    indices = range(scenarios) if isinstance(scenarios, int) else scenarios
    return [
        make_scenario(i, seed, networks, duration_s, families[i % len(families)]) for i in indices
    ]


def run_experiment(
    predictor_factory: PredictorFactory,
    scenarios: int | Sequence[int],
    seed: int,
    top_k: int,
    progress: bool = True,
    workers: int = 1,
    data_dir: Path | None = None,
    networks: tuple[str, ...] | None = None,
    duration_s: float = EPISODE_S,
    trace: bool = False,
    planner: PlannerConfig = DEFAULT_PLANNER,
    occlusion: bool = True,
    families: tuple[str, ...] = (DEFAULT_FAMILY,),
    journal: Path | None = None,
    resume: bool = False,
) -> ExperimentResult:
    """Every scenario once with a predictor from ``predictor_factory`` (one per process,
    reused across its episodes: ``open``/``close`` bracket each episode).

    libsumo runs one simulation per process, so ``workers > 1`` runs episodes in spawned
    processes; the factory must then be picklable. ``journal`` (a JSON-lines file) gets
    every outcome as it comes; with ``resume`` the outcomes already there are kept and only
    the scenarios the journal lacks are run (the caller keeps the other settings the same),
    without it the journal starts afresh.
    """
    started = time.perf_counter()
    todo = scenario_list(scenarios, seed, networks, duration_s, families)
    episodes: list[EpisodeResult] = []
    skipped: list[dict] = []
    if journal is not None and resume and journal.is_file():
        for line in journal.read_text().splitlines():
            if line.strip():
                entry = json.loads(line)
                if "error" in entry:
                    skipped.append(entry)
                else:
                    episodes.append(EpisodeResult(**entry))
        done = {e.scenario["id"] for e in episodes} | {s["scenario"] for s in skipped}
        todo = [s for s in todo if s.id not in done]
    jobs = [(s, top_k, data_dir, trace, planner, occlusion) for s in todo]
    bar = tqdm(total=len(jobs), unit="ep", disable=not progress, desc=f"sim top-{top_k}")
    if journal is not None:
        journal.parent.mkdir(parents=True, exist_ok=True)
    # closed below, after the last outcome
    log = open(journal, "a" if resume else "w") if journal is not None else None  # noqa: SIM115

    def record(outcome: EpisodeResult | dict) -> None:
        if isinstance(outcome, EpisodeResult):
            episodes.append(outcome)
        else:
            skipped.append(outcome)
            tqdm.write(f"skipped {outcome['scenario']}: {outcome['error']}", file=sys.stderr)
        if log is not None:
            log.write(json.dumps(outcome.to_dict() if isinstance(outcome, EpisodeResult)
                                 else outcome) + "\n")  # fmt: skip
            log.flush()
        bar.update(1)
        if episodes:
            summary = aggregate(episodes)
            bar.set_postfix(dist=f"{summary['dist_m']:.0f}", ct=summary["ct"],
                            rct=summary["rct"])  # fmt: skip

    if workers > 1 and len(jobs) > 1:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(workers, initializer=_init_worker, initargs=(predictor_factory,)) as pool:
            for outcome in pool.imap_unordered(_run_job, jobs):
                record(outcome)
    else:
        _init_worker(predictor_factory)
        for job in jobs:
            record(_run_job(job))
    bar.close()
    if log is not None:
        log.close()
    episodes.sort(key=lambda e: e.scenario["index"])
    model = episodes[0].model if episodes else getattr(_WORKER.get("predictor"), "name", "?")
    return ExperimentResult(model, top_k, seed, episodes, skipped,
                            time.perf_counter() - started)  # fmt: skip


# The predictor of this process (made once by the pool initializer or by run_experiment).
_WORKER: dict[str, FramePredictor] = {}


def _init_worker(factory: PredictorFactory) -> None:
    _WORKER["predictor"] = factory()


def _run_job(
    job: tuple[Scenario, int, Path | None, bool, PlannerConfig, bool],
) -> EpisodeResult | dict:
    scenario, top_k, data_dir, trace, planner, occlusion = job
    try:
        return run_episode(
            scenario,
            _WORKER["predictor"],
            top_k,
            data_dir,
            planner=planner,
            trace=trace,
            occlusion=occlusion,
        )
    except ScenarioError as error:
        return {"scenario": scenario.id, "error": str(error)}


# ---------------------------------------------------------------------------------------
# Reporting


def write_results(result: ExperimentResult, out_dir: Path) -> Path:
    """``episodes.jsonl`` (one episode per line), ``summary.json`` and ``table.md``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / "episodes.jsonl", "w") as f:
        for episode in result.episodes:
            f.write(json.dumps(episode.to_dict()) + "\n")
    summary = {**result.summary(), "skipped_scenarios": result.skipped}
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    (out_dir / "table.md").write_text(markdown_table([result.summary()]))
    return out_dir


def markdown_table(summaries: Sequence[dict]) -> str:
    """The paper's table (rows pop/model/K) and a second one with the run's details."""
    rows = sorted(summaries, key=lambda s: (MODEL_ORDER.get(s["model"], 9), s["model"],
                                            s["top_k"]))  # fmt: skip
    lines = [
        "| model | K | DIST ↑ (m) | JERK ↓ (m/s³) | RC ↓ (m/s²) | CT ↓ | RCT ↓ |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for s in rows:
        if not s.get("episodes"):
            continue
        lines.append(f"| {s['model']} | {s['top_k']} | {s['dist_m']:.1f} | {s['jerk']:.2f} | "
                     f"{s['rc']:.3f} | {s['ct']} | {s['rct']} |")  # fmt: skip
    lines += [
        "",
        "| model | K | episodes | skipped | planner fallback | stopped coll. | "
        "predict ms/frame | agents/frame | steps/s | s/episode |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for s in rows:
        if not s.get("episodes"):
            continue
        lines.append(
            f"| {s['model']} | {s['top_k']} | {s['episodes']} | {s.get('skipped', 0)} | "
            f"{100 * s['planner_failure_rate']:.1f} % | {s['stopped_collisions']} | "
            f"{s['mean_predict_ms']:.2f} | {s['mean_agents']:.1f} | {s['steps_per_s']:.0f} | "
            f"{s['episode_wall_s']:.2f} |"
        )
    lines += [
        "",
        "| model | K | appearances | first seen within 30 m | top-mode error, first second (m) |",
        "|---|---:|---:|---:|---:|",
    ]
    for s in rows:
        if not s.get("episodes") or "appearances" not in s:
            continue  # a run from before issue 17 did not count them
        appeared, near = s["appearances"], s["near_appearances"]
        share = f"{near} ({100 * near / appeared:.0f} %)" if appeared else "0"
        error = s.get("appearance_ade_1s")
        lines.append(
            f"| {s['model']} | {s['top_k']} | {appeared} | {share} | "
            f"{'–' if error is None else f'{error:.2f}'} |"
        )
    return "\n".join(lines) + "\n"


def collect_summaries(root: Path) -> list[dict]:
    """The ``summary.json`` of every run directly under ``root`` (``<model>_k<K>/``)."""
    found = []
    for path in sorted(root.glob("*/summary.json")):
        found.append(json.loads(path.read_text()))
    return found
