"""Soak: a fixed request rate of mixed stateless and session traffic for a set time, against
a real ``pop serve`` process; reports per time window the error rate, p50/p99 latency and
the server's memory (RSS).

    python bench/soak.py [--rate 20] [--duration 600] [--window 30] [--redis-url URL]
    python bench/soak.py --url http://HOST:8000 --pid PID    # a server already running

Traffic (open loop: request i is sent at ``start + i / rate`` whatever the answers before
it, by a pool of client threads, so a slow server meets the same load, not a lighter one):

- ``stateless`` (half): 1-8 agents with 10 points each, a small inline map, no session;
- ``session`` (half): ``--sessions`` streams, each frame one new point per agent at the
  session's next 0.1 s step, through the track cache (and online A/B scoring: model "ab").

An error is any answer other than 200, or no answer (timeout, connection). Latency is the
wall time of the POST. RSS is VmRSS of the server process, read from /proc at each window's
end (so the server must run on this machine). ``tests/service/test_soak.py`` runs a short version.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from servers import ServerProcess  # noqa: E402

LANES = {
    "lanes": [
        {"id": "main", "centerline": [[-100.0, 0.0], [300.0, 0.0]]},
        {"id": "side", "centerline": [[-100.0, 4.0], [300.0, 4.0]]},
    ]
}


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


@dataclass
class Window:
    """One time window of the run."""

    end_s: float
    requests: int
    errors: int
    p50_ms: float | None
    p99_ms: float | None
    rss_mib: float
    late_ms: float  # how far behind schedule the window's last request was sent

    @property
    def error_rate(self) -> float:
        return self.errors / self.requests if self.requests else 0.0


@dataclass
class SoakReport:
    rate_hz: float
    duration_s: float
    windows: list[Window] = field(default_factory=list)
    error_samples: list[str] = field(default_factory=list)

    @property
    def requests(self) -> int:
        return sum(w.requests for w in self.windows)

    @property
    def errors(self) -> int:
        return sum(w.errors for w in self.windows)

    def rss_growth_mib(self) -> float:
        """RSS at the end minus RSS after the first window (warm-up done)."""
        return self.windows[-1].rss_mib - self.windows[0].rss_mib

    def table(self) -> str:
        lines = [
            "| t (s) | requests | errors | error rate | p50 ms | p99 ms | RSS MiB | late ms |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for w in self.windows:
            p50 = "-" if w.p50_ms is None else f"{w.p50_ms:.1f}"
            p99 = "-" if w.p99_ms is None else f"{w.p99_ms:.1f}"
            lines.append(
                f"| {w.end_s:.0f} | {w.requests} | {w.errors} | {w.error_rate:.2%} | {p50} "
                f"| {p99} | {w.rss_mib:.0f} | {w.late_ms:.0f} |"
            )
        return "\n".join(lines)


class _Traffic:
    """Request bodies: stateless ones, and frames of ``sessions`` streams."""

    def __init__(self, sessions: int, seed: int) -> None:
        self.rng = random.Random(seed)
        self.lock = threading.Lock()
        self.steps = [0] * sessions
        self.agents = [self.rng.randint(1, 6) for _ in range(sessions)]
        self.run_id = f"soak-{seed}-{int(time.time())}"

    def next(self) -> tuple[str, dict]:
        with self.lock:
            if self.rng.random() < 0.5:
                return "stateless", self._stateless()
            s = self.rng.randrange(len(self.steps))
            step = self.steps[s]
            self.steps[s] += 1
            return "session", self._frame(s, step)

    def _stateless(self) -> dict:
        n = self.rng.randint(1, 8)
        agents = []
        for a in range(n):
            x0, y0, v = self.rng.uniform(-50, 50), 4.0 * (a % 2), self.rng.uniform(3, 15)
            history = [{"t": round(0.1 * k, 3), "x": x0 + v * 0.1 * k, "y": y0} for k in range(10)]
            agents.append({"id": f"s{a}", "type": "vehicle", "history": history})
        return {"model": self.rng.choice(["pop", "hivt"]), "agents": agents, "map": LANES}

    def _frame(self, s: int, step: int) -> dict:
        t = round(0.1 * step, 3)
        agents = [
            {
                "id": f"a{a}",
                "type": "vehicle",
                "history": [{"t": t, "x": -50.0 + (8.0 + a) * t, "y": 4.0 * (a % 2)}],
            }
            for a in range(self.agents[s])
        ]
        return {"model": "ab", "session_id": f"{self.run_id}-{s}", "timestamp": t, "agents": agents}


def run_soak(
    url: str,
    pid: int,
    rate_hz: float,
    duration_s: float,
    window_s: float,
    sessions: int = 8,
    clients: int = 8,
    headers: dict[str, str] | None = None,
    seed: int = 0,
    progress: bool = False,
) -> SoakReport:
    """Send ``rate_hz`` requests per second for ``duration_s``; one window per ``window_s``."""
    traffic = _Traffic(sessions, seed)
    report = SoakReport(rate_hz, duration_s)
    lock = threading.Lock()
    samples: list[tuple[float, float, bool]] = []  # (sent at, latency s, ok)
    lateness: list[tuple[float, float]] = []
    local = threading.local()

    def client() -> httpx.Client:
        if not hasattr(local, "client"):
            local.client = httpx.Client(base_url=url, timeout=30, headers=headers or {})
        return local.client

    def send(kind: str, body: dict, due: float) -> None:
        sent = time.perf_counter()
        ok = False
        try:
            r = client().post("/v1/predict", content=json.dumps(body), headers=_JSON)
            ok = r.status_code == 200
            if not ok:
                error = f"{kind}: {r.status_code} {r.text[:200]}"
        except httpx.HTTPError as e:
            error = f"{kind}: {type(e).__name__}: {e}"
        latency = time.perf_counter() - sent
        with lock:
            samples.append((sent, latency, ok))
            lateness.append((sent, sent - due))
            if not ok and len(report.error_samples) < 20:
                report.error_samples.append(error)

    start = time.perf_counter()
    total = int(round(rate_hz * duration_s))
    next_window = start + window_s
    with ThreadPoolExecutor(clients, thread_name_prefix="soak") as pool:
        for i in range(total):
            due = start + i / rate_hz
            while True:
                now = time.perf_counter()
                if now >= next_window:
                    _close_window(report, samples, lateness, lock, start, next_window, pid)
                    if progress:
                        print(report.table().splitlines()[-1], flush=True)
                    next_window += window_s
                    continue
                if now >= due:
                    break
                time.sleep(min(due, next_window) - now)
            kind, body = traffic.next()
            pool.submit(send, kind, body, due)
    end = max(time.perf_counter(), next_window - window_s + 1e-6)
    _close_window(report, samples, lateness, lock, start, end, pid)
    if progress:
        print(report.table().splitlines()[-1], flush=True)
    return report


_JSON = {"content-type": "application/json"}


def _close_window(
    report: SoakReport,
    samples: list[tuple[float, float, bool]],
    lateness: list[tuple[float, float]],
    lock: threading.Lock,
    start: float,
    end: float,
    pid: int,
) -> None:
    with lock:
        mine = [s for s in samples if s[0] < end]
        samples[:] = [s for s in samples if s[0] >= end]
        late = [d for t, d in lateness if t < end]
        lateness[:] = [x for x in lateness if x[0] >= end]
    ok = np.array([lat for _, lat, good in mine if good]) * 1000
    report.windows.append(
        Window(
            end_s=end - start,
            requests=len(mine),
            errors=sum(1 for _, _, good in mine if not good),
            p50_ms=float(np.percentile(ok, 50)) if len(ok) else None,
            p99_ms=float(np.percentile(ok, 99)) if len(ok) else None,
            rss_mib=rss_mib(pid),
            late_ms=max(late, default=0.0) * 1000,
        )
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=20.0, help="requests per second")
    parser.add_argument("--duration", type=float, default=600.0, help="seconds")
    parser.add_argument("--window", type=float, default=30.0, help="seconds per report row")
    parser.add_argument("--sessions", type=int, default=8)
    parser.add_argument("--clients", type=int, default=8, help="client threads")
    parser.add_argument("--redis-url", default=None, help="REDIS_URL of the started server")
    parser.add_argument("--url", default=None, help="a running server (with --pid)")
    parser.add_argument("--pid", type=int, default=None, help="its process id, for RSS")
    args = parser.parse_args()

    def go(url: str, pid: int) -> SoakReport:
        print(f"soak: {args.rate:g} requests/s for {args.duration:g} s against {url}")
        print(SoakReport(0, 0).table().splitlines()[0])
        print(SoakReport(0, 0).table().splitlines()[1])
        return run_soak(
            url,
            pid,
            args.rate,
            args.duration,
            args.window,
            sessions=args.sessions,
            clients=args.clients,
            progress=True,
        )

    if args.url:
        if args.pid is None:
            parser.error("--url needs --pid (the server's process, for RSS)")
        report = go(args.url, args.pid)
    else:
        settings = {"pop_torch_threads": 1}
        if args.redis_url:
            settings["redis_url"] = args.redis_url
        with ServerProcess(**settings) as server:
            assert server.proc is not None
            report = go(server.url, server.proc.pid)
    print(
        f"\n{report.requests} requests, {report.errors} errors "
        f"({report.errors / max(report.requests, 1):.3%}); "
        f"RSS growth after the first window: {report.rss_growth_mib():+.1f} MiB"
    )
    for sample in report.error_samples:
        print("  error:", sample)


if __name__ == "__main__":
    main()
