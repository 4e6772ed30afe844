"""The online scorer's cost per stream frame, in process: ``observe`` (fill the truth of the
pending predictions, score the finished) and ``record`` (keep the frame's predictions) of
one session with N agents streamed at 10 Hz, as the request core calls them.

    PYTHONPATH=. .venv/bin/python bench/online_scoring.py [--agents 64] [--frames 120]

Prints ms per frame over all frames and over the steady state (frames after the first 60,
when every agent holds 60 pending predictions and one of them finishes per frame), and the
report's totals, so that two versions of the scorer can be checked to score alike.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from pop.service.ops.metrics import Metrics
from pop.service.request.ab import OnlineScorer
from pop.service.request.resample import complete_track


def stream(
    agents: int, frames: int, seed: int = 0
) -> list[tuple[float, dict, np.ndarray, np.ndarray]]:
    """Per frame: now, the agents' completed tracks up to now, predictions (N, 6, 60, 2)."""
    rng = np.random.default_rng(seed)
    speed = rng.uniform(2, 15, agents)
    heading = rng.uniform(-np.pi, np.pi, agents)
    origin = rng.uniform(-100, 100, (agents, 2))
    out = []
    for k in range(frames):
        now = round(k * 0.1, 6)
        t = np.round(np.arange(max(0, k - 54), k + 1) * 0.1, 6)
        tracks = {}
        for a in range(agents):
            points = np.full((len(t), 6), np.nan)
            points[:, 0] = t
            points[:, 1] = origin[a, 0] + speed[a] * np.cos(heading[a]) * t
            points[:, 2] = origin[a, 1] + speed[a] * np.sin(heading[a]) * t
            tracks[f"agent-{a}"] = complete_track(points, 0.5)
        future = now + np.arange(1, 61) * 0.1
        ideal = (
            origin[:, None, :]
            + (speed[:, None] * future)[..., None]
            * np.stack([np.cos(heading), np.sin(heading)], axis=-1)[:, None, :]
        )
        trajectories = ideal[:, None] + rng.normal(0, 1.0, (agents, 6, 60, 2))
        probabilities = rng.dirichlet(np.ones(6), agents)
        out.append((now, tracks, trajectories, probabilities))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=64)
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    frames = stream(args.agents, args.frames)
    ids = [f"agent-{a}" for a in range(args.agents)]
    runs = []
    for _ in range(args.repeat):
        scorer = OnlineScorer(Metrics(), ttl_s=120, max_pending=20_000, max_gap_s=0.5)
        per_frame = []
        for now, tracks, trajectories, probabilities in frames:
            started = time.perf_counter()
            scorer.observe("default", "bench", now, tracks)
            scorer.record("default", "bench", "pop", now, ids, trajectories, probabilities)
            per_frame.append((time.perf_counter() - started) * 1000)
        runs.append(per_frame)
    best = min(runs, key=lambda r: statistics.median(r[60:]))
    print(f"{args.agents} agents, {args.frames} frames, best of {args.repeat} runs")
    print(f"ms per frame: mean {statistics.mean(best):.2f}, median {statistics.median(best):.2f}")
    print(
        f"steady state (frames 60+): mean {statistics.mean(best[60:]):.2f}, "
        f"median {statistics.median(best[60:]):.2f}"
    )
    report = _report(scorer)
    print("report:", report)


def _report(scorer: OnlineScorer) -> dict:
    import asyncio
    import inspect

    got = scorer.report({"pop": 1.0}, {"pop": None})
    if inspect.isawaitable(got):
        got = asyncio.run(got)
    [arm] = got.arms
    return {
        "scored": arm.scored_predictions,
        "pending": arm.pending_predictions,
        "min_ade": arm.mean_min_ade,
        "top_fde": arm.mean_top_fde,
    }


if __name__ == "__main__":
    main()
