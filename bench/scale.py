"""Serving at scale: end-to-end latency against the number of agents (8 … 1,024, every one
predicted, 50-step histories, 100 lanes) over HTTP and gRPC, histories as points and packed,
with the bare model on the same scenes in the same run (interleaved), and where the time of
a request goes.

    .venv/bin/python bench/scale.py [--agents 8 32 ... 1024] [--budget-s 20] [--plot P]
        [--forms points packed]

``--forms points`` measures a server that predates the packed forms (an earlier commit's
checkout, with this file copied in and ``PYTHONPATH`` at that checkout), for a before/after.

One ``python -m pop.service.cli`` subprocess on loopback (bench/servers.py), one inference thread.
Packed means ``track`` columns in JSON and ``Agent.track`` in protobuf, and on HTTP the answer
as columns (``packed_trajectories``). Each path of one agent count gets the same number of
calls, chosen so that a count takes about ``--budget-s`` seconds (at least 15 calls, so the
p99 of the big scenes is close to their maximum). "server" is the server's own account of
the request (queue + features + network + world frame, from its metrics); the rest of the
end-to-end time is transport, parsing, checks, scene building and the answer.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

from pop.v1 import prediction_pb2 as pb

sys.path.insert(0, str(Path(__file__).resolve().parent))
from model_speed import table  # noqa: E402
from scenes import packed, request, scene, targets  # noqa: E402
from servers import ServerProcess, metric  # noqa: E402
from service_speed import Clients, message, pct  # noqa: E402

from pop.model.features import build_features, collate  # noqa: E402
from pop.model.predictor import NeuralPredictor  # noqa: E402

DEFAULT_AGENTS = [8, 32, 64, 128, 256, 512, 1024]
PATHS = ("bare model", "HTTP points", "HTTP packed", "gRPC points", "gRPC packed")


def packed_message(body: dict) -> pb.PredictRequest:
    """The packed body as the gRPC message (histories as ``Agent.track`` columns)."""
    msg = message({**body, "agents": []})
    for a in body["agents"]:
        msg.agents.append(pb.Agent(id=a["id"], type=a["type"], track=pb.Track(**a["track"])))
    return msg


def bare_split(bare: NeuralPredictor, agents: int, repeats: int = 5) -> tuple[float, float]:
    """Median ms of the features (build + collate) and of the network alone."""
    s, config = scene(agents, 50, 100), bare.loaded.features
    t = targets(s)
    feats, net = [], []
    with torch.inference_mode():
        for _ in range(repeats):
            started = time.perf_counter()
            batch = collate([build_features(s, t, config, with_future=False)])
            middle = time.perf_counter()
            bare.forward(batch)
            feats.append(middle - started)
            net.append(time.perf_counter() - middle)
    return statistics.median(feats) * 1000, statistics.median(net) * 1000


def calls_for(
    n: int, bare: NeuralPredictor, clients: Clients, forms: list[str]
) -> tuple[dict, dict]:
    """The five paths' calls for the standard layout with ``n`` agents, and the sizes (KiB)
    of its requests."""
    body = request(n, 50, 100)
    content = json.dumps(body).encode()
    msg = message(body)
    s = scene(n, 50, 100)
    t = targets(s)
    calls = {
        "bare model": lambda: bare.predict([s], [t]),
        "HTTP points": lambda: clients.http(content),
        "gRPC points": lambda: clients.grpc(msg),
    }
    sizes = {"json_kib": len(content) / 1024, "protobuf_kib": msg.ByteSize() / 1024}
    if "packed" in forms:
        pbody = packed(body)
        pcontent = json.dumps(pbody).encode()
        pmsg = packed_message(pbody)
        calls["HTTP packed"] = lambda: clients.http(pcontent)
        calls["gRPC packed"] = lambda: clients.grpc(pmsg)
        sizes["packed_json_kib"] = len(pcontent) / 1024
        sizes["packed_protobuf_kib"] = pmsg.ByteSize() / 1024
    if "points" not in forms:
        del calls["HTTP points"], calls["gRPC points"]
    calls = {name: calls[name] for name in PATHS if name in calls}  # the table's order
    return calls, sizes


def run(agent_counts: list[int], budget_s: float, forms: list[str]) -> dict:
    bare = NeuralPredictor.from_checkpoint("pop", threads=1)
    paths = [p for p in PATHS if p == "bare model" or p.split()[1] in forms]
    results: dict = {"agents": agent_counts, "paths": {p: [] for p in paths}, "split": []}
    with ServerProcess(pop_max_agents=max(agent_counts)) as server:
        clients = Clients(server)
        for n in agent_counts:
            calls, sizes = calls_for(n, bare, clients, forms)
            started = time.perf_counter()
            for call in calls.values():  # warm-up, and the time of one round
                call()
            round_s = time.perf_counter() - started
            rounds = max(15, min(200, int(budget_s / max(round_s, 1e-3))))
            before = server.metrics()
            times: dict[str, list[float]] = {name: [] for name in calls}
            for _ in range(rounds):
                for name, call in calls.items():
                    started = time.perf_counter()
                    call()
                    times[name].append(time.perf_counter() - started)
            after = server.metrics()
            for name in paths:
                results["paths"][name].append(
                    {"p50": pct(times[name], 50), "p99": pct(times[name], 99), "calls": rounds}
                )
            server_ms = _server_ms(before, after)
            features_ms, network_ms = bare_split(bare, n)
            results["split"].append({
                "agents": n, "server_ms": server_ms, "features_ms": features_ms,
                "network_ms": network_ms, **sizes,
            })  # fmt: skip
            row = results["paths"]
            print(f"{n:5d} agents, {rounds} calls per path: " + ", ".join(
                f"{p} {row[p][-1]['p50']:.1f}" for p in paths) + " ms p50", flush=True)  # fmt: skip
    return results


def _server_ms(before: str, after: str) -> float:
    """Mean ms per request the server spent queued and computing (its metrics' deltas)."""

    def delta(name: str) -> float:
        return metric(after, name, model="pop") - metric(before, name, model="pop")

    queue = delta("pop_queue_duration_seconds_sum") / max(
        delta("pop_queue_duration_seconds_count"), 1
    )
    compute = delta("pop_batch_compute_duration_seconds_sum") / max(
        delta("pop_batch_compute_duration_seconds_count"), 1
    )
    return (queue + compute) * 1000


def report(results: dict) -> str:
    counts = results["agents"]
    paths = results["paths"]
    names = list(paths)
    rows = []
    for i, n in enumerate(counts):
        rows.append([n] + [f"{paths[p][i]['p50']:.1f} / {paths[p][i]['p99']:.1f}" for p in names])
    out = ["p50 / p99 (ms) end to end, every agent predicted (6 modes, 60 steps):", ""]
    out.append(table(["agents", *names], rows))
    if 256 in counts and 1024 in counts:
        i, j = counts.index(256), counts.index(1024)
        ratios = ", ".join(f"{p} {paths[p][j]['p50'] / paths[p][i]['p50']:.2f}×" for p in names)
        out += ["", f"1,024 agents / 256 agents, p50: {ratios}"]
    if 32 in counts:
        i = counts.index(32)
        bare = paths["bare model"][i]["p50"]
        gaps = ", ".join(f"{p} +{paths[p][i]['p50'] - bare:.2f} ms" for p in names[1:])
        out += ["", f"standard scene (32 agents), p50 over the bare model's: {gaps}"]
    rows = []
    http_path = "HTTP packed" if "HTTP packed" in paths else "HTTP points"
    for i, split in enumerate(results["split"]):
        http = paths[http_path][i]["p50"]
        rows.append([
            split["agents"], f"{split['features_ms']:.1f}", f"{split['network_ms']:.1f}",
            f"{split['server_ms']:.1f}", f"{http:.1f}", f"{http - split['server_ms']:.1f}",
            f"{split['json_kib']:.0f} / {split.get('packed_json_kib', 0):.0f}",
            f"{split['protobuf_kib']:.0f} / {split.get('packed_protobuf_kib', 0):.0f}",
        ])  # fmt: skip
    out += ["", "Where the time goes (ms; features and network: the bare model in this process, "
            "median of 5; server: queue + compute per request from the server's metrics, all "
            f"paths; the rest of {http_path} p50 is transport, parsing, checks, scene and "
            "answer):", ""]  # fmt: skip
    out.append(table(["agents", "features", "network", "server", f"{http_path} p50",
                      f"{http_path} − server", "JSON KiB points / packed",
                      "protobuf KiB points / packed"], rows))  # fmt: skip
    return "\n".join(out)


def plot(results: dict, path: Path, before: dict | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name in results["paths"]:
        p50 = [r["p50"] for r in results["paths"][name]]
        ax.plot(results["agents"], p50, marker="o", label=name)
    if before is not None:
        for name, style in (("bare model", ":"), ("HTTP points", "--")):
            if name in before["paths"]:
                p50 = [r["p50"] for r in before["paths"][name]]
                ax.plot(before["agents"], p50, color="grey", ls=style, marker=".",
                        label=f"{name}, before")  # fmt: skip
    ax.axhline(100, color="grey", ls=":", lw=1)
    ax.text(results["agents"][0], 104, "10 Hz frame", color="grey", fontsize=8)
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("agents in the request (all predicted)")
    ax.set_ylabel("p50 latency (ms)")
    ax.set_title("End-to-end latency against scene size (pop, one inference thread)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, nargs="+", default=DEFAULT_AGENTS)
    parser.add_argument("--budget-s", type=float, default=20.0)
    parser.add_argument("--plot", type=Path, default=Path("docs/performance/scale.png"))
    parser.add_argument("--json", type=Path, default=Path("docs/performance/scale.json"))
    parser.add_argument("--forms", nargs="+", choices=["points", "packed"],
                        default=["points", "packed"])  # fmt: skip
    parser.add_argument("--before", type=Path, help="an earlier run's JSON, drawn in grey")
    parser.add_argument(
        "--report-only", action="store_true", help="table and plot of the --json run, no measuring"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.report_only:
        results = json.loads(args.json.read_text())
    else:
        results = run(args.agents, args.budget_s, args.forms)
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=1))
    text = report(results)
    print("\n" + text)
    before = json.loads(args.before.read_text()) if args.before else None
    plot(results, args.plot, before)
    print(f"\nplot: {args.plot}, figures: {args.json}")


if __name__ == "__main__":
    main()
