"""Soak: a fixed request rate of mixed stateless and session traffic over HTTP and gRPC for
a set time, against a real ``pop serve`` process, optionally with Redis faults injected at a
fixed period; reports per time window the error rate, p50/p99 latency and the server's
memory (RSS), and draws them (PNG).

    python bench/soak.py [--rate 20] [--duration 600] [--window 30] [--redis-url URL]
    python bench/soak.py --redis-faults [--fault-every 60] [--fault-hold 5] [--plot soak.png]
    python bench/soak.py --url http://HOST:8000 --pid PID    # a server already running

Traffic (open loop: request i is sent at ``start + i / rate`` whatever the answers before
it, by a pool of client threads, so a slow server meets the same load, not a lighter one):

- ``stateless`` (half): 1-8 agents with 10 points each, a small inline map, no session;
- ``session`` (half): ``--sessions`` streams, each frame one new point per agent at the
  session's next 0.1 s step, through the track cache (and online A/B scoring: model "ab").

With ``--grpc`` (the default when this script starts the server) every other request of each
kind goes over gRPC (``pop.client``'s ``GrpcPredictionClient``, its retries on UNAVAILABLE
as any client has them); the odd sessions are gRPC's, the even HTTP's.

``--redis-faults`` starts a ``redis-server`` of the soak's own for the server's track cache and
scoreboard, and ``--fault-every`` seconds after the start and after each fault's end injects the
next fault in turn: frozen (SIGSTOP) for ``--fault-hold`` seconds, then killed (SIGKILL) and
restarted empty after as long (so with 60 and 5 the faults begin at 60, 125, 190, ... s). The
service must answer through both (``cache: "unavailable"``), so a fault is no error.

An error is any answer other than 200 / OK, or no answer (timeout, connection). Latency is
the wall time of the call. RSS is VmRSS of the server process, read from /proc at each
window's end (so the server must run on this machine). ``tests/service/test_soak.py`` runs a
short version.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

from pop.client import Agent, GrpcPredictionClient, Lane, Point, ServiceError

sys.path.insert(0, str(Path(__file__).resolve().parent))

from servers import ServerProcess, free_port, rss_mib  # noqa: E402

LANES = {
    "lanes": [
        {"id": "main", "centerline": [[-100.0, 0.0], [300.0, 0.0]]},
        {"id": "side", "centerline": [[-100.0, 4.0], [300.0, 4.0]]},
    ]
}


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
    faults: list[tuple[float, str]] = field(default_factory=list)  # (s since start, kind)
    by_kind: dict[str, int] = field(default_factory=dict)  # requests per traffic kind

    @property
    def requests(self) -> int:
        return sum(w.requests for w in self.windows)

    @property
    def errors(self) -> int:
        return sum(w.errors for w in self.windows)

    def rss_growth_mib(self) -> float:
        """RSS at the end minus RSS after the first window (warm-up done)."""
        return self.windows[-1].rss_mib - self.windows[0].rss_mib

    def rss_slope_mib_per_min(self) -> float:
        """The least-squares trend of RSS after the first window, MiB per minute: flat is 0."""
        after = self.windows[1:]
        if len(after) < 2:
            return 0.0
        t = np.array([w.end_s for w in after]) / 60.0
        rss = np.array([w.rss_mib for w in after])
        return float(np.polyfit(t, rss, 1)[0])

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
    """Request bodies: stateless ones, and frames of ``sessions`` streams; each kind over
    HTTP, or every other one over gRPC (the odd sessions)."""

    def __init__(self, sessions: int, seed: int, grpc: bool = False) -> None:
        self.rng = random.Random(seed)
        self.lock = threading.Lock()
        self.steps = [0] * sessions
        self.agents = [self.rng.randint(1, 6) for _ in range(sessions)]
        self.run_id = f"soak-{seed}-{int(time.time())}"
        self.grpc = grpc
        self.stateless_sent = 0

    def next(self) -> tuple[str, dict]:
        """(kind, body): kind is ``{http|grpc}-{stateless|session}``."""
        with self.lock:
            if self.rng.random() < 0.5:
                self.stateless_sent += 1
                over = "grpc" if self.grpc and self.stateless_sent % 2 else "http"
                return f"{over}-stateless", self._stateless()
            s = self.rng.randrange(len(self.steps))
            step = self.steps[s]
            self.steps[s] += 1
            over = "grpc" if self.grpc and s % 2 else "http"
            return f"{over}-session", self._frame(s, step)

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


class RedisFaults:
    """A ``redis-server`` of the soak's own on a free port, and the faults it suffers in turn
    (:data:`KINDS`): frozen (SIGSTOP) for ``hold_s``, or killed (SIGKILL) and started again,
    empty, ``hold_s`` later."""

    KINDS = ("freeze", "kill")

    def __init__(self, hold_s: float = 5.0) -> None:
        self.port = free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.hold_s = hold_s
        self.proc: subprocess.Popen | None = None
        self.injected = 0

    def __enter__(self) -> RedisFaults:
        self._start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.proc is not None:
            os.kill(self.proc.pid, signal.SIGCONT)  # in case it is frozen
            self.proc.kill()
            self.proc.wait()

    def _start(self) -> None:
        self.proc = subprocess.Popen(
            ["redis-server", "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
             "--appendonly", "no"],
            stdout=subprocess.DEVNULL,
        )  # fmt: skip
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2):
                    return
            except OSError:
                time.sleep(0.05)
        raise RuntimeError("redis-server did not start")

    def inject(self) -> str:
        """The next fault, held for ``hold_s`` (blocks that long); returns its kind."""
        assert self.proc is not None
        kind = self.KINDS[self.injected % len(self.KINDS)]
        self.injected += 1
        if kind == "freeze":
            os.kill(self.proc.pid, signal.SIGSTOP)
            time.sleep(self.hold_s)
            os.kill(self.proc.pid, signal.SIGCONT)
        else:
            self.proc.kill()
            self.proc.wait()
            time.sleep(self.hold_s)
            self._start()
        return kind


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
    grpc_target: str | None = None,
    faults: RedisFaults | None = None,
    fault_every_s: float = 60.0,
) -> SoakReport:
    """Send ``rate_hz`` requests per second for ``duration_s``; one window per ``window_s``;
    with ``grpc_target`` half of them over gRPC; with ``faults`` one Redis fault every
    ``fault_every_s``."""
    traffic = _Traffic(sessions, seed, grpc=grpc_target is not None)
    report = SoakReport(rate_hz, duration_s)
    lock = threading.Lock()
    samples: list[tuple[float, float, bool]] = []  # (sent at, latency s, ok)
    lateness: list[tuple[float, float]] = []
    local = threading.local()

    def client() -> httpx.Client:
        if not hasattr(local, "client"):
            local.client = httpx.Client(base_url=url, timeout=30, headers=headers or {})
        return local.client

    def grpc_client() -> GrpcPredictionClient:
        if not hasattr(local, "grpc"):
            assert grpc_target is not None
            local.grpc = GrpcPredictionClient(grpc_target, timeout=30, api_key="")
        return local.grpc

    def send(kind: str, body: dict, due: float) -> None:
        sent = time.perf_counter()
        ok = False
        try:
            if kind.startswith("grpc"):
                agents, options = sdk_request(body)
                grpc_client().predict(agents, **options)
                ok = True
            else:
                r = client().post("/v1/predict", content=json.dumps(body), headers=_JSON)
                ok = r.status_code == 200
                if not ok:
                    error = f"{kind}: {r.status_code} {r.text[:200]}"
        except httpx.HTTPError as e:
            error = f"{kind}: {type(e).__name__}: {e}"
        except ServiceError as e:
            error = f"{kind}: {e.status} {e.code}: {e.message[:200]}"
        latency = time.perf_counter() - sent
        with lock:
            samples.append((sent, latency, ok))
            lateness.append((sent, sent - due))
            report.by_kind[kind] = report.by_kind.get(kind, 0) + 1
            if not ok and len(report.error_samples) < 20:
                report.error_samples.append(error)

    stop_faults = threading.Event()

    def inject_faults() -> None:
        assert faults is not None
        while not stop_faults.wait(fault_every_s):
            at = time.perf_counter() - start
            kind = faults.inject()
            report.faults.append((at, kind))
            if progress:
                print(f"  fault at {at:.0f} s: redis {kind} for {faults.hold_s:g} s", flush=True)

    start = time.perf_counter()
    injector = threading.Thread(target=inject_faults, daemon=True) if faults else None
    if injector is not None:
        injector.start()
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
    stop_faults.set()
    if injector is not None:
        injector.join()
    end = max(time.perf_counter(), next_window - window_s + 1e-6)
    _close_window(report, samples, lateness, lock, start, end, pid)
    if progress:
        print(report.table().splitlines()[-1], flush=True)
    return report


def plot(report: SoakReport, path: Path) -> None:
    """Errors, p50/p99 and RSS per window, the faults as vertical lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = [w.end_s for w in report.windows]
    fig, (lat, mem) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    lat.plot(t, [w.p50_ms or np.nan for w in report.windows], "o-", label="p50")
    lat.plot(t, [w.p99_ms or np.nan for w in report.windows], "o-", label="p99")
    errors = [w.errors for w in report.windows]
    lat.set_ylabel("latency (ms)")
    lat.set_title(
        f"soak: {report.rate_hz:g} req/s, {report.requests} requests, {sum(errors)} errors, "
        f"RSS trend {report.rss_slope_mib_per_min():+.2f} MiB/min"
    )
    mem.plot(t, [w.rss_mib for w in report.windows], "o-", color="tab:green")
    mem.set_ylabel("server RSS (MiB)")
    mem.set_xlabel("time (s)")
    for axis in (lat, mem):
        for at, kind in report.faults:
            axis.axvline(at, color="tab:red" if kind == "kill" else "tab:purple", alpha=0.4)
    lat.plot([], [], color="tab:purple", alpha=0.4, label="redis frozen")
    lat.plot([], [], color="tab:red", alpha=0.4, label="redis killed")
    lat.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


_JSON = {"content-type": "application/json"}


def sdk_request(body: dict) -> tuple[list[Agent], dict]:
    """A soak body as the SDK's agents and keyword arguments (the same request over gRPC)."""
    agents = [
        Agent(a["id"], a["type"], [Point(p["t"], p["x"], p["y"]) for p in a["history"]])
        for a in body["agents"]
    ]
    lanes = [Lane(lane["id"], lane["centerline"]) for lane in body.get("map", {}).get("lanes", [])]
    options = {
        "model": body["model"],
        "session_id": body.get("session_id"),
        "timestamp": body.get("timestamp"),
        "lanes": lanes or None,
    }
    return agents, options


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
    parser.add_argument("--grpc-target", default=None, help="with --url: its gRPC HOST:PORT")
    parser.add_argument(
        "--no-grpc", action="store_true", help="HTTP only (a started server gets both)"
    )
    parser.add_argument("--redis-faults", action="store_true", help="a faulty redis of its own")
    parser.add_argument(
        "--fault-every", type=float, default=60.0, help="seconds from a fault's end to the next"
    )
    parser.add_argument("--fault-hold", type=float, default=5.0, help="seconds each fault lasts")
    parser.add_argument("--plot", type=Path, default=None, help="write the PNG here")
    parser.add_argument("--json", type=Path, default=None, help="write the report here")
    args = parser.parse_args()

    def go(url: str, pid: int, grpc_target: str | None, faults: RedisFaults | None) -> SoakReport:
        over = "HTTP and gRPC" if grpc_target else "HTTP"
        with_faults = f", a redis fault every {args.fault_every:g} s" if faults else ""
        print(f"soak: {args.rate:g} requests/s for {args.duration:g} s over {over}{with_faults}")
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
            grpc_target=grpc_target,
            faults=faults,
            fault_every_s=args.fault_every,
        )

    if args.url:
        if args.pid is None:
            parser.error("--url needs --pid (the server's process, for RSS)")
        if args.redis_faults:
            parser.error("--redis-faults needs the server this script starts")
        report = go(args.url, args.pid, None if args.no_grpc else args.grpc_target, None)
    else:
        settings: dict[str, object] = {"pop_torch_threads": 1}
        with contextlib.ExitStack() as stack:
            faults = None
            if args.redis_faults:
                faults = stack.enter_context(RedisFaults(args.fault_hold))
                settings["redis_url"] = faults.url
            elif args.redis_url:
                settings["redis_url"] = args.redis_url
            server = stack.enter_context(ServerProcess(**settings))
            assert server.proc is not None
            grpc_target = None if args.no_grpc else server.grpc_target
            report = go(server.url, server.proc.pid, grpc_target, faults)
    kinds = ", ".join(f"{k} {n}" for k, n in sorted(report.by_kind.items()))
    print(
        f"\n{report.requests} requests ({kinds}), {report.errors} errors "
        f"({report.errors / max(report.requests, 1):.3%}); "
        f"RSS growth after the first window: {report.rss_growth_mib():+.1f} MiB, "
        f"trend {report.rss_slope_mib_per_min():+.2f} MiB/min; "
        f"faults: {', '.join(f'{k} at {at:.0f} s' for at, k in report.faults) or 'none'}"
    )
    for sample in report.error_samples:
        print("  error:", sample)
    if args.plot:
        plot(report, args.plot)
        print(f"plot: {args.plot}")
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "rate_hz": report.rate_hz,
                    "duration_s": report.duration_s,
                    "requests": report.requests,
                    "errors": report.errors,
                    "by_kind": report.by_kind,
                    "faults": report.faults,
                    "rss_growth_mib": report.rss_growth_mib(),
                    "rss_slope_mib_per_min": report.rss_slope_mib_per_min(),
                    "windows": [vars(w) for w in report.windows],
                    "error_samples": report.error_samples,
                },
                indent=1,
            )
        )


if __name__ == "__main__":
    main()
