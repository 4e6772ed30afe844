"""The online scorer's incremental truth filling (only the steps a new frame can change are
resampled) records exactly what resampling every pending step again on every frame records:
the same truth, the same seen steps, frame after frame, with gaps in the track."""

from __future__ import annotations

import numpy as np

from service.ab import OnlineScorer, _Pending
from service.metrics import Metrics
from service.resample import complete_track, future_times, resample


def reference_fill(pending: list[_Pending], track: np.ndarray, max_gap_s: float) -> None:
    """The original: every pending step resampled again."""
    got = resample(track, np.concatenate([p.times for p in pending]), max_gap_s, 0.0)
    for j, p in enumerate(pending):
        part = slice(j * len(p.times), (j + 1) * len(p.times))
        new = got.valid[part] & ~p.seen
        p.truth[new] = got.position[part][new]
        p.seen |= new


def pending_at(now: float) -> _Pending:
    times = future_times(now)
    return _Pending(
        session=("t", "s"), agent_id="a", model="pop", now=now, end=float(times[-1]),
        created=0.0, times=times, trajectories=np.zeros((6, 60, 2)),
        probabilities=np.full(6, 1 / 6), truth=np.zeros((60, 2)), seen=np.zeros(60, bool),
    )  # fmt: skip


def test_incremental_fill_matches_the_full_resample() -> None:
    rng = np.random.default_rng(3)
    scorer = OnlineScorer(Metrics(), ttl_s=120, max_pending=10_000, max_gap_s=0.5)
    # a 10 Hz track with dropped frames (some gaps longer than max_gap_s) and jittered times
    steps = np.flatnonzero(rng.random(140) > 0.25)
    t = steps * 0.1 + rng.normal(0, 0.002, len(steps))
    points = np.full((len(steps), 6), np.nan)
    points[:, 0] = t
    points[:, 1] = 8.0 * t + rng.normal(0, 0.1, len(t))
    points[:, 2] = rng.normal(0, 0.1, len(t))
    fast: list[_Pending] = []
    slow: list[_Pending] = []
    for k in range(20, len(steps)):
        track = complete_track(points[: k + 1], 0.5)
        now = float(t[k])
        if k % 3 == 0:  # a prediction every third frame
            fast.append(pending_at(now))
            slow.append(pending_at(now))
        if fast:
            scorer._fill(fast, track)
            reference_fill(slow, track, 0.5)
        for f, s in zip(fast, slow, strict=True):
            np.testing.assert_array_equal(f.seen, s.seen)
            np.testing.assert_array_equal(f.truth, s.truth)
    assert any(p.seen.all() for p in fast) and any(not p.seen.all() for p in fast)
