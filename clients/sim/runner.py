"""Experiments: one predictor over a list of scenarios at one top-K, and the results table in
the paper's layout (rows model/K; columns DIST, JERK, RC, CT, RCT)."""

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

from clients.sim.episode import EpisodeResult, run_episode
from clients.sim.planner import DEFAULT_PLANNER, PlannerConfig
from clients.sim.protocol import FramePredictor, PredictorFactory
from clients.sim.scenario import EPISODE_S, NETWORKS, Scenario, ScenarioError, make_scenario
from clients.sim.stats import mcnemar_exact, paired_bootstrap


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
    networks: tuple[str, ...] = NETWORKS,
    duration_s: float = EPISODE_S,
) -> list[Scenario]:
    """``scenarios`` is a count (indices 0..N-1) or explicit indices."""
    indices = range(scenarios) if isinstance(scenarios, int) else scenarios
    return [make_scenario(i, seed, networks, duration_s) for i in indices]


def run_experiment(
    predictor_factory: PredictorFactory,
    scenarios: int | Sequence[int],
    seed: int,
    top_k: int,
    progress: bool = True,
    workers: int = 1,
    data_dir: Path | None = None,
    networks: tuple[str, ...] = NETWORKS,
    duration_s: float = EPISODE_S,
    trace: bool = False,
    planner: PlannerConfig = DEFAULT_PLANNER,
    occlusion: bool = True,
) -> ExperimentResult:
    """Every scenario once with a predictor from ``predictor_factory`` (one per process,
    reused across its episodes: ``open``/``close`` bracket each episode).

    libsumo runs one simulation per process, so ``workers > 1`` runs episodes in spawned
    processes; the factory must then be picklable.
    """
    started = time.perf_counter()
    todo = scenario_list(scenarios, seed, networks, duration_s)
    jobs = [(s, top_k, data_dir, trace, planner, occlusion) for s in todo]
    episodes: list[EpisodeResult] = []
    skipped: list[dict] = []
    bar = tqdm(total=len(jobs), unit="ep", disable=not progress, desc=f"sim top-{top_k}")

    def record(outcome: EpisodeResult | dict) -> None:
        if isinstance(outcome, EpisodeResult):
            episodes.append(outcome)
        else:
            skipped.append(outcome)
            tqdm.write(f"skipped {outcome['scenario']}: {outcome['error']}", file=sys.stderr)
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


MODEL_ORDER = {"cv": 0, "hivt": 1, "pop": 2}


def markdown_table(summaries: Sequence[dict]) -> str:
    """The paper's table (rows model/K) and a second one with the run's details."""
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


PLOTTED = (  # (summary key, episode key, label, aggregate)
    ("dist_m", "dist_m", "DIST ↑ (m)", "mean"),
    ("jerk", "jerk", "JERK ↓ (m/s³)", "mean"),
    ("rc", "rc", "RC ↓ (m/s²)", "mean"),
    ("ct", "ct", "CT ↓ (collisions)", "sum"),
    ("rct", "rct", "RCT ↓ (rear-end)", "sum"),
)


def plot_runs(root: Path, path: Path) -> Path:
    """One panel per metric, one bar per run (model, K) under ``root``; means carry their
    standard error over episodes, sums are counts."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = []
    for summary in collect_summaries(root):
        folder = root / f"{summary['model']}_k{summary['top_k']}"
        lines = (folder / "episodes.jsonl").read_text().splitlines()
        runs.append((summary, [json.loads(line) for line in lines if line.strip()]))
    runs.sort(key=lambda r: (MODEL_ORDER.get(r[0]["model"], 9), r[0]["model"], r[0]["top_k"]))
    colours = {"cv": "#888888", "hivt": "#e07b00", "pop": "#1f6fd1"}
    fig, axes = plt.subplots(1, len(PLOTTED), figsize=(3.2 * len(PLOTTED), 3.4))
    names = [f"{s['model']}\nK={s['top_k']}" for s, _ in runs]
    for ax, (key, episode_key, label, how) in zip(axes, PLOTTED, strict=True):
        values, errors = [], []
        for summary, episodes in runs:
            per_episode = np.array([e[episode_key] for e in episodes], float)
            values.append(summary[key])
            sem = per_episode.std(ddof=1) / np.sqrt(len(per_episode)) if len(per_episode) > 1 else 0
            errors.append(sem if how == "mean" else 0.0)
        ax.bar(names, values, yerr=errors if how == "mean" else None, capsize=3,
               color=[colours.get(s["model"], "#555555") for s, _ in runs])  # fmt: skip
        ax.set_title(label, fontsize=10)
        ax.tick_params(axis="x", labelsize=8)
    scenarios = {len(e) for _, e in runs}
    fig.suptitle(f"SUMO closed loop: {'/'.join(map(str, sorted(scenarios)))} scenarios per run "
                 "(bars: mean ± standard error, or total)", fontsize=10)  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _episodes(root: Path, model: str, k: int) -> dict[str, dict]:
    path = root / f"{model}_k{k}" / "episodes.jsonl"
    if not path.is_file():
        return {}
    lines = path.read_text().splitlines()
    return {e["scenario"]["id"]: e for e in (json.loads(line) for line in lines if line.strip())}


def paired_table(root: Path, a: str = "pop", b: str = "hivt") -> str:
    """Model ``a`` against model ``b`` scenario by scenario (the same scenarios, the same
    seeds): the mean per-scenario difference ``a - b`` of each metric with its bootstrap 95 %
    interval, the scenarios where only one of them collided, and McNemar's exact p of those
    collision outcomes (:mod:`clients.sim.stats`). Scenario-to-scenario spread (DIST ranges
    over hundreds of metres) cancels in the pairs."""
    lines = [
        f"| K | scenarios | Δ DIST (m) | Δ JERK (m/s³) | Δ RC (m/s²) | Δ CT | collided: only {a} "
        f"| only {b} | both | McNemar p |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for k in sorted({s["top_k"] for s in collect_summaries(root)}):
        ea, eb = _episodes(root, a, k), _episodes(root, b, k)
        common = sorted(set(ea) & set(eb))
        if not common:
            continue
        cells = []
        for key in ("dist_m", "jerk", "rc", "ct"):
            mean, low, high = paired_bootstrap(
                [eb[s][key] for s in common], [ea[s][key] for s in common]
            )
            cells.append(f"{mean:+.2f} [{low:+.2f}, {high:+.2f}]")
        hit_a = [ea[s]["ct"] + ea[s]["rct"] > 0 for s in common]
        hit_b = [eb[s]["ct"] + eb[s]["rct"] > 0 for s in common]
        test = mcnemar_exact(hit_a, hit_b)
        both = sum(x and y for x, y in zip(hit_a, hit_b, strict=True))
        lines.append(
            f"| {k} | {len(common)} | {' | '.join(cells)} | {test.only_a} | {test.only_b} "
            f"| {both} | {test.p_value:.3f} |"
        )
    return "\n".join(lines) + "\n" if len(lines) > 2 else ""
