"""Where one predict request's time goes, per stage, over HTTP and gRPC, histories as points
and packed: the server's own account (``pop_stage_duration_seconds{stage,transport}``, read
before and after each block of requests) next to the client's end-to-end time.

    .venv/bin/python bench/request_profile.py [--agents 32 256] [--requests 30]
        [--answers default point_outputs autoware autoware+covariance] [--forms points packed]

One ``python -m pop.service.cli`` subprocess on loopback (bench/servers.py), requests one at a
time (so queue is ~0 and features, network, world are the request's own), the two transports
interleaved. The scenes are bench/scenes.py's (every agent predicted, 50-step histories, 100
lanes); packed means ``track`` columns and ``packed_trajectories`` on HTTP, ``Agent.track``
on gRPC. "rest" is the client's mean minus the stages' sum: transport (uvicorn / grpc.aio,
middleware, the body read, serialisation by grpc), the thread hand-over and the client.
``--answers`` adds the opt-in answers (docs/answers.md): ``point_outputs`` asks for every
point's heading and covariance, ``autoware`` for the PredictedObjects shape (its packed form
leaves ``packed_trajectories`` out: that shape has no trajectories to pack).
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from model_speed import table  # noqa: E402
from scale import packed_message  # noqa: E402
from scenes import packed, request  # noqa: E402
from servers import ServerProcess, metric  # noqa: E402
from service_speed import Clients, message, pct  # noqa: E402

from pop.service.ops.metrics import STAGES  # noqa: E402

TRANSPORTS = ("http", "grpc")
FORMS = ("points", "packed")
BOTH_OUTPUTS = ["heading", "covariance"]
ANSWERS: dict[str, dict] = {
    "default": {},
    "point_outputs": {"point_outputs": BOTH_OUTPUTS},
    "autoware": {"answer_shape": "autoware"},
    "autoware+covariance": {"answer_shape": "autoware", "point_outputs": ["covariance"]},
}


def calls(n: int, form: str, answer: str, clients: Clients) -> dict[str, Callable[[], None]]:
    body = request(n, 50, 100)
    if form == "packed":
        body = packed(body)
    options = ANSWERS[answer]
    if "answer_shape" in options:
        body.pop("packed_trajectories", None)
    body = {**body, **options}
    content = json.dumps(body).encode()
    msg = packed_message(body) if form == "packed" else message(body)
    msg.point_outputs.extend(options.get("point_outputs", []))
    if "answer_shape" in options:
        msg.answer_shape = options["answer_shape"]
    return {"http": lambda: clients.http(content), "grpc": lambda: clients.grpc(msg)}


def stage_means(before: str, after: str, transport: str) -> dict[str, float]:
    """Mean ms per request of each stage over the block (the metrics' deltas)."""
    out = {}
    for stage in STAGES:
        labels = {"stage": stage, "transport": transport}
        total = metric(after, "pop_stage_duration_seconds_sum", **labels) - metric(
            before, "pop_stage_duration_seconds_sum", **labels
        )
        count = metric(after, "pop_stage_duration_seconds_count", **labels) - metric(
            before, "pop_stage_duration_seconds_count", **labels
        )
        out[stage] = total / count * 1000 if count else 0.0
    return out


def run(
    agent_counts: list[int], requests: int, answers: list[str], forms: list[str]
) -> list[list[object]]:
    rows: list[list[object]] = []
    with ServerProcess(pop_max_agents=max(agent_counts)) as server:
        clients = Clients(server)
        for n, answer, form in itertools.product(agent_counts, answers, forms):
            block = calls(n, form, answer, clients)
            for _ in range(3):  # warm-up
                for call in block.values():
                    call()
            before = server.metrics()
            times: dict[str, list[float]] = {t: [] for t in TRANSPORTS}
            for _ in range(requests):
                for transport, call in block.items():
                    started = time.perf_counter()
                    call()
                    times[transport].append(time.perf_counter() - started)
            after = server.metrics()
            for transport in TRANSPORTS:
                stages = stage_means(before, after, transport)
                mean = statistics.mean(times[transport]) * 1000
                rows.append(
                    [n, transport, form, answer]
                    + [f"{stages[s]:.2f}" for s in STAGES]
                    + [
                        f"{sum(stages.values()):.2f}",
                        f"{mean - sum(stages.values()):.2f}",
                        f"{mean:.2f}",
                        f"{pct(times[transport], 50):.2f}",
                    ]
                )
            print(f"{n} agents, {form}, {answer}: done", file=sys.stderr, flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, nargs="+", default=[32, 256])
    parser.add_argument("--requests", type=int, default=30)
    parser.add_argument("--answers", nargs="+", choices=list(ANSWERS), default=["default"])
    parser.add_argument("--forms", nargs="+", choices=list(FORMS), default=list(FORMS))
    args = parser.parse_args()
    rows = run(args.agents, args.requests, args.answers, args.forms)
    print(
        f"\nMean ms per request and stage (server metrics), {args.requests} sequential "
        "requests per row; end to end from the client\n"
    )
    head = ["agents", "transport", "form", "answer", *STAGES, "stages", "rest", "e2e mean",
            "e2e p50"]  # fmt: skip
    print(table(head, rows))


if __name__ == "__main__":
    main()
