"""The online scorer's fast paths record and score exactly what the straightforward ones did:
the batched interpolation gives ``resample``'s bits, the incremental fill records what
resampling every pending step again on every frame records, and on a fixed stream (gaps,
a vanishing agent, two models, two mode counts, expiry and eviction) the stacked scorer
reports the numbers that the scorer of one object per prediction reported (pinned below,
from ``pop/service/ab.py`` before the stacked layout)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from pop.service.ops.metrics import Metrics
from pop.service.request.resample import complete_track, future_times, resample, resample_queries

GAP = 0.5


def jittered_track(rng: np.random.Generator, steps: int, drop: float = 0.25) -> np.ndarray:
    """A 10 Hz track with dropped frames (some gaps longer than GAP) and jittered times."""
    kept = np.flatnonzero(rng.random(steps) > drop)
    t = kept * 0.1 + rng.normal(0, 0.002, len(kept))
    points = np.full((len(kept), 6), np.nan)
    points[:, 0] = t
    points[:, 1] = 8.0 * t + rng.normal(0, 0.1, len(t))
    points[:, 2] = rng.normal(0, 0.1, len(t))
    return points


def test_grouped_queries_are_the_bits_of_one_track_resample() -> None:
    """The scorer fills each agent's pending steps (times of its own) in one
    ``resample_queries`` call per frame; per track that is ``resample``, bit for bit."""
    rng = np.random.default_rng(7)
    tracks = [complete_track(jittered_track(rng, int(rng.integers(1, 80))), GAP) for _ in range(9)]
    queries = [np.sort(rng.uniform(-0.5, 9.0, int(rng.integers(1, 200)))) for _ in tracks]
    # exact hits, within and just past the tolerance, and beyond the newest point
    queries[0] = np.concatenate([tracks[0][:, 0], tracks[0][:, 0] + 0.0009, [1e3]])
    group = np.repeat(np.arange(len(tracks)), [len(q) for q in queries])
    got = resample_queries(tracks, group, np.concatenate(queries), GAP, 0.0)
    for g, (track, times) in enumerate(zip(tracks, queries, strict=True)):
        want = resample(track, times, GAP, 0.0)
        np.testing.assert_array_equal(got.valid[group == g], want.valid)
        np.testing.assert_array_equal(got.position[group == g], want.position)
    assert got.valid.any() and not got.valid.all()


def test_incremental_fill_matches_the_full_resample() -> None:
    from pop.service.request.ab import OnlineScorer

    rng = np.random.default_rng(3)
    scorer = OnlineScorer(Metrics(), ttl_s=120, max_pending=10_000, max_gap_s=GAP)
    points = jittered_track(rng, 140)
    t = points[:, 0]
    reference: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # times, truth, seen
    for k in range(20, len(t)):
        track = complete_track(points[: k + 1], GAP)
        now = float(t[k])
        scorer.observe("t", "s", now - 100, {"a": track})  # never past a horizon: all kept
        for times, truth, seen in reference:
            got = resample(track, times, GAP, 0.0)  # every step again
            new = got.valid & ~seen
            truth[new] = got.position[new]
            seen |= new
        blocks = scorer._sessions[("t", "s")].blocks if reference else []
        for block, (_, truth, seen) in zip(blocks, reference, strict=True):
            np.testing.assert_array_equal(block.seen[0], seen)
            np.testing.assert_array_equal(block.truth[0], truth)
        if k % 3 == 0:  # a prediction every third frame
            scorer.record("t", "s", "pop", now, ["a"], np.zeros((1, 6, 60, 2)), np.ones((1, 6)))
            reference.append((future_times(now), np.zeros((60, 2)), np.zeros(60, bool)))
    seen = [s for _, _, s in reference]
    assert any(s.all() for s in seen) and any(s.any() and not s.all() for s in seen)


def fixed_stream(scorer, clock: list[float]) -> None:
    """Two sessions of 6 agents over 120 frames: dropped frames, one agent gone at frame
    50, the model and the number of modes changing from frame to frame."""
    rng = np.random.default_rng(11)
    speed = rng.uniform(2, 12, 6)
    for session in ("s1", "s2"):
        kept = {a: rng.random(120) > (0.2 if a % 2 else 0.0) for a in range(6)}
        for k in range(120):
            clock[0] += 0.1
            now = round(k * 0.1, 6)
            tracks, present = {}, []
            for a in range(6):
                steps = np.flatnonzero(kept[a][: k + 1])
                steps = steps[steps >= k - 54]
                if a == 5 and k >= 50:
                    steps = steps[steps < 50]  # stays in the cache, never updated again
                if not len(steps):
                    continue
                pts = np.full((len(steps), 6), np.nan)
                pts[:, 0] = steps * 0.1
                pts[:, 1] = speed[a] * pts[:, 0] + 0.3 * np.sin(pts[:, 0])
                pts[:, 2] = a * 4.0 + 0.05 * pts[:, 0] ** 2
                tracks[f"agent-{a}"] = complete_track(pts, GAP)
                if steps[-1] == k:
                    present.append(f"agent-{a}")
            scorer.observe("acme", session, now, tracks)
            modes = 6 if k % 4 else 3
            traj = rng.normal(0, 2.0, (len(present), modes, 60, 2))
            traj += np.stack([tracks[a][-1, 1:3] for a in present])[:, None, None, :]
            prob = rng.dirichlet(np.ones(modes), len(present))
            model = "pop" if k % 5 else "hivt"
            scorer.record("acme", session, model, now, present, traj, prob)
            scorer.record_request(model, 0.001 * (k % 17 + 1), "acme")


def churn_stream(scorer, clock: list[float]) -> None:
    """One session whose agents come and go: each is seen for 2 s, a new one every frame,
    so the session names hundreds of agents over its life."""
    rng = np.random.default_rng(5)
    for k in range(260):
        clock[0] += 0.1
        now = round(k * 0.1, 6)
        tracks = {}
        for a in range(max(0, k - 19), k + 1):
            t = np.arange(a, k + 1) * 0.1
            pts = np.full((len(t), 6), np.nan)
            pts[:, 0], pts[:, 1], pts[:, 2] = t, 9.0 * (t - a * 0.1), float(a)
            tracks[f"a{a}"] = complete_track(pts, GAP)
        ids = list(tracks)
        traj = rng.normal(0, 1.0, (len(ids), 6, 60, 2))
        traj += np.stack([tracks[i][-1, 1:3] for i in ids])[:, None, None, :]
        scorer.observe("acme", "churn", now, tracks)
        scorer.record("acme", "churn", "pop", now, ids, traj, rng.dirichlet(np.ones(6), len(ids)))
        scorer.record_request("pop", 0.002, "acme")


# (ttl_s, max_pending) -> model -> (scored, pending, unscorable, min_ade, min_fde, top_ade,
# top_fde), reported by the scorer of one _Pending object per prediction on fixed_stream
PINNED = {
    (120.0, 100_000): {
        "hivt": (129, 109, 0, 15.026853100778554, 26.721576430729776,
                 15.086229065252958, 29.006523213223993),
        "pop": (501, 453, 2, 14.955779651507733, 26.535682312747667,
                15.003996821452612, 28.822207265341802),
    },
    (3.0, 250): {
        "hivt": (210, 28, 0, 7.772589189102925, 11.74769612844975,
                 7.876109142591487, 14.23729306282209),
        "pop": (835, 114, 7, 7.7474119428665595, 11.852829451095305,
                7.851697674560018, 14.206576728343363),
    },
}  # fmt: skip


@pytest.mark.parametrize("ttl_s, max_pending", list(PINNED))
def test_the_stacked_scorer_reports_the_numbers_of_the_one_by_one_scorer(
    ttl_s: float, max_pending: int
) -> None:
    from pop.service.request.ab import OnlineScorer

    clock = [0.0]
    scorer = OnlineScorer(Metrics(), ttl_s, max_pending, GAP, clock=lambda: clock[0])
    fixed_stream(scorer, clock)
    report = asyncio.run(scorer.report({"hivt": 0.5, "pop": 0.5}, {}, "acme"))
    for arm in report.arms:
        scored, pending, unscorable, *means = PINNED[(ttl_s, max_pending)][arm.model]
        assert (arm.scored_predictions, arm.pending_predictions) == (scored, pending)
        assert arm.unscorable_predictions == unscorable
        got = [arm.mean_min_ade, arm.mean_min_fde, arm.mean_top_ade, arm.mean_top_fde]
        np.testing.assert_allclose(got, means, rtol=0, atol=1e-9)
    assert asyncio.run(scorer.report({"pop": 1.0}, {}, "other")).arms[0].requests == 0


def test_a_session_of_agents_that_come_and_go_scores_as_before() -> None:
    from pop.service.request.ab import OnlineScorer

    clock = [0.0]
    scorer = OnlineScorer(Metrics(), 120.0, 100_000, GAP, clock=lambda: clock[0])
    churn_stream(scorer, clock)
    # the ids no pending prediction names any more were forgotten on the way
    assert len(scorer._sessions[("acme", "churn")].agent_ids) < 200
    [arm] = asyncio.run(scorer.report({"pop": 1.0}, {}, "acme")).arms
    # from the scorer of one _Pending object per prediction, on the same stream
    assert (arm.scored_predictions, arm.pending_predictions) == (3629, 1200)
    assert arm.unscorable_predictions == 181
    got = [arm.mean_min_ade, arm.mean_min_fde, arm.mean_top_ade, arm.mean_top_fde]
    want = [5.037067654829411, 8.01616322271153, 5.2417563767946955, 9.2514596350464]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
