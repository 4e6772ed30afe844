"""Tracks of any sampling rate → the scene's 10 Hz grid, which ends at "now".

A track is an ``(n, 6)`` float64 array of points sorted by ``t``, columns
``t, x, y, heading, vx, vy``, NaN where a point carried no heading or velocity. The same
functions serve stateless requests, cached sessions and online scoring, so a session fed
one frame per call sees exactly the grid a stateless call with the full history sees.

Rules (README, "Request core"):

- a grid time takes the value of a point within ``TIME_TOL_S`` of it; otherwise it is
  interpolated linearly between the points either side, if those are at most ``max_gap_s``
  apart; across a larger gap, or before the first point, the step is missing;
- grid times after the newest point, up to ``max_staleness_s`` later, are extrapolated at
  the newest point's velocity; later ones are missing (so an agent whose newest point is
  more than ``max_staleness_s`` before "now" is absent now and cannot be predicted);
- a point without velocity gets the central difference of its neighbours (one-sided at the
  ends; neighbours farther than ``max_gap_s`` do not count; a lone point gets zero);
  a point without heading gets the direction of its velocity when it moves at least
  ``MIN_SPEED_FOR_HEADING_MPS``, else the nearest earlier (then later) known heading, else 0;
- only the points of the last ``HISTORY_S + max_gap_s`` before the newest one are kept
  (the window plus one gap, so its first step can still be interpolated).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.scene import CURRENT_STEP, NUM_FUTURE, NUM_HISTORY, TIME_STEP, wrap_angle

T, X, Y, HEADING, VX, VY = range(6)
NUM_COLUMNS = 6
TIME_TOL_S = 1e-3  # timestamps closer than this are the same instant
MIN_SPEED_FOR_HEADING_MPS = 0.5  # below this a velocity's direction is mostly noise
HISTORY_S = CURRENT_STEP * TIME_STEP  # the oldest grid step lies 4.9 s before "now"


@dataclass
class Resampled:
    position: np.ndarray  # (m, 2)
    heading: np.ndarray  # (m,)
    velocity: np.ndarray  # (m, 2)
    valid: np.ndarray  # (m,) bool


def empty_track() -> np.ndarray:
    return np.zeros((0, NUM_COLUMNS), np.float64)


def history_times(now: float) -> np.ndarray:
    """The ``NUM_HISTORY`` grid times ending at ``now``, oldest first."""
    return now + (np.arange(NUM_HISTORY) - CURRENT_STEP) * TIME_STEP


def future_times(now: float) -> np.ndarray:
    """The ``NUM_FUTURE`` grid times after ``now``."""
    return now + np.arange(1, NUM_FUTURE + 1) * TIME_STEP


def keep_window(track: np.ndarray, max_gap_s: float, max_points: int) -> np.ndarray:
    """The points a model can still use: the window before the newest point, capped."""
    if len(track) == 0:
        return track
    track = track[track[:, T] >= track[-1, T] - (HISTORY_S + max_gap_s)]
    return track[-max_points:]


def merge_tracks(old: np.ndarray, new: np.ndarray) -> tuple[np.ndarray, int]:
    """``old`` with the points of ``new`` that it lacks, in time order; and how many were new.

    A new point within ``TIME_TOL_S`` of a held one is a replay or duplicate and is ignored,
    so retrying a request never changes a track.
    """
    if len(new) == 0:
        return old, 0
    if len(old):
        idx = np.searchsorted(old[:, T], new[:, T])
        before = np.abs(new[:, T] - old[np.clip(idx - 1, 0, len(old) - 1), T])
        after = np.abs(new[:, T] - old[np.clip(idx, 0, len(old) - 1), T])
        new = new[np.minimum(before, after) > TIME_TOL_S]
        if len(new) == 0:
            return old, 0
    merged = np.concatenate([old, new])
    return merged[np.argsort(merged[:, T], kind="stable")], len(new)


def complete_track(track: np.ndarray, max_gap_s: float) -> np.ndarray:
    """A copy with every missing heading and velocity derived from the positions."""
    out = track.copy()
    n = len(out)
    if n == 0:
        return out
    t, pos = out[:, T], out[:, X : Y + 1]
    missing_v = np.isnan(out[:, VX : VY + 1]).any(axis=1)
    if missing_v.any():
        j = np.arange(n)
        gap = np.diff(t)
        prev_ok = np.concatenate([[False], gap <= max_gap_s])
        next_ok = np.concatenate([gap <= max_gap_s, [False]])
        lo = np.where(prev_ok, j - 1, j)
        hi = np.where(next_ok, j + 1, j)
        dt = t[hi] - t[lo]
        with np.errstate(invalid="ignore", divide="ignore"):
            derived = np.where(dt[:, None] > 0, (pos[hi] - pos[lo]) / dt[:, None], 0.0)
        out[missing_v, VX : VY + 1] = derived[missing_v]
    heading = out[:, HEADING]
    missing_h = np.isnan(heading)
    if missing_h.any():
        v = out[:, VX : VY + 1]
        moving = missing_h & (np.linalg.norm(v, axis=1) >= MIN_SPEED_FOR_HEADING_MPS)
        heading[moving] = np.arctan2(v[moving, 1], v[moving, 0])
        known = ~np.isnan(heading)
        if known.any() and not known.all():
            idx = np.arange(n)
            last_known = np.maximum.accumulate(np.where(known, idx, -1))
            next_known = np.minimum.accumulate(np.where(known, idx, n)[::-1])[::-1]
            fill = np.where(last_known >= 0, last_known, next_known)
            heading[:] = heading[fill]
        heading[np.isnan(heading)] = 0.0
    out[:, HEADING] = wrap_angle(heading)
    return out


def resample(
    track: np.ndarray, times: np.ndarray, max_gap_s: float, max_staleness_s: float
) -> Resampled:
    """``track`` (completed, see :func:`complete_track`) at ``times`` (sorted)."""
    m = len(times)
    out = Resampled(
        position=np.zeros((m, 2)),
        heading=np.zeros(m),
        velocity=np.zeros((m, 2)),
        valid=np.zeros(m, bool),
    )
    n = len(track)
    if n == 0:
        return out
    t = track[:, T]
    j = np.searchsorted(t, times)  # t[j-1] < time <= t[j]
    lo = np.clip(j - 1, 0, n - 1)
    hi = np.clip(j, 0, n - 1)
    d_lo, d_hi = np.abs(t[lo] - times), np.abs(t[hi] - times)
    exact = np.minimum(d_lo, d_hi) <= TIME_TOL_S
    at = np.where(d_hi <= d_lo, hi, lo)
    between = ~exact & (j > 0) & (j < n) & (t[hi] - t[lo] <= max_gap_s + TIME_TOL_S)
    after = ~exact & (times > t[-1]) & (times - t[-1] <= max_staleness_s + TIME_TOL_S)

    # exact steps interpolate with weight 0 at their point; extrapolation continues the last
    a = np.where(between, lo, np.where(exact, at, n - 1))
    b = np.where(between, hi, a)
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where(between, (times - t[a]) / (t[b] - t[a]), 0.0)
    xy, vel, head = track[:, X : Y + 1], track[:, VX : VY + 1], track[:, HEADING]
    position = xy[a] + w[:, None] * (xy[b] - xy[a])
    position = np.where(after[:, None], xy[-1] + vel[-1] * (times - t[-1])[:, None], position)
    out.position[:] = position
    out.velocity[:] = vel[a] + w[:, None] * (vel[b] - vel[a])
    out.heading[:] = wrap_angle(head[a] + w * wrap_angle(head[b] - head[a]))
    out.valid[:] = exact | between | after
    out.position[~out.valid] = 0.0
    out.velocity[~out.valid] = 0.0
    out.heading[~out.valid] = 0.0
    return out
