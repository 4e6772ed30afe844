"""Memory bounds (issue 20, finding 2): the issue's two floods at full size against a real
``pop serve`` process, with the server's RSS and the latency of ``/livez`` sampled all along.

    .venv/bin/python bench/memory_bounds.py [--lanes 20000] [--lane-points 200]
        [--sessions 88] [--agents 130] [--points 1000] [--flood-s 20]
        [--json P] [--plot P] [--before P] [--label L] [--report-only]

- ``map``: one ``PUT /v1/maps/{id}`` of ``--lanes`` lanes × ``--lane-points`` centreline
  points (20,000 × 200: 57 MiB of JSON, under the 64 MiB map body limit), then its
  ``DELETE``. RSS before, at its peak, and 3 s after the DELETE.
- ``idle`` (issue 31, finding 8): a fresh server ready and idle 3 s: its RSS, anonymous and
  mapped files, the largest libraries. ``refused`` (finding 1): ``--refused`` gRPC calls of
  11 MiB refused INVALID_ARGUMENT, RSS before and 3 s after. Neither is in the plot.
- ``sessions``: ``--sessions`` requests, each a new session of ``--agents`` agents ×
  ``--points`` points (5 ms apart, so the whole history stays in the track window) with
  ``predict: false``, sent evenly over ``--flood-s`` seconds, to the in-process track store.
  RSS before, at its peak, and 3 s after the last request (far before the 30 s TTL).

Each flood gets a fresh server (default settings, so the bounds are the defaults'). RSS is
VmRSS of the server process read from /proc every 10 ms; ``/livez`` is asked every 20 ms by
its own client thread, and its worst latency during the flood is what a liveness probe saw.
``--before`` draws an earlier run (e.g. of the commit before the bounds) in grey.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import orjson

sys.path.insert(0, str(Path(__file__).resolve().parent))
from servers import ServerProcess, rss_mib  # noqa: E402

DOCS = Path("docs/performance")


class Probe:
    """The server's RSS every 10 ms and ``/livez`` every 20 ms, each in its own thread, with
    times relative to the probe's start."""

    def __init__(self, server: ServerProcess) -> None:
        assert server.proc is not None
        self.pid = server.proc.pid
        self.url = server.url
        self.t0 = time.perf_counter()
        self.rss: list[tuple[float, float]] = []
        self.livez: list[tuple[float, float]] = []  # (sent at, seconds to answer)
        self.marks: dict[str, float] = {}
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=f, daemon=True) for f in (self._mem, self._live)]

    def now(self) -> float:
        return time.perf_counter() - self.t0

    def mark(self, name: str) -> None:
        self.marks[name] = self.now()

    def __enter__(self) -> Probe:
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(30)

    def _mem(self) -> None:
        while not self._stop.wait(0.01):
            self.rss.append((self.now(), rss_mib(self.pid)))

    def _live(self) -> None:
        with httpx.Client(base_url=self.url, timeout=60) as client:
            while not self._stop.wait(0.02):
                sent = self.now()
                client.get("/livez").raise_for_status()
                self.livez.append((sent, self.now() - sent))

    def rss_at(self, t: float) -> float:
        """The last RSS sample before ``t``."""
        return [m for s, m in self.rss if s <= t][-1]

    def summary(self, start: str, end: str, after: str) -> dict:
        """RSS before ``start``, its peak from ``start`` to ``after``, and at ``after``;
        the worst ``/livez`` latency of a probe sent from ``start`` to ``end``."""
        lo, hi, last = self.marks[start], self.marks[end], self.marks[after]
        return {
            "rss_before_mib": self.rss_at(lo),
            "rss_peak_mib": max(m for s, m in self.rss if lo <= s <= last),
            "rss_after_mib": self.rss_at(last),
            "livez_max_ms": 1e3 * max(d for s, d in self.livez if lo <= s <= hi),
            "livez_probes": sum(1 for s, _ in self.livez if lo <= s <= hi),
            "rss": self.rss,
            "livez": self.livez,
            "marks": self.marks,
        }


def map_body(lanes: int, points: int) -> bytes:
    """A city of ``lanes`` gently curved lanes on a 60 m grid, coordinates to 0.1 m."""
    rng = np.random.default_rng(0)
    s = np.linspace(0.0, 50.0, points)
    out = []
    for i in range(lanes):
        x0, y0 = (i % 150) * 60.0, (i // 150) * 60.0
        xy = np.stack([x0 + s, y0 + 5 * np.sin(s / 7)], 1) + rng.normal(0, 0.01, (points, 2))
        out.append({"id": f"lane-{i}", "centerline": np.round(xy, 1).tolist(),
                    "successors": [f"lane-{i + 1}"]})  # fmt: skip
    return orjson.dumps({"lanes": out})


def session_body(agents: int, points: int) -> bytes:
    """One request of ``agents`` agents × ``points`` points 5 ms apart, none predicted; the
    session id is the placeholder ``SESSION``."""
    t = 100.0 + 0.005 * np.arange(points)
    body = {
        "session_id": "SESSION",
        "agents": [
            {"id": f"a{i}", "type": "vehicle", "predict": False,
             "history": [{"t": round(float(tk), 3), "x": round(2.0 * k * 0.005 + i, 3),
                          "y": float(i)} for k, tk in enumerate(t)]}
            for i in range(agents)
        ],
    }  # fmt: skip
    return orjson.dumps(body)


def run_map(args: argparse.Namespace) -> dict:
    body = map_body(args.lanes, args.lane_points)
    print(f"map: {args.lanes} lanes x {args.lane_points} points, {len(body) / 2**20:.1f} MiB")
    headers = {"content-type": "application/json"}
    with ServerProcess() as server, Probe(server) as probe, httpx.Client(timeout=600) as client:
        time.sleep(2)
        probe.mark("start")
        put = client.put(f"{server.url}/v1/maps/city", content=body, headers=headers)
        probe.mark("end")
        print(f"  PUT {put.status_code} in {probe.marks['end'] - probe.marks['start']:.1f} s:")
        print(f"  {put.text[:300]}")
        time.sleep(2)
        probe.mark("delete")
        client.delete(f"{server.url}/v1/maps/city")
        time.sleep(3)
        probe.mark("after")
    out = probe.summary("start", "end", "after")
    out["status"] = put.status_code
    out["body_mib"] = len(body) / 2**20
    return out


def run_sessions(args: argparse.Namespace) -> dict:
    template = session_body(args.agents, args.points)
    bodies = [template.replace(b'"SESSION"', f'"flood-{i}"'.encode()) for i in range(args.sessions)]
    print(f"sessions: {args.sessions} x {args.agents} agents x {args.points} points, "
          f"{len(template) / 2**20:.1f} MiB each, over {args.flood_s:.0f} s")  # fmt: skip
    headers = {"content-type": "application/json"}
    statuses: dict[int, int] = {}
    with ServerProcess() as server, Probe(server) as probe, httpx.Client(timeout=600) as client:
        time.sleep(2)
        probe.mark("start")
        for i, body in enumerate(bodies):
            due = probe.marks["start"] + i * args.flood_s / args.sessions
            time.sleep(max(0.0, due - probe.now()))
            r = client.post(f"{server.url}/v1/predict", content=body, headers=headers)
            statuses[r.status_code] = statuses.get(r.status_code, 0) + 1
        probe.mark("end")
        time.sleep(3)
        probe.mark("after")
        evicted = _metric(client.get(f"{server.url}/metrics").text, "pop_track_evictions_total")
    out = probe.summary("start", "end", "after")
    out["statuses"] = statuses
    out["evictions"] = evicted
    out["body_mib"] = len(template) / 2**20
    return out


def run_idle(args: argparse.Namespace) -> dict:
    """A fresh server, ready and idle 3 s: its RSS, split into anonymous memory and mapped
    files (/proc/PID/smaps_rollup), and the largest mapped libraries (issue 31, finding 8)."""
    with ServerProcess() as server:
        assert server.proc is not None
        time.sleep(3)
        pid = server.proc.pid
        rollup = {}
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()[1:]:
            name, value = line.split()[:2]
            rollup[name.rstrip(":")] = int(value) / 1024
        files: dict[str, float] = {}
        current = ""
        for line in Path(f"/proc/{pid}/smaps").read_text().splitlines():
            parts = line.split()
            if "-" in parts[0] and not parts[0].endswith(":"):
                current = parts[5] if len(parts) > 5 else ""
            elif parts[0] == "Rss:" and current.startswith("/"):
                files[current] = files.get(current, 0.0) + int(parts[1]) / 1024
        out = {"rss_mib": rss_mib(pid), "anonymous_mib": rollup["Anonymous"]}
        out["files_mib"] = rollup["Rss"] - rollup["Anonymous"]
        out["largest_files"] = sorted(files.items(), key=lambda kv: -kv[1])[:5]
    return out


def run_refused(args: argparse.Namespace) -> dict:
    """``--refused`` gRPC Predict calls of one agent with 200,000 points (11 MiB, past the
    points limit: INVALID_ARGUMENT) after two of them: RSS before and 3 s after (issue 31,
    finding 1)."""
    import grpc

    from pop.v1 import prediction_pb2 as pb

    history = [pb.Point(t=1.0 + 0.1 * k, x=float(k), y=1.0, heading=0.5, vx=1.0, vy=0.5)
               for k in range(200_000)]  # fmt: skip
    body = pb.PredictRequest(agents=[pb.Agent(id="a", type="vehicle", history=history)])
    data = body.SerializeToString()
    options = [("grpc.max_send_message_length", 64 << 20)]
    with ServerProcess() as server, grpc.insecure_channel(server.grpc_target, options) as ch:
        assert server.proc is not None
        call = ch.unary_unary("/pop.v1.PredictionService/Predict")
        codes: dict[str, int] = {}

        def send(times: int) -> None:
            for _ in range(times):
                try:
                    call(data, timeout=60)
                except grpc.RpcError as e:
                    codes[e.code().name] = codes.get(e.code().name, 0) + 1

        send(2)
        before = rss_mib(server.proc.pid)
        send(args.refused)
        time.sleep(3)
        after = rss_mib(server.proc.pid)
    return {"rss_before_mib": before, "rss_after_mib": after, "codes": codes,
            "calls": args.refused, "body_mib": len(data) / 2**20}  # fmt: skip


def _metric(text: str, name: str) -> float | None:
    for line in text.splitlines():
        if line.startswith(name):
            return float(line.rsplit(" ", 1)[1])
    return None


def report(run: dict, before: dict | None) -> None:
    if "idle" in run:
        idle = run["idle"]
        print(f"\nidle, ready: RSS {idle['rss_mib']:.0f} MiB = {idle['anonymous_mib']:.0f} "
              f"anonymous + {idle['files_mib']:.0f} mapped files; largest files:")  # fmt: skip
        for name, mib in idle["largest_files"]:
            print(f"  {mib:6.0f} MiB  {name}")
    if "refused" in run:
        r = run["refused"]
        print(f"\n{r['calls']} refused gRPC calls of {r['body_mib']:.0f} MiB {r['codes']}: RSS "
              f"{r['rss_before_mib']:.0f} -> {r['rss_after_mib']:.0f} MiB")  # fmt: skip
    print(f"\n{'flood':<9} {'run':<8} {'RSS before':>11} {'peak':>8} {'after':>8} "
          f"{'/livez max':>11}")  # fmt: skip
    for flood in ("map", "sessions"):
        for name, r in (("before", before), (run["label"], run)):
            if r is None or flood not in r:
                continue
            f = r[flood]
            print(f"{flood:<9} {name:<8} {f['rss_before_mib']:>7.0f} MiB {f['rss_peak_mib']:>4.0f} "
                  f"MiB {f['rss_after_mib']:>4.0f} MiB {f['livez_max_ms']:>8.0f} ms")  # fmt: skip


def plot(run: dict, path: Path, before: dict | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(12, 7), sharex="col", height_ratios=[2, 1])
    for col, flood in enumerate(("map", "sessions")):
        if flood not in run:
            continue
        f = run[flood]
        titles = {
            "map": f"one PUT /v1/maps of {f['body_mib']:.0f} MiB, then its DELETE",
            "sessions": f"{len(f.get('statuses', {})) and sum(f['statuses'].values())} session "
            f"requests of {f['body_mib']:.1f} MiB, predict: false",
        }
        for r, colour, name in ((before, "grey", "before"), (run, "tab:blue", run["label"])):
            if r is None or flood not in r:
                continue
            f = r[flood]
            t0 = f["marks"]["start"]
            t, m = np.array(f["rss"]).T
            axes[0, col].plot(t - t0, m, color=colour, label=f"{name} RSS")
            s, d = np.array(f["livez"]).T
            axes[1, col].plot(s - t0, 1e3 * d, color=colour, label=f"{name} /livez")
            for mark in ("end", "delete"):
                if mark in f["marks"]:
                    axes[0, col].axvline(f["marks"][mark] - t0, color=colour, ls=":", lw=0.8)
        axes[0, col].axhline(1024, color="tab:red", ls="--", lw=0.8, label="pod limit 1 GiB")
        axes[0, col].set_title(titles[flood])
        axes[0, col].set_ylabel("server RSS (MiB)")
        axes[1, col].set_ylabel("/livez latency (ms)")
        axes[1, col].set_xlabel("seconds from the flood's start (dotted: its end, the DELETE)")
        axes[0, col].legend(fontsize=8)
        axes[1, col].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    print(f"plot: {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lanes", type=int, default=20_000)
    parser.add_argument("--lane-points", type=int, default=200)
    parser.add_argument("--sessions", type=int, default=88)
    parser.add_argument("--agents", type=int, default=130)
    parser.add_argument("--points", type=int, default=1000)
    parser.add_argument("--flood-s", type=float, default=20.0)
    parser.add_argument("--floods", nargs="+", choices=["map", "sessions", "idle", "refused"],
                        default=["map", "sessions"])  # fmt: skip
    parser.add_argument("--refused", type=int, default=40)
    parser.add_argument("--label", default="after")
    parser.add_argument("--json", type=Path, default=DOCS / "memory_bounds.json")
    parser.add_argument("--plot", type=Path, default=DOCS / "memory_bounds.png")
    parser.add_argument("--before", type=Path, help="an earlier run's JSON, drawn in grey")
    parser.add_argument("--report-only", action="store_true", help="table and plot of --json")
    args = parser.parse_args()
    if args.report_only:
        run = json.loads(args.json.read_text())
    else:
        run = {"label": args.label, "args": {k: str(v) for k, v in vars(args).items()}}
        if "map" in args.floods:
            run["map"] = run_map(args)
        if "sessions" in args.floods:
            run["sessions"] = run_sessions(args)
        for flood, measure in (("idle", run_idle), ("refused", run_refused)):
            if flood in args.floods:
                run[flood] = measure(args)
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(run))
    before = json.loads(args.before.read_text()) if args.before else None
    report(run, before)
    plot(run, args.plot, before)


if __name__ == "__main__":
    main()
