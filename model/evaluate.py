"""Evaluation harness: accuracy of predictors against the observation length.

Public API
----------
``OBSERVATION_LENGTHS = (1, 2, 5, 10, 20, 30, 40, 50)``; ``RANDOM = "random"``;
``DEFAULT_LENGTHS = (*OBSERVATION_LENGTHS, RANDOM)``; ``Length = int | str``;
``RANDOM_MASK = MaskConfig(complete_share=0.0)``.

``evaluate(predictors: Sequence[Predictor],
           scenes: Iterable[Scene] | Callable[[], Iterable[Scene]],
           lengths: Sequence[Length] = DEFAULT_LENGTHS, batch_size: int = 32, seed: int = 0,
           dataset: str = "", total: int | None = None, max_scenes: int | None = None,
           progress: bool = True) -> EvaluationResults``
    For every scene with a focal agent that is present now and has a future, for every
    length ``k``, every agent is masked with ``observe(scene, k)`` (or, for ``"random"``,
    ``random_observation(scene, RANDOM_MASK, rng)`` with an rng drawn from
    ``(seed, crc32(scene_id))``), the same masked scenes go to every predictor in lists of
    ``batch_size``, and the focal agent's prediction is scored against the unmasked
    future (``model.metrics``, K in {1, 6}). One pass over ``scenes``.

``mask_scene(scene, length: Length, seed: int) -> Scene``: the masking ``evaluate`` uses.
``skip_reason(scene) -> str | None`` and ``focal_future(scene) -> (positions (60, 2),
    validity (60,))``: which scenes are scored, and against what.

``EvaluationResults`` (dataclass): ``dataset``, ``predictors``, ``lengths``, ``seed``,
    ``scenes`` (evaluated), ``skipped`` (reason → count), ``metrics`` (predictor → length →
    metric → mean), ``counts`` (predictor → length → agents), ``predict_seconds``
    (predictor → wall time in ``predict``); ``.metric(predictor, length, name) -> float``.
``results_to_dict(results: EvaluationResults) -> dict[str, Any]``
    JSON-serialisable (NaN → None, lengths as strings), for checkpoint manifests.
``format_results_markdown(results, header_lines=(), title=...) -> str`` and
``write_results_markdown(results, path, header_lines=(), title=...) -> None``
    ``results`` is one ``EvaluationResults`` or a sequence of them (one section each):
    a "minADE6/minFDE6" table (rows: predictors, columns: lengths) as in the POP paper's
    ablation, then every metric per predictor and length.
``plot_min_ade(results, path, metric="minADE6") -> None``
    PNG, one subplot per dataset, one line per predictor against the observation length
    (log axis); "random" is a separate marker right of the axis break.
"""

from __future__ import annotations

import math
import time
import zlib
from collections.abc import Callable, Iterable, Iterator, Sequence, Sized
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import NullLocator
from tqdm import tqdm

from model.metrics import DEFAULT_KS, MISS_THRESHOLD_M, MetricAccumulator, metric_names
from model.observation import MaskConfig, observe, random_observation
from model.prediction import Prediction, Predictor
from model.scene import NUM_FUTURE, Scene

Length = int | str
RANDOM = "random"
OBSERVATION_LENGTHS: tuple[int, ...] = (1, 2, 5, 10, 20, 30, 40, 50)
DEFAULT_LENGTHS: tuple[Length, ...] = (*OBSERVATION_LENGTHS, RANDOM)
# the evaluation draws every agent's length: none is left with its complete history
RANDOM_MASK = MaskConfig(complete_share=0.0)
TABLE_METRICS: tuple[str, ...] = (
    "minADE1", "minFDE1", "minADE6", "minFDE6", "MR6", "brier-minFDE6",
)  # fmt: skip

SKIP_NO_FOCAL = "no focal agent"
SKIP_FOCAL_ABSENT_NOW = "focal agent not observed at the current step"
SKIP_NO_FUTURE = "focal agent has no future"


@dataclass
class EvaluationResults:
    dataset: str
    predictors: list[str]
    lengths: list[Length]
    seed: int
    scenes: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    metrics: dict[str, dict[Length, dict[str, float]]] = field(default_factory=dict)
    counts: dict[str, dict[Length, int]] = field(default_factory=dict)
    predict_seconds: dict[str, float] = field(default_factory=dict)

    def metric(self, predictor: str, length: Length, name: str) -> float:
        return self.metrics[predictor][length][name]


def _check_length(length: Length) -> None:
    if length == RANDOM:
        return
    if isinstance(length, bool) or not isinstance(length, int | np.integer) or length < 1:
        raise ValueError(f"observation length must be an int >= 1 or {RANDOM!r}, got {length!r}")


def mask_scene(scene: Scene, length: Length, seed: int) -> Scene:
    """The scene as seen with observation ``length`` (an int, or ``RANDOM``)."""
    if length == RANDOM:
        # seeded per scene, not per run: a scene gets the same draw whatever the batch
        # size, scene order or subset, so runs and predictors stay comparable
        key = zlib.crc32(scene.scene_id.encode("utf-8"))
        return random_observation(scene, RANDOM_MASK, np.random.default_rng([seed, key]))
    _check_length(length)
    return observe(scene, int(length))


def skip_reason(scene: Scene) -> str | None:
    """Why the scene cannot be scored on its focal agent (None if it can)."""
    focal = scene.focal_index
    if focal < 0:
        return SKIP_NO_FOCAL
    if not scene.agents.valid[focal, scene.current_step]:
        return SKIP_FOCAL_ABSENT_NOW
    if not scene.agents.valid[focal, scene.current_step + 1 :].any():
        return SKIP_NO_FUTURE
    return None


def focal_future(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """The focal agent's recorded future: positions (T_F, 2) and validity (T_F,)."""
    start = scene.current_step + 1
    positions = np.zeros((NUM_FUTURE, 2), np.float64)
    valid = np.zeros(NUM_FUTURE, bool)
    recorded = scene.agents.position[scene.focal_index, start : start + NUM_FUTURE]
    positions[: len(recorded)] = recorded
    valid[: len(recorded)] = scene.agents.valid[scene.focal_index, start : start + NUM_FUTURE]
    return positions, valid


def evaluate(
    predictors: Sequence[Predictor],
    scenes: Iterable[Scene] | Callable[[], Iterable[Scene]],
    lengths: Sequence[Length] = DEFAULT_LENGTHS,
    batch_size: int = 32,
    seed: int = 0,
    dataset: str = "",
    total: int | None = None,
    max_scenes: int | None = None,
    progress: bool = True,
) -> EvaluationResults:
    """Score every predictor on the focal agents of ``scenes`` at every length."""
    names = [p.name for p in predictors]
    if len(set(names)) != len(names):
        raise ValueError(f"predictor names must be unique, got {names}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be at least 1, got {batch_size}")
    lengths = list(lengths)
    for length in lengths:
        _check_length(length)
    source = scenes() if callable(scenes) else scenes
    if total is None and isinstance(source, Sized):
        total = len(source)
    if max_scenes is not None:
        source = islice(source, max_scenes)
        total = max_scenes if total is None else min(total, max_scenes)

    results = EvaluationResults(dataset=dataset, predictors=names, lengths=lengths, seed=seed)
    accumulators = {(n, k): MetricAccumulator(DEFAULT_KS) for n in names for k in lengths}
    seconds = dict.fromkeys(names, 0.0)

    with tqdm(
        source, total=total, desc=dataset or "evaluate", unit="scene", disable=not progress
    ) as bar:
        for batch in _eligible_batches(bar, batch_size, results.skipped):
            results.scenes += len(batch)
            futures = [focal_future(scene) for scene in batch]
            truth = np.stack([f[0] for f in futures])
            truth_valid = np.stack([f[1] for f in futures])
            rows = [np.array([scene.focal_index], np.int64) for scene in batch]
            for length in lengths:
                masked = [mask_scene(scene, length, seed) for scene in batch]
                for predictor in predictors:
                    start = time.perf_counter()
                    predictions = predictor.predict(masked, rows)
                    seconds[predictor.name] += time.perf_counter() - start
                    _score(
                        accumulators[predictor.name, length],
                        predictor.name,
                        batch,
                        predictions,
                        truth,
                        truth_valid,
                    )

    for name in names:
        results.metrics[name] = {k: accumulators[name, k].means() for k in lengths}
        results.counts[name] = {k: accumulators[name, k].count for k in lengths}
    results.predict_seconds = seconds
    return results


def _eligible_batches(
    scenes: Iterable[Scene], batch_size: int, skipped: dict[str, int]
) -> Iterator[list[Scene]]:
    batch: list[Scene] = []
    for scene in scenes:
        reason = skip_reason(scene)
        if reason is not None:
            skipped[reason] = skipped.get(reason, 0) + 1
            continue
        batch.append(scene)
        if len(batch) == batch_size:
            yield batch
            batch = []
    if batch:
        yield batch


def _score(
    accumulator: MetricAccumulator,
    name: str,
    scenes: list[Scene],
    predictions: list[Prediction],
    truth: np.ndarray,
    truth_valid: np.ndarray,
) -> None:
    if len(predictions) != len(scenes):
        raise ValueError(f"{name}: {len(predictions)} predictions for {len(scenes)} scenes")
    trajectories, probabilities = [], []
    for scene, prediction in zip(scenes, predictions, strict=True):
        hit = np.flatnonzero(np.asarray(prediction.agent_indices) == scene.focal_index)
        if len(hit) != 1:
            raise ValueError(f"{name}: no single prediction for the focal of {scene.scene_id}")
        traj = np.asarray(prediction.trajectories[hit[0]])
        if traj.shape[1:] != (NUM_FUTURE, 2):
            raise ValueError(f"{name}: trajectories {traj.shape}, expected (K, {NUM_FUTURE}, 2)")
        trajectories.append(traj)
        probabilities.append(np.asarray(prediction.probabilities[hit[0]]))
    if len({t.shape[0] for t in trajectories}) == 1:
        accumulator.add(np.stack(trajectories), np.stack(probabilities), truth, truth_valid)
    else:  # predictors may vary K per scene; score those one by one
        for i, (traj, prob) in enumerate(zip(trajectories, probabilities, strict=True)):
            accumulator.add(traj, prob, truth[i], truth_valid[i])


def results_to_dict(results: EvaluationResults) -> dict[str, Any]:
    """JSON-serialisable: ``metrics[predictor][str(length)] = {metric: mean, "count": n}``."""

    def number(value: float) -> float | None:
        return None if math.isnan(value) else float(value)

    return {
        "dataset": results.dataset,
        "seed": results.seed,
        "scenes": results.scenes,
        "skipped": dict(results.skipped),
        "lengths": [str(k) for k in results.lengths],
        "metrics": {
            name: {
                str(k): {
                    **{m: number(v) for m, v in results.metrics[name][k].items()},
                    "count": results.counts[name][k],
                }
                for k in results.lengths
            }
            for name in results.predictors
        },
        "predict_seconds": {n: round(s, 3) for n, s in results.predict_seconds.items()},
    }


def _as_list(
    results: EvaluationResults | Sequence[EvaluationResults],
) -> list[EvaluationResults]:
    return [results] if isinstance(results, EvaluationResults) else list(results)


def _fmt(value: float, digits: int = 2) -> str:
    return "n/a" if math.isnan(value) else f"{value:.{digits}f}"


def _row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _section(results: EvaluationResults) -> list[str]:
    title = results.dataset or "Dataset"
    skipped = ", ".join(f"{n} {reason}" for reason, n in sorted(results.skipped.items()))
    lines = [
        f"## {title}",
        "",
        f"{results.scenes} scenes scored on their focal agent"
        + (f" (skipped: {skipped})" if skipped else "")
        + f"; random-length seed {results.seed}.",
        "",
        "### minADE6 / minFDE6 (m) by observation length (history steps visible)",
        "",
        _row(["Model", *(str(k) for k in results.lengths)]),
        _row(["---", *("---:" for _ in results.lengths)]),
    ]
    for name in results.predictors:
        cells = [
            f"{_fmt(results.metric(name, k, 'minADE6'))}/{_fmt(results.metric(name, k, 'minFDE6'))}"
            for k in results.lengths
        ]
        lines.append(_row([name, *cells]))
    lines += [
        "",
        "### All metrics",
        "",
        _row(["Model", "Observed steps", *TABLE_METRICS, "Count"]),
        _row(["---", "---:", *("---:" for _ in TABLE_METRICS), "---:"]),
    ]
    for name in results.predictors:
        for k in results.lengths:
            values = [
                _fmt(results.metric(name, k, m), 3 if m.startswith("MR") else 2)
                for m in TABLE_METRICS
            ]
            lines.append(_row([name, str(k), *values, str(results.counts[name][k])]))
    return [*lines, ""]


def format_results_markdown(
    results: EvaluationResults | Sequence[EvaluationResults],
    header_lines: Sequence[str] = (),
    title: str = "Prediction accuracy against observation length",
) -> str:
    """The results document: ``header_lines`` as bullets, then one section per dataset."""
    lines = [f"# {title}", ""]
    if header_lines:
        lines += [f"- {line}" for line in header_lines] + [""]
    lines += [
        "Observation length k: only the most recent k history steps (10 Hz) of every agent "
        "are visible; `random`: k ~ U{1..50} per agent. Scored on the focal agent against "
        "its recorded 6 s future (valid steps only). K=6: the mode with the smallest final "
        "displacement is the best one, and its ADE and brier score are reported "
        "(brier-minFDE = FDE + (1 - p)^2); K=1: the most probable mode. "
        f"MR: best final displacement > {MISS_THRESHOLD_M:.1f} m.",
        "",
    ]
    for section in _as_list(results):
        lines += _section(section)
    return "\n".join(lines)


def write_results_markdown(
    results: EvaluationResults | Sequence[EvaluationResults],
    path: str | Path,
    header_lines: Sequence[str] = (),
    title: str = "Prediction accuracy against observation length",
) -> None:
    """Writes the evaluation; what follows :data:`KEPT_SECTIONS_MARKER` in an existing file
    (sections other commands write, e.g. the closed-loop experiment) is kept as it is."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = format_results_markdown(results, header_lines, title)
    if path.is_file():
        _, marker, kept = path.read_text(encoding="utf-8").partition(KEPT_SECTIONS_MARKER)
        if marker:
            text = text.rstrip("\n") + "\n\n" + marker + kept
    path.write_text(text, encoding="utf-8")


KEPT_SECTIONS_MARKER = "<!-- written by other commands; pop eval keeps what follows -->"


def plot_min_ade(
    results: EvaluationResults | Sequence[EvaluationResults],
    path: str | Path,
    metric: str = "minADE6",
) -> None:
    """``metric`` against observation length, one subplot per dataset."""
    if metric not in metric_names(DEFAULT_KS):
        raise ValueError(f"unknown metric {metric!r}")
    sections = _as_list(results)
    # a bare Figure on the Agg canvas: no pyplot global state, safe off the main thread
    fig = Figure(figsize=(6.0 * max(len(sections), 1), 4.5), dpi=110)
    FigureCanvasAgg(fig)
    for i, section in enumerate(sections):
        ax = fig.add_subplot(1, max(len(sections), 1), i + 1)
        numeric = sorted(int(k) for k in section.lengths if k != RANDOM)
        has_random = RANDOM in section.lengths
        # "random" is not a point on the length axis: park it past a visible break
        random_x = (numeric[-1] if numeric else 1) * 2.0
        for j, name in enumerate(section.predictors):
            color = f"C{j % 10}"
            ys = [section.metric(name, k, metric) for k in numeric]
            ax.plot(numeric, ys, marker="o", color=color, label=name)
            if has_random:
                y = section.metric(name, RANDOM, metric)
                ax.plot([random_x], [y], marker="D", linestyle="none", color=color)
        ax.set_xscale("log")
        ticks: list[float] = [float(k) for k in numeric]
        labels = [str(k) for k in numeric]
        if has_random:
            ticks.append(random_x)
            labels.append(RANDOM)
            if numeric:
                ax.axvline(math.sqrt(numeric[-1] * random_x), color="0.6", lw=0.8, ls=":")
        ax.xaxis.set_minor_locator(NullLocator())
        ax.set_xticks(ticks, labels=labels)
        ax.set_xlabel("observed history steps (10 Hz)")
        ax.set_ylabel(f"{metric} [m]")
        ax.set_title(section.dataset or "Dataset", fontsize=10)
        # a floor just below zero keeps a perfect score visible instead of on the frame
        top = ax.get_ylim()[1]
        ax.set_ylim(-0.03 * top, top)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
