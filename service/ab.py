"""A/B routing and online scoring.

Routing: weighted, sticky per session (the session's hash picks the arm, so every request
of a session meets the same model and a weight change only moves the sessions at the
boundary), random per request without a session.

Online scoring: each prediction served for a session is kept (bounded, with a TTL). Every
later request of the session fills in the future steps its tracks now cover (the same
resampling as the request core, without extrapolation), and once the session's time has
passed the end of the prediction's horizon (or the prediction expires or is evicted), it is
scored on the observed steps with ``model.metrics``: ADE/FDE of the best mode (the AV2
minADE/minFDE, best by FDE) and of the most likely one. A prediction with no observed
future step is counted as unscorable. Scores live in this process, per tenant (a tenant's
report counts only its own requests and predictions); Prometheus sums the histograms across
replicas and tenants.
"""

from __future__ import annotations

import hashlib
import random
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from model.metrics import agent_metrics
from service.metrics import Metrics
from service.resample import TIME_TOL_S, T, future_times, resample
from service.schemas import ABReport, ArmReport, LatencyMs

LATENCY_WINDOW = 10_000  # latencies kept per arm for the percentiles
DEFAULT_TENANT = "default"


class Router:
    def __init__(self, weights: Mapping[str, float], rng: random.Random | None = None) -> None:
        total = sum(weights.values())
        self.weights = {name: w / total for name, w in sorted(weights.items())}
        self._arms = [name for name, w in self.weights.items() if w > 0]
        self._bounds = np.cumsum([self.weights[name] for name in self._arms])
        self._rng = rng or random.Random()

    def choose(self, tenant: str, session_id: str | None) -> str:
        if session_id is None:
            u = self._rng.random()
        else:
            digest = hashlib.sha256(f"{tenant}\x00{session_id}".encode()).digest()
            u = int.from_bytes(digest[:8], "big") / 2.0**64
        return self._arms[
            min(int(np.searchsorted(self._bounds, u, side="right")), len(self._arms) - 1)
        ]


@dataclass
class _Pending:
    session: tuple[str, str]
    agent_id: str
    model: str
    now: float  # session time the prediction was made at
    end: float  # session time at which the horizon has passed
    created: float  # clock()
    times: np.ndarray  # (T,) future grid times
    trajectories: np.ndarray  # (K, T, 2)
    probabilities: np.ndarray  # (K,)
    truth: np.ndarray  # (T, 2)
    seen: np.ndarray  # (T,) bool


@dataclass(frozen=True)
class HeldPrediction:
    """A served prediction still awaiting its score (copies: safe outside the lock)."""

    agent_id: str
    model: str
    now: float
    trajectories: np.ndarray  # (K, T, 2)
    probabilities: np.ndarray  # (K,)


@dataclass
class _Arm:
    requests: int = 0
    scored: int = 0
    unscorable: int = 0
    sums: dict[str, float] = field(
        default_factory=lambda: dict.fromkeys(("min_ade", "min_fde", "top_ade", "top_fde"), 0.0)
    )
    latencies: deque = field(default_factory=lambda: deque(maxlen=LATENCY_WINDOW))


class OnlineScorer:
    """Thread-safe: called from the inference worker, read by the report endpoint."""

    def __init__(
        self,
        metrics: Metrics,
        ttl_s: float,
        max_pending: int,
        max_gap_s: float,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.metrics = metrics
        self.ttl_s = ttl_s
        self.max_pending = max_pending
        self.max_gap_s = max_gap_s
        self._clock = clock
        self._lock = threading.Lock()
        self._next_id = 0
        self._pending: OrderedDict[int, _Pending] = OrderedDict()  # oldest first
        self._by_agent: dict[tuple[str, str], dict[str, list[int]]] = {}
        self._arms: dict[tuple[str, str], _Arm] = {}  # (tenant, model)

    def record_request(self, model: str, latency_s: float, tenant: str = DEFAULT_TENANT) -> None:
        with self._lock:
            arm = self._arms.setdefault((tenant, model), _Arm())
            arm.requests += 1
            arm.latencies.append(latency_s)

    def record(
        self,
        tenant: str,
        session: str,
        model: str,
        now: float,
        agent_ids: list[str],
        trajectories: np.ndarray,  # (N, K, T, 2)
        probabilities: np.ndarray,  # (N, K)
    ) -> None:
        key = (tenant, session)
        times = future_times(now)
        with self._lock:
            for i, agent_id in enumerate(agent_ids):
                pending = _Pending(
                    session=key,
                    agent_id=agent_id,
                    model=model,
                    now=float(now),
                    end=float(times[-1]),
                    created=self._clock(),
                    times=times,
                    trajectories=np.asarray(trajectories[i], np.float64),
                    probabilities=np.asarray(probabilities[i], np.float64),
                    truth=np.zeros((len(times), 2)),
                    seen=np.zeros(len(times), bool),
                )
                self._pending[self._next_id] = pending
                self._by_agent.setdefault(key, {}).setdefault(agent_id, []).append(self._next_id)
                self._next_id += 1
            while len(self._pending) > self.max_pending:
                self._finish(next(iter(self._pending)))

    def observe(
        self, tenant: str, session: str, session_time: float, tracks: Mapping[str, np.ndarray]
    ) -> None:
        """Fill the pending predictions of a session from its tracks; score the finished."""
        key = (tenant, session)
        with self._lock:
            self._expire()
            agents = self._by_agent.get(key, {})
            finished: list[int] = []
            for agent_id, ids in agents.items():
                track = tracks.get(agent_id)
                if track is not None and len(track):
                    self._fill([self._pending[i] for i in ids], track)
                finished += [i for i in ids if self._pending[i].end <= session_time + TIME_TOL_S]
            for i in finished:
                self._finish(i)

    def _fill(self, pending: list[_Pending], track: np.ndarray) -> None:
        """Record the truth of the pending predictions' steps that ``track`` now covers.

        Only steps not yet seen and not after the track's newest point can change (resampling
        is pointwise with no staleness, and a seen step is never revised), so a frame of a
        stream resamples its few new steps, not every pending step again: O(new steps), not
        O(pending × 60) (docs/performance.md: this was most of a 64-agent stream frame).
        """
        times = np.stack([p.times for p in pending])  # (P, 60)
        seen = np.stack([p.seen for p in pending])
        rows, cols = np.nonzero(~seen & (times <= track[-1, T] + TIME_TOL_S))
        if not len(rows):
            return
        got = resample(track, times[rows, cols], self.max_gap_s, 0.0)
        ok = np.flatnonzero(got.valid)
        for r, c, xy in zip(rows[ok].tolist(), cols[ok].tolist(), got.position[ok], strict=True):
            pending[r].truth[c] = xy
            pending[r].seen[c] = True

    def latest(self, tenant: str, session: str) -> list[HeldPrediction]:
        """Per agent and model of a session, the newest prediction held (read only: nothing
        is scored or expired), for the viewer's live view."""
        with self._lock:
            newest: dict[tuple[str, str], _Pending] = {}
            for ids in self._by_agent.get((tenant, session), {}).values():
                for i in ids:
                    p = self._pending[i]
                    held = newest.get((p.agent_id, p.model))
                    if held is None or p.now > held.now:
                        newest[(p.agent_id, p.model)] = p
            return [
                HeldPrediction(
                    p.agent_id, p.model, p.now, p.trajectories.copy(), p.probabilities.copy()
                )
                for p in newest.values()
            ]

    def pending_count(self) -> int:
        with self._lock:
            return len(self._pending)

    def report(
        self,
        weights: Mapping[str, float],
        versions: Mapping[str, str | None],
        tenant: str = DEFAULT_TENANT,
    ) -> ABReport:
        """The report of one tenant's requests and predictions."""
        with self._lock:
            pending_by_model: dict[str, int] = {}
            for p in self._pending.values():
                if p.session[0] == tenant:
                    pending_by_model[p.model] = pending_by_model.get(p.model, 0) + 1
            models = {model for t, model in self._arms if t == tenant}
            arms = []
            for name in sorted(set(weights) | models):
                arm = self._arms.get((tenant, name), _Arm())
                lat = np.asarray(arm.latencies, np.float64) * 1000

                def mean(metric: str, arm: _Arm = arm) -> float | None:
                    return arm.sums[metric] / arm.scored if arm.scored else None

                def pct(q: float, lat: np.ndarray = lat) -> float | None:
                    return float(np.percentile(lat, q)) if len(lat) else None

                arms.append(
                    ArmReport(
                        model=name,
                        model_version=versions.get(name),
                        weight=float(weights.get(name, 0.0)),
                        requests=arm.requests,
                        scored_predictions=arm.scored,
                        pending_predictions=pending_by_model.get(name, 0),
                        unscorable_predictions=arm.unscorable,
                        mean_min_ade=mean("min_ade"),
                        mean_min_fde=mean("min_fde"),
                        mean_top_ade=mean("top_ade"),
                        mean_top_fde=mean("top_fde"),
                        latency_ms=LatencyMs(p50=pct(50), p90=pct(90), p99=pct(99)),
                    )
                )
        return ABReport(weights=dict(weights), arms=arms)

    def _expire(self) -> None:
        now = self._clock()
        while self._pending:
            oldest_id, oldest = next(iter(self._pending.items()))
            if now - oldest.created < self.ttl_s:
                return
            self._finish(oldest_id)

    def _finish(self, pending_id: int) -> None:
        """Score (or count as unscorable) and forget one pending prediction; lock held."""
        p = self._pending.pop(pending_id)
        agents = self._by_agent[p.session]
        agents[p.agent_id].remove(pending_id)
        if not agents[p.agent_id]:
            del agents[p.agent_id]
        if not agents:
            del self._by_agent[p.session]
        arm = self._arms.setdefault((p.session[0], p.model), _Arm())
        if not p.seen.any():
            arm.unscorable += 1
            return
        best = agent_metrics(
            p.trajectories, p.probabilities, p.truth, p.seen, k=len(p.probabilities)
        )
        top = agent_metrics(p.trajectories, p.probabilities, p.truth, p.seen, k=1)
        scores = {
            "min_ade": float(best["minADE"]),
            "min_fde": float(best["minFDE"]),
            "top_ade": float(top["minADE"]),
            "top_fde": float(top["minFDE"]),
        }
        arm.scored += 1
        for name, value in scores.items():
            arm.sums[name] += value
        self.metrics.online_ade.labels(p.model, "best").observe(scores["min_ade"])
        self.metrics.online_ade.labels(p.model, "top").observe(scores["top_ade"])
        self.metrics.online_fde.labels(p.model, "best").observe(scores["min_fde"])
        self.metrics.online_fde.labels(p.model, "top").observe(scores["top_fde"])
