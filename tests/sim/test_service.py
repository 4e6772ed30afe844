"""``pop-client sim`` against the live service: a short closed loop where the ego plans
against ``pop``'s predictions, streamed over gRPC, reports the paper's five metrics."""

from __future__ import annotations

import json
import subprocess
import sys

from tests.helpers.paths import REPO
from tests.helpers.processes import serve


def test_a_short_closed_loop_through_the_service_reports_all_five_metrics(
    registry, tmp_path
) -> None:
    out = tmp_path / "sim"
    with serve(registry) as server:
        run = subprocess.run(
            [sys.executable, "-m", "pop.client.cli", "sim", "--model", "pop", "--scenarios", "1",
             "--seed", "0", "--top-k", "1", "3", "--duration", "6", "--out", str(out),
             "--target", server.grpc_target, "--no-progress", "--data-dir", str(tmp_path / "d")],
            cwd=REPO, capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        streams = server.metric("pop_grpc_requests_total", method="StreamPredict", code="OK")
        ready = server.http.get("/readyz").status_code
    assert run.returncode == 0, run.stderr[-3000:]
    for k in (1, 3):
        summary = json.loads((out / f"pop_k{k}" / "summary.json").read_text())
        assert summary["model"] == "pop" and summary["top_k"] == k
        assert summary["episodes"] == 1
        for metric in ("dist_m", "jerk", "rc", "ct", "rct"):
            assert summary[metric] is not None and summary[metric] >= 0, metric
        assert summary["dist_m"] > 0
    # one stream per episode, each closed cleanly; the table has both rows
    assert streams == 2 and ready == 200
    table = (out / "table.md").read_text()
    assert "| pop | 1 |" in table and "| pop | 3 |" in table


def test_the_service_predictor_sends_each_frame_packed() -> None:
    from pop.client.grpc import request_message
    from pop.client.types import PredictRequest
    from pop.sim.protocol import SeenAgent
    from pop.sim.remote import frame_agents

    seen = [
        SeenAgent("v1", "vehicle", 1.0, 2.0, 0.1, 8.0, 0.5),
        SeenAgent("ego", "vehicle", 0, 0, 0, 9, 0, False),
    ]
    message = request_message(
        PredictRequest(frame_agents(12.3, seen), session_id="s", timestamp=12.3)
    )
    for agent, a in zip(message.agents, seen, strict=True):
        assert agent.HasField("track") and not agent.history and agent.predict == a.predict
        values = [list(getattr(agent.track, c)) for c in ("t", "x", "y", "heading", "vx", "vy")]
        assert values == [[12.3], [a.x], [a.y], [a.heading], [a.vx], [a.vy]]
